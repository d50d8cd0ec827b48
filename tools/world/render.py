"""A vectorised numpy ray caster for pinhole cameras in a town.

Per camera: every box is projected to the image to find the pixels it may cover (the box's
corners in front of the near plane plus its edges clipped to that plane, so boxes beside or
around the camera are handled too); the (pixel, box) pairs of all boxes are tested in one go
with a slab test in each box's own frame (boxes are only rotated about z); the nearest hit wins
against the ground plane z = 0. Shading: the ground's colour from the town's material map with
value-noise texture, boxes' colours (building facades with windows), Lambert from a fixed sun
plus ambient, distance fog toward the horizon colour, a sky gradient, a little pixel noise.
"""
import math

import numpy as np

from .town import BUILDING, CANOPY, DIRT, GRASS, MAP_CELL, ROAD, SIDEWALK, VEHICLE_BODY, WHITE, YELLOW

NEAR = 0.05
SKY, GROUND = -1, -2  # ids of pixels that hit no box

# Per-pixel classes (render(..., labels=True)): what the backbone pretraining of tools/train.py
# learns to see, our stand-in for the ImageNet weights the official encoder starts from.
PIXEL_CLASSES = ("sky", "road", "marking", "other ground", "vehicle", "static object")
PX_SKY, PX_ROAD, PX_MARKING, PX_GROUND, PX_VEHICLE, PX_STATIC = range(6)

_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                   [0, 4], [1, 5], [2, 6], [3, 7]])


def lighting(rng):
    """Per-scene light and atmosphere."""
    overcast = rng.random() < 0.2
    az = rng.uniform(-math.pi, math.pi)
    el = math.radians(rng.uniform(25, 70))
    sun = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    if overcast:
        top = np.array([0.62, 0.65, 0.70]) * rng.uniform(0.9, 1.1)
        horizon = np.array([0.78, 0.79, 0.80]) * rng.uniform(0.92, 1.05)
        strength, ambient, fog = rng.uniform(0.2, 0.35), rng.uniform(0.55, 0.7), rng.uniform(120, 220)
    else:
        top = np.array([0.30, 0.50, 0.85]) * rng.uniform(0.85, 1.1, 3)
        horizon = np.array([0.74, 0.82, 0.92]) * rng.uniform(0.92, 1.05, 3)
        strength, ambient, fog = rng.uniform(0.55, 0.75), rng.uniform(0.32, 0.45), rng.uniform(180, 400)
    tint = np.array([1.0, 1.0, 1.0]) + rng.uniform(-0.04, 0.04, 3)
    return dict(sun=sun, sun_strength=float(strength), ambient=float(ambient), sky_top=np.clip(top, 0, 1),
                sky_horizon=np.clip(horizon, 0, 1), fog=float(fog), tint=tint,
                noise_seed=int(rng.integers(1 << 30)))


def _mat_vec(m, v):
    """m [3, 3] applied to vectors v [..., 3], written out (no BLAS: one thread, same bits)."""
    return np.stack([v[..., 0] * m[i, 0] + v[..., 1] * m[i, 1] + v[..., 2] * m[i, 2] for i in range(3)], axis=-1)


def _hash01(ix, iy, seed):
    """Deterministic per-lattice-point noise in [0, 1)."""
    h = (ix.astype(np.int64) * 374761393 + iy.astype(np.int64) * 668265263 + seed * 1442695041) & 0xFFFFFFFF
    h = ((h ^ (h >> 13)) * 1274126177) & 0xFFFFFFFF
    h = h ^ (h >> 16)
    return h.astype(np.float64) / 4294967296.0


def value_noise(xy, scale, seed):
    """Smooth noise in [-1, 1] with features of about `scale` metres."""
    p = xy / scale
    i = np.floor(p)
    f = p - i
    f = f * f * (3 - 2 * f)
    ix, iy = i[:, 0].astype(np.int64), i[:, 1].astype(np.int64)
    a = _hash01(ix, iy, seed)
    b = _hash01(ix + 1, iy, seed)
    c = _hash01(ix, iy + 1, seed)
    d = _hash01(ix + 1, iy + 1, seed)
    top = a + (b - a) * f[:, 0]
    bot = c + (d - c) * f[:, 0]
    return (top + (bot - top) * f[:, 1]) * 2 - 1


