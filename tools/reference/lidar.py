"""The LiDAR track (docs/numerics.md section 10): points -> pillars -> BEV backbone -> shrinker,
per agent; HEAL's pairwise warp; SwapFusion; CoMoE and FusionModule; the anchor heads.

Written from the specification of HEAL's CoBEVT LiDAR model for DAIR-V2X (`lidar_cobevt.yaml`,
model `heter_model_baseline`); attribute names are chosen so that the state_dict keys are HEAL's:
`encoder_m1.pillar_vfe.pfn_layers.0.*`, `backbone_m1.blocks.*` / `.deblocks.*`,
`shrinker_m1.layers.0.double_conv.*`, `fusion_net.*`, `cls_head`, `reg_head`, `dir_head`, plus
the released `comoe.*` and `fusion_module.*`.

Voxelisation is ours and deterministic (points in the file's order, the first 32 of a pillar
kept, pillars numbered in order of first appearance, at most max_voxel of them): HEAL shuffles
the points first, at test time too, so its pillars of more than 32 points differ run to run.
"""
import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import geometry
from .comoe import CoMoE, FusionModule, comoe_fusion
from .swap_fusion import SwapFusionEncoder

BN_EPS = 1e-3  # every BatchNorm of the pillar encoder and the backbone (HEAL's eps=1e-3)


def grid_size(cfg):
    """(nx, ny) pillars of the range: round((max - min) / voxel) as HEAL's PointPillar."""
    r, v = cfg["lidar_range"], cfg["voxel_size"]
    nx = int(round((r[3] - r[0]) / v[0]))
    ny = int(round((r[4] - r[1]) / v[1]))
    nz = int(round((r[5] - r[2]) / v[2]))
    if nz != 1:
        raise ValueError(f"a pillar grid has one voxel in z; lidar_range and voxel_size give {nz}")
    return nx, ny


def remove_ego_points(points, box):
    """Drop the points on the sensor's own vehicle: x in [box[0], box[2]] and y in [box[1],
    box[3]], bounds included (HEAL's mask_ego_points, applied to every agent)."""
    x, y = points[:, 0], points[:, 1]
    inside = (x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3])
    return points[~inside]


