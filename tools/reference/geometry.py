"""Poses, agent-to-ego transforms, the STTF warp and the ROI mask (docs/numerics.md sections 2, 3)."""
import math

import torch
import torch.nn.functional as F


def pose_distances(poses):
    """Each agent's x-y distance to the ego in the world, between the poses' positions (HEAL's
    communication range test; the ego frame's x-y distance differs when the ego is tilted)."""
    x0, y0 = float(poses[0][0]), float(poses[0][1])
    return [math.hypot(float(p[0]) - x0, float(p[1]) - y0) for p in poses]


def pose_to_matrix(pose):
    """[x, y, z, roll, yaw, pitch] (metres, degrees, CARLA world) -> 4x4 agent-to-world, float64."""
    x, y, z, roll, yaw, pitch = [float(v) for v in pose]
    r, yw, p = math.radians(roll), math.radians(yaw), math.radians(pitch)
    cr, sr, cy, sy, cp, sp = math.cos(r), math.sin(r), math.cos(yw), math.sin(yw), math.cos(p), math.sin(p)
    m = torch.eye(4, dtype=torch.float64)
    m[0, 0], m[0, 1], m[0, 2] = cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr
    m[1, 0], m[1, 1], m[1, 2] = sy * cp, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr
    m[2, 0], m[2, 1], m[2, 2] = sp, -cp * sr, cp * cr
    m[0, 3], m[1, 3], m[2, 3] = x, y, z
    return m


def agent_transforms(poses):
    """T_i = inv(M(ego)) M(cav_i) for every agent; poses [N, 6]; returns [N, 4, 4] float64."""
    ego_inv = torch.linalg.inv(pose_to_matrix(poses[0]))
    return torch.stack([ego_inv @ pose_to_matrix(p) for p in poses])


def select_agents(transforms, com_range, slots, distances=None):
    """Keep the ego and the agents within com_range (x-y distance: in the ego's frame, or the
    given `distances`); when more remain than `slots`, the nearest. Slots keep the scene's
    order. Returns (kept indices in slot order, dropped [(index, reason)])."""
    dist = distances if distances is not None else [math.hypot(float(t[0, 3]), float(t[1, 3])) for t in transforms]
    kept, dropped = [0], []
    for i in sorted(range(1, len(transforms)), key=lambda i: (dist[i], i)):
        if dist[i] > com_range:
            dropped.append((i, "out_of_range"))
        elif len(kept) < slots:
            kept.append(i)
        else:
            dropped.append((i, "too_many_agents"))
    dropped.sort()
    return sorted(kept), dropped


def sttf_affine(transform, height, width, metres_per_cell):
    """The 2x3 source-pixel -> destination-pixel map A of one slot (section 3, steps 1-2)."""
    r = transform[:2, :2]
    t = transform[:2, 3] / metres_per_cell
    centre = torch.tensor([width / 2.0, height / 2.0], dtype=transform.dtype)
    a = torch.zeros(2, 3, dtype=transform.dtype)
    a[:, :2] = r
    a[:, 2] = centre - r @ centre + t
    return a


def warp_affine(src, a, mode):
    """out(p) = sample(src, inv(A) p), pixel centres at integers (align_corners=True), zeros
    outside. src [N, C, H, W], a [N, 2, 3] in pixel units."""
    n, _, h, w = src.shape
    dtype = src.dtype

    def normaliser(hh, ww):
        m = torch.eye(3, dtype=dtype)
        m[0, 0], m[0, 2] = 2.0 / (ww - 1), -1.0
        m[1, 1], m[1, 2] = 2.0 / (hh - 1), -1.0
        return m

    norm = normaliser(h, w)
    full = torch.zeros(n, 3, 3, dtype=dtype)
    full[:, :2, :] = a.to(dtype)
    full[:, 2, 2] = 1.0
    dst_from_src = norm @ full @ torch.linalg.inv(norm)
    src_from_dst = torch.linalg.inv(dst_from_src)[:, :2, :]
    grid = F.affine_grid(src_from_dst, [n, src.shape[1], h, w], align_corners=True)
    return F.grid_sample(src, grid, mode=mode, padding_mode="zeros", align_corners=True)


def sttf_warp(features, affines):
    """Warp [L, C, H, W] agent maps into the ego frame in CoBEVT's transposed, flipped frame."""
    x = features.transpose(2, 3).flip(3)  # view as (C, W, H), reverse the last axis
    x = warp_affine(x, affines, "bilinear")
    return x.flip(3).transpose(2, 3)


def roi_mask(affines, cav_mask, height, width, dtype):
    """Nearest warp of ones in the plain (H, W) frame, times the cav mask: [L, H, W]."""
    ones = torch.ones(len(affines), 1, height, width, dtype=dtype)
    roi = warp_affine(ones, affines, "nearest")[:, 0]
    return roi * cav_mask.to(dtype)[:, None, None]