class World:
    """What the renderer needs of a town, prepared once per scene: its boxes (with corners),
    the ground materials and palette, and the light."""

    def __init__(self, town, light):
        self.town = town
        self.light = light
        self.boxes = town.boxes()
        b = self.boxes
        self.corners = b.corners()
        self.cos, self.sin = np.cos(b.yaw), np.sin(b.yaw)
        self.radius = np.linalg.norm(b.half, axis=1)
        town.material_map()

    def ground_material(self, pts, exact=None):
        """[n] materials of ground points [n, 2]: from the material map, or, where `exact`
        (pixels finer than the map's cells), from the town's surface."""
        mat = self.town.material_at(pts)
        if exact is not None and exact.any():
            mat[exact] = self.town.surface(pts[exact])
        return mat

    def ground_colour(self, pts, exact=None, mat=None):
        """[n, 3] colours of ground points [n, 2] (before lighting), of materials `mat` (else
        ground_material's)."""
        seed = self.light["noise_seed"]
        if mat is None:
            mat = self.ground_material(pts, exact)
        col = self.town.palette[mat].copy()
        n1 = value_noise(pts, 3.0, seed)
        n2 = value_noise(pts, 0.6, seed + 1)
        n3 = value_noise(pts, 0.12, seed + 2)
        natural = (mat == GRASS) | (mat == DIRT)
        amp1 = np.where(natural, 0.16, 0.06)
        amp2 = np.where(natural, 0.12, 0.05)
        amp3 = np.where(mat == ROAD, 0.07, np.where(natural, 0.10, 0.05))
        shade = 1 + amp1 * n1 + amp2 * n2 + amp3 * n3
        paint = (mat == WHITE) | (mat == YELLOW)
        shade = np.where(paint, 0.93 + 0.07 * n2, shade)
        shade = np.where(mat == SIDEWALK, shade * (1 - 0.05 * (value_noise(pts, 1.5, seed + 3) > 0.6)), shade)
        return col * shade[:, None]

    def render(self, K, cam_to_world, size, rng=None, exclude_owner=None, return_ids=False, labels=False):
        """A u8 RGB image [size, size, 3] of the camera with intrinsics K (pixels of `size`) and
        pose cam_to_world (4x4; camera axes x right, y down, z forward). Pixel (u, v) is the ray
        through its centre (u + 0.5, v + 0.5). exclude_owner: a vehicle index whose boxes are
        not drawn (the camera's own vehicle). return_ids: also the per-pixel box index (SKY,
        GROUND for none) and the distance along the ray. labels: also the per-pixel class
        [size, size] u8 (PIXEL_CLASSES) and the distance along the ray (inf for sky)."""
        S = int(size)
        light = self.light
        R = cam_to_world[:3, :3]
        C = cam_to_world[:3, 3]
        uu, vv = np.meshgrid(np.arange(S) + 0.5, np.arange(S) + 0.5, indexing="xy")
        pix = np.stack([uu.ravel(), vv.ravel(), np.ones(S * S)], 0)
        dirs_cam = _mat_vec(np.linalg.inv(K), pix.T)
        dirs = _mat_vec(R, dirs_cam)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        npix = S * S

        # ground
        dz = dirs[:, 2]
        down = dz < -1e-6
        t_ground = np.full(npix, np.inf)
        t_ground[down] = -C[2] / dz[down]
        tbuf = t_ground.copy()
        ids = np.full(npix, SKY, dtype=np.int64)
        ids[down] = GROUND

        # boxes: cull, then the pixel rectangles each may cover
        b = self.boxes
        keep = np.ones(len(b), dtype=bool)
        if exclude_owner is not None:
            keep &= b.owner != exclude_owner
        far = light["fog"] * 4.5
        dist = np.linalg.norm(b.centre - C, axis=1)
        keep &= dist - self.radius < far
        cand = np.nonzero(keep)[0]
        hit_data = None
        if len(cand):
            cc = _mat_vec(R.T, self.corners[cand] - C)  # [n, 8, 3] camera frame
            z = cc[..., 2]
            front = z > NEAR
            any_front = front.any(1)
            cand, cc, z, front = cand[any_front], cc[any_front], z[any_front], front[any_front]
        if len(cand):
            a, bb = cc[:, _EDGES[:, 0]], cc[:, _EDGES[:, 1]]
            za, zb = a[..., 2], bb[..., 2]
            crosses = (za > NEAR) != (zb > NEAR)
            with np.errstate(divide="ignore", invalid="ignore"):
                f = np.where(crosses, (NEAR - za) / (zb - za), 0.0)
            clip = a + f[..., None] * (bb - a)
            pts = np.concatenate([cc, clip], axis=1)
            valid = np.concatenate([front, crosses], axis=1)
            zz = np.maximum(pts[..., 2], NEAR)
            fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
            u = fx * pts[..., 0] / zz + cx
            v = fy * pts[..., 1] / zz + cy
            umin = np.where(valid, u, np.inf).min(1)
            umax = np.where(valid, u, -np.inf).max(1)
            vmin = np.where(valid, v, np.inf).min(1)
            vmax = np.where(valid, v, -np.inf).max(1)
            u0 = np.clip(np.floor(umin - 0.5), 0, S).astype(np.int64)
            u1 = np.clip(np.ceil(umax - 0.5), -1, S - 1).astype(np.int64)
            v0 = np.clip(np.floor(vmin - 0.5), 0, S).astype(np.int64)
            v1 = np.clip(np.ceil(vmax - 0.5), -1, S - 1).astype(np.int64)
            w = u1 - u0 + 1
            h = v1 - v0 + 1
            ok = (w > 0) & (h > 0)
            cand, u0, v0, w, h = cand[ok], u0[ok], v0[ok], w[ok], h[ok]
            area = w * h
            total = int(area.sum())
            if total:
                box = np.repeat(np.arange(len(cand)), area)
                start = np.cumsum(area) - area
                k = np.arange(total) - start[box]
                pu = u0[box] + k % w[box]
                pv = v0[box] + k // w[box]
                p = pv * S + pu
                bi = cand[box]
                cs, sn = self.cos[bi], self.sin[bi]
                oc = C - b.centre[bi]
                ox = cs * oc[:, 0] + sn * oc[:, 1]
                oy = -sn * oc[:, 0] + cs * oc[:, 1]
                oz = oc[:, 2]
                d = dirs[p]
                dx = cs * d[:, 0] + sn * d[:, 1]
                dy = -sn * d[:, 0] + cs * d[:, 1]
                dzz = d[:, 2]
                hx, hy, hz = b.half[bi, 0], b.half[bi, 1], b.half[bi, 2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    ix = 1.0 / np.where(dx == 0, 1e-12, dx)
                    iy = 1.0 / np.where(dy == 0, 1e-12, dy)
                    iz = 1.0 / np.where(dzz == 0, 1e-12, dzz)
                    tx1, tx2 = (-hx - ox) * ix, (hx - ox) * ix
                    ty1, ty2 = (-hy - oy) * iy, (hy - oy) * iy
                    tz1, tz2 = (-hz - oz) * iz, (hz - oz) * iz
                lx, ly, lz = np.minimum(tx1, tx2), np.minimum(ty1, ty2), np.minimum(tz1, tz2)
                enter = np.maximum(np.maximum(lx, ly), lz)
                leave = np.minimum(np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2)), np.maximum(tz1, tz2))
                hit = (leave >= enter) & (enter > NEAR)
                if hit.any():
                    sel = np.nonzero(hit)[0]
                    t = enter[sel]
                    p = p[sel]
                    np.minimum.at(tbuf, p, t)
                    win = t <= tbuf[p]
                    sel, t, p = sel[win], t[win], p[win]
                    axis = np.where((lx[sel] >= ly[sel]) & (lx[sel] >= lz[sel]), 0,
                                    np.where(ly[sel] >= lz[sel], 1, 2))
                    dsel = np.stack([dx[sel], dy[sel], dzz[sel]], 1)
                    sign = -np.sign(dsel[np.arange(len(sel)), axis])
                    local = np.stack([ox[sel], oy[sel], oz[sel]], 1) + t[:, None] * dsel
                    ids[p] = bi[sel]
                    hit_data = (p, bi[sel], axis, sign, local)

        # shading
        col = np.zeros((npix, 3))
        sun = light["sun"]
        amb, strength = light["ambient"], light["sun_strength"]
        cls = np.full(npix, PX_SKY, dtype=np.uint8)
        g = ids == GROUND
        if g.any():
            gp = C[:2] + tbuf[g, None] * dirs[g, :2]
            exact = tbuf[g] / K[0, 0] < 1.5 * MAP_CELL
            mat = self.ground_material(gp, exact)
            col[g] = self.ground_colour(gp, mat=mat) * (amb + strength * max(sun[2], 0.0) * 1.25)
            cls[g] = np.where(mat == ROAD, PX_ROAD, np.where((mat == WHITE) | (mat == YELLOW), PX_MARKING, PX_GROUND))
        hit_box = ids >= 0
        cls[hit_box] = np.where(b.kind[ids[hit_box]] >= VEHICLE_BODY, PX_VEHICLE, PX_STATIC)
        bx = ids >= 0
        if hit_data is not None and bx.any():
            p, bi, axis, sign, local = hit_data
            # keep, per pixel, the pair that ids[] kept
            final = ids[p] == bi
            p, bi, axis, sign, local = p[final], bi[final], axis[final], sign[final], local[final]
            base = b.colour[bi].copy()
            cs, sn = self.cos[bi], self.sin[bi]
            nrm = np.zeros((len(p), 3))
            nrm[axis == 0] = np.stack([cs, sn, np.zeros_like(cs)], 1)[axis == 0]
            nrm[axis == 1] = np.stack([-sn, cs, np.zeros_like(cs)], 1)[axis == 1]
            nrm[axis == 2] = np.array([0.0, 0.0, 1.0])
            nrm *= sign[:, None]
            kind = b.kind[bi]
            half = b.half[bi]
            build = (kind == BUILDING) & (axis < 2)
            if build.any():
                fh, sp = b.window[bi, 0], b.window[bi, 1]
                along = np.where(axis == 0, local[:, 1] + half[:, 1], local[:, 0] + half[:, 0])
                span = np.where(axis == 0, 2 * half[:, 1], 2 * half[:, 0])
                zz = local[:, 2] + half[:, 2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    zf = np.mod(zz, np.where(fh > 0, fh, 1.0))
                    af = np.mod(along, np.where(sp > 0, sp, 1.0))
                window = build & (fh > 0) & (zf > 0.9) & (zf < 2.3) & (af > 0.55) & (af < sp - 0.55) & \
                    (zz < 2 * half[:, 2] - 0.6) & (along > 0.8) & (along < span - 0.8)
                glass = np.array([0.13, 0.17, 0.23]) + 0.25 * light["sky_top"][None] * 0.5
                base[window] = glass * (1 + 0.15 * value_noise(local[window][:, :2] + bi[window, None] * 17.0,
                                                                   5.0, light["noise_seed"] + 5))[:, None]
            roof = (kind == BUILDING) & (axis == 2)
            base[roof] = base[roof] * 0.75 + 0.12
            leaf = kind == CANOPY
            if leaf.any():
                base[leaf] *= (1 + 0.18 * value_noise(local[leaf][:, [0, 2]] + local[leaf][:, [1, 1]] * 0.7,
                                                      0.5, light["noise_seed"] + 6))[:, None]
            lam = np.maximum(nrm[:, 0] * sun[0] + nrm[:, 1] * sun[1] + nrm[:, 2] * sun[2], 0.0)
            shade = amb + strength * lam + 0.08 * nrm[:, 2]
            col[p] = base * shade[:, None]
        # fog and sky
        hitmask = ids != SKY
        dist = np.where(hitmask, tbuf, np.inf)
        fogf = 1 - np.exp(-np.where(hitmask, dist, 0.0) / light["fog"])
        horizon = light["sky_horizon"]
        col = col * (1 - fogf[:, None]) + horizon[None] * fogf[:, None]
        sky = ~hitmask
        if sky.any():
            e = np.clip(dz[sky], 0, 1) ** 0.6
            col[sky] = horizon[None] * (1 - e[:, None]) + light["sky_top"][None] * e[:, None]
        col *= light["tint"][None]
        if rng is not None:
            col *= rng.uniform(0.95, 1.05)
            col += rng.normal(0.0, 0.012, col.shape)
        img = np.clip(np.round(col * 255.0), 0, 255).astype(np.uint8).reshape(S, S, 3)
        out = (img,)
        if return_ids:
            out += (ids.reshape(S, S), dist.reshape(S, S))
        if labels:
            out += (cls.reshape(S, S), dist.reshape(S, S))
        return out if len(out) > 1 else img