def voxelize(points, cfg):
    """One agent's points [P, 4] f32 (x, y, z, intensity, its lidar frame) -> pillars:
    features [M, T, 4] f32 (zeros past each pillar's count), coords [M, 2] int64 (row iy,
    column ix), counts [M] int64. Cell = floor((p - min) / voxel) in f32 per axis; a point with
    a cell outside the grid on any axis is skipped; pillars in order of first appearance, at
    most max_voxel (later new pillars' points dropped); the first T points of a pillar kept."""
    pts = np.ascontiguousarray(points, dtype=np.float32)
    r = np.asarray(cfg["lidar_range"], dtype=np.float32)
    v = np.asarray(cfg["voxel_size"], dtype=np.float32)
    nx, ny = grid_size(cfg)
    t_max, m_max = cfg["max_points_per_voxel"], cfg["max_voxel"]
    with np.errstate(invalid="ignore"):
        cell = np.floor((pts[:, :3] - r[None, :3]) / v[None, :])
    cell = np.where(np.isfinite(cell), cell, -1).astype(np.int64)
    ok = ((cell >= 0) & (cell < np.array([nx, ny, 1]))).all(axis=1) & np.isfinite(pts[:, :3]).all(axis=1)
    idx = np.nonzero(ok)[0]
    if len(idx) == 0:
        return np.zeros((0, t_max, 4), np.float32), np.zeros((0, 2), np.int64), np.zeros(0, np.int64)
    key = cell[idx, 1] * nx + cell[idx, 0]
    uniq, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")          # pillars by first appearance
    rank = np.empty(len(uniq), np.int64)
    rank[order] = np.arange(len(uniq))
    pillar = rank[inverse]                              # each in-range point's pillar number
    # each point's position within its pillar, in file order
    by_pillar = np.argsort(pillar, kind="stable")
    start = np.searchsorted(pillar[by_pillar], np.arange(len(uniq)))
    slot = np.empty(len(idx), np.int64)
    slot[by_pillar] = np.arange(len(idx)) - start[pillar[by_pillar]]
    keep = (pillar < m_max) & (slot < t_max)
    m = min(len(uniq), m_max)
    features = np.zeros((m, t_max, 4), np.float32)
    features[pillar[keep], slot[keep]] = pts[idx[keep]]
    counts = np.bincount(pillar[keep], minlength=m).astype(np.int64)
    keys = uniq[order[:m]]
    coords = np.stack([keys // nx, keys % nx], axis=1)
    return features, coords, counts


class PFNLayer(nn.Module):
    """Linear(10, 64, no bias) -> BatchNorm1d -> ReLU, then the max over the pillar's slots."""

    def __init__(self, c_in, c_out):
        super().__init__()
        self.linear = nn.Linear(c_in, c_out, bias=False)
        self.norm = nn.BatchNorm1d(c_out, eps=BN_EPS)

    def forward(self, x):
        y = self.linear(x)                                    # [M, T, 64]
        y = self.norm(y.permute(0, 2, 1)).permute(0, 2, 1)
        return torch.relu(y).max(dim=1).values               # [M, 64]


class PillarVFE(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        vfe = cfg["pillar_vfe"]
        if not (vfe["use_norm"] and vfe["use_absolute_xyz"]) or vfe["with_distance"] or len(vfe["num_filters"]) != 1:
            raise ValueError("the pillar encoder supports use_norm, use_absolute_xyz, no distance, one PFN layer")
        self.cfg = cfg
        self.pfn_layers = nn.ModuleList([PFNLayer(10, vfe["num_filters"][0])])

    def augment(self, features, coords, counts):
        """[M, T, 4] -> the 10 features [x, y, z, r, x - mean, y - mean, z - mean, x - centre,
        y - centre, z - centre], zero in the slots past each count."""
        r, v = self.cfg["lidar_range"], self.cfg["voxel_size"]
        dtype = features.dtype
        xyz = features[..., :3]
        mean = xyz.sum(dim=1, keepdim=True) / counts.to(dtype)[:, None, None]
        cx = coords[:, 1].to(dtype)[:, None] * v[0] + (v[0] / 2 + r[0])
        cy = coords[:, 0].to(dtype)[:, None] * v[1] + (v[1] / 2 + r[1])
        cz = torch.full_like(cx, v[2] / 2 + r[2])  # one voxel in z: cell 0
        centre = torch.stack([features[..., 0] - cx, features[..., 1] - cy, features[..., 2] - cz], dim=-1)
        x = torch.cat([features, xyz - mean, centre], dim=-1)
        slots = torch.arange(features.shape[1])[None, :]
        return x * (slots < counts[:, None]).to(dtype)[..., None]

    def forward(self, features, coords, counts):
        return self.pfn_layers[0](self.augment(features, coords, counts))


def scatter(pillar_features, coords, nx, ny):
    """[M, 64] at (row, column) -> the canvas [64, ny, nx], zeros elsewhere."""
    canvas = torch.zeros(pillar_features.shape[1], ny * nx, dtype=pillar_features.dtype)
    canvas[:, coords[:, 0] * nx + coords[:, 1]] = pillar_features.t()
    return canvas.reshape(-1, ny, nx)


class PointPillarEncoder(nn.Module):
    """`encoder_m1`: the pillar feature net (the scatter has no parameters)."""

    def __init__(self, cfg):
        super().__init__()
        self.pillar_vfe = PillarVFE(cfg)


class BaseBEVBackbone(nn.Module):
    """Per level: ZeroPad(1), a strided 3x3 conv, BN, ReLU, then layer_nums[i] x (3x3 conv, BN,
    ReLU); a transposed conv (kernel = stride) + BN + ReLU from each level; the concat."""

    def __init__(self, cfg, c_in):
        super().__init__()
        nums, strides, filters = cfg["layer_nums"], cfg["layer_strides"], cfg["num_filters"]
        ups, up_filters = cfg["upsample_strides"], cfg["num_upsample_filter"]
        if not (len(nums) == len(strides) == len(filters) == len(ups) == len(up_filters)):
            raise ValueError("backbone: layer_nums, layer_strides, num_filters, upsample_strides and "
                             "num_upsample_filter need one entry per level")
        self.blocks, self.deblocks = nn.ModuleList(), nn.ModuleList()
        inputs = [c_in] + list(filters[:-1])
        for i, (n, s, c) in enumerate(zip(nums, strides, filters)):
            layers = [nn.ZeroPad2d(1), nn.Conv2d(inputs[i], c, 3, stride=s, padding=0, bias=False),
                      nn.BatchNorm2d(c, eps=BN_EPS), nn.ReLU()]
            for _ in range(n):
                layers += [nn.Conv2d(c, c, 3, padding=1, bias=False), nn.BatchNorm2d(c, eps=BN_EPS), nn.ReLU()]
            self.blocks.append(nn.Sequential(*layers))
            if ups[i] < 1:
                raise ValueError("backbone: upsample_strides below 1 are not supported")
            self.deblocks.append(nn.Sequential(
                nn.ConvTranspose2d(c, up_filters[i], ups[i], stride=ups[i], bias=False),
                nn.BatchNorm2d(up_filters[i], eps=BN_EPS), nn.ReLU()))

    def forward(self, x, trace=None):
        ups = []
        for i, (block, deblock) in enumerate(zip(self.blocks, self.deblocks)):
            x = block(x)
            ups.append(deblock(x))
            if trace is not None:
                trace[f"backbone.blocks.{i}"] = x
        return torch.cat(ups, dim=1)


class DoubleConv(nn.Module):
    def __init__(self, c_in, c_out, kernel, stride, padding):
        super().__init__()
        self.double_conv = nn.Sequential(nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=padding), nn.ReLU(),
                                         nn.Conv2d(c_out, c_out, 3, padding=1), nn.ReLU())

    def forward(self, x):
        return self.double_conv(x)


class Shrinker(nn.Module):
    """`shrinker_m1` (HEAL's DownsampleConv): one DoubleConv per entry of its lists."""

    def __init__(self, cfg):
        super().__init__()
        dims = [cfg["input_dim"]] + list(cfg["dim"])
        self.layers = nn.ModuleList([DoubleConv(dims[i], dims[i + 1], cfg["kernal_size"][i], cfg["stride"][i],
                                                cfg["padding"][i]) for i in range(len(cfg["dim"]))])

    def forward(self, x):
        for layer in self.layers:
            x = layer(x)
        return x


def pairwise_affine(transform, height_m, width_m):
    """HEAL's normalize_pairwise_tfm of T_{agent <- ego} (4x4, f64) for a range of height_m x
    width_m metres: the 2x3 theta of affine_grid (normalised coordinates)."""
    t = transform
    theta = torch.zeros(2, 3, dtype=torch.float64)
    theta[0, 0] = t[0, 0]
    theta[0, 1] = t[0, 1] * height_m / width_m
    theta[0, 2] = t[0, 3] / (width_m / 2)
    theta[1, 0] = t[1, 0] * width_m / height_m
    theta[1, 1] = t[1, 1]
    theta[1, 2] = t[1, 3] / (height_m / 2)
    return theta


def warp(features, thetas):
    """HEAL's warp_affine_simple: affine_grid in f64 (theta's dtype), cast to the features'
    dtype, then bilinear grid_sample with zeros outside, align_corners=False."""
    n, c, h, w = features.shape
    grid = F.affine_grid(thetas, [n, c, h, w], align_corners=False).to(features.dtype)
    return F.grid_sample(features, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


class LidarCoBEVMoE(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        lid = cfg["lidar"]
        self.nx, self.ny = grid_size(lid)
        self.encoder_m1 = PointPillarEncoder(lid)
        self.backbone_m1 = BaseBEVBackbone(lid["backbone"], lid["point_pillar_scatter"]["num_features"])
        self.shrinker_m1 = Shrinker(lid["shrink_header"])
        self.fusion_net = SwapFusionEncoder(cfg["fax_fusion"])
        if cfg.get("comoe"):
            self.comoe = CoMoE(cfg["comoe"], cfg["max_cav"])
            self.fusion_module = FusionModule(cfg["fusion_module"], cfg["max_cav"])
        else:
            self.comoe = None
            self.fusion_module = None
        det = cfg["detection"]
        a = det["anchor_number"]
        self.cls_head = nn.Conv2d(det["in_head"], a, 1)
        self.reg_head = nn.Conv2d(det["in_head"], 7 * a, 1)
        self.dir_head = nn.Conv2d(det["in_head"], det["dir_args"]["num_bins"] * a, 1)

    def agent_map(self, points, trace=None):
        """One agent's points [P, 4] -> its BEV map [C, H, W] (the shrinker's output)."""
        lid = self.cfg["lidar"]
        pts = remove_ego_points(np.asarray(points, np.float32), lid["ego_points_box"])
        features, coords, counts = voxelize(pts, lid)
        dtype = self.cls_head.weight.dtype
        f = torch.from_numpy(features).to(dtype)
        c = torch.from_numpy(coords)
        pf = self.encoder_m1.pillar_vfe(f, c, torch.from_numpy(counts))
        canvas = scatter(pf, c, self.nx, self.ny)
        up = self.backbone_m1(canvas[None], trace)
        bev = self.shrinker_m1(up)[0]
        if trace is not None:
            trace.setdefault("voxels", []).append((features, coords, counts))
            trace.setdefault("pillars", []).append(canvas)
            trace.setdefault("backbone", []).append(up[0])
        return bev

    def forward(self, points, point_offsets, poses=None, transforms=None, trace=None):
        """points [P, 4] (every agent's, each in its own lidar frame), point_offsets [N + 1];
        poses [N, 6] or transforms [N, 4, 4] (agent -> ego). Returns every stage and the heads'
        raw maps (decode them with reference.detection)."""
        cfg = self.cfg
        offsets = [int(o) for o in point_offsets]
        n = len(offsets) - 1
        distances = None
        if transforms is None:
            transforms = geometry.agent_transforms(poses)
            distances = geometry.pose_distances(poses)
        transforms = transforms.to(torch.float64)
        kept, dropped = geometry.select_agents(transforms, cfg["com_range"], cfg["max_cav"], distances)
        pts = np.asarray(points, np.float32)
        maps = {i: self.agent_map(pts[offsets[i]:offsets[i + 1]], trace) for i in range(n)}
        bev = torch.stack([maps[i] for i in range(n)])
        slots = cfg["max_cav"]
        c, h, w = bev.shape[1:]
        x = torch.zeros(slots, c, h, w, dtype=bev.dtype)
        x[:len(kept)] = bev[kept]
        cav_mask = torch.zeros(slots, dtype=bev.dtype)
        cav_mask[:len(kept)] = 1
        r = cfg["lidar"]["lidar_range"]
        height_m, width_m = r[4] - r[1], r[3] - r[0]
        thetas = torch.zeros(slots, 2, 3, dtype=torch.float64)
        thetas[:, 0, 0] = thetas[:, 1, 1] = 1.0
        for s, i in enumerate(kept):
            thetas[s] = pairwise_affine(torch.linalg.inv(transforms[i]), height_m, width_m)
        warped = warp(x, thetas)
        mask = cav_mask[:, None, None].expand(slots, h, w).clone()
        f_c = self.fusion_net(warped, mask)
        out = {"kept": kept, "dropped": dropped, "transforms": transforms, "thetas": thetas, "bev": bev,
               "cav_mask": cav_mask, "warped": warped, "f_c": f_c}
        if trace is not None:
            out["pillars"] = torch.stack(trace["pillars"])
        fused = f_c
        if self.comoe is not None:
            out.update(comoe_fusion(self.comoe, self.fusion_module, warped, cav_mask, f_c))
            fused = out["fused"]
        out["fused"] = fused
        out["cls"] = self.cls_head(fused[None])[0]
        out["reg"] = self.reg_head(fused[None])[0]
        out["dir"] = self.dir_head(fused[None])[0]
        return out


def flops(cfg, pillars):
    """Multiply-adds x 2 per stage of one agent and of the fusion (for the benchmarks)."""
    lid = cfg["lidar"]
    nx, ny = grid_size(lid)
    bb = lid["backbone"]
    out = {"pfn": 2 * pillars * lid["max_points_per_voxel"] * 10 * lid["pillar_vfe"]["num_filters"][0]}
    c_in, h, w = lid["point_pillar_scatter"]["num_features"], ny, nx
    total = 0
    for n, s, c, u, cu in zip(bb["layer_nums"], bb["layer_strides"], bb["num_filters"], bb["upsample_strides"],
                              bb["num_upsample_filter"]):
        h, w = math.ceil(h / s), math.ceil(w / s)
        total += 2 * h * w * 9 * c * (c_in + n * c) + 2 * (h * u) * (w * u) * c * cu
        c_in = c
    out["backbone"] = total
    sh = lid["shrink_header"]
    h0, w0 = h * bb["upsample_strides"][-1], w * bb["upsample_strides"][-1]
    hs, ws = math.ceil(h0 / sh["stride"][0]), math.ceil(w0 / sh["stride"][0])
    out["shrinker"] = 2 * hs * ws * 9 * sh["dim"][0] * (sh["input_dim"] + sh["dim"][0])
    return out
