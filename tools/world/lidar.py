"""LiDAR scenes of the world (docs/numerics.md section 10): a vehicle and a roadside unit near a
town's centre (its junction where it has one), each a spinning LiDAR ray-cast against the
town's boxes and ground, with truth boxes of every other vehicle in the ego's frame.

Conventions (the LiDAR track's, DAIR-V2X's): a right-handed world (x east, y north, z up), an
agent's lidar frame x forward, y left, z up, its origin LIDAR_FRAME_HEIGHT above the ground
under the sensor; poses [x, y, z, roll, yaw, pitch] of that frame (degrees; roll = pitch = 0).
The roadside unit's sensor sits on a pole RSU_HEIGHT up, but its points are given in a level
frame at the vehicle's height (DAIR's "virtual lidar" idea), so that both agents' pillar grids
cut the same heights. Points: x, y, z and an intensity in [0, 1] (DAIR's raw value / 256), in
ray order (beam by beam, each sweeping the azimuths). Truth boxes [x, y, z, h, w, l, yaw] in
the ego's lidar frame, z the box's centre.
"""
import math

import numpy as np

from .render import World, lighting
from .town import (BUILDING, CANOPY, DIRT, GRASS, ROAD, SIDEWALK, TRUNK, VEHICLE_BODY, VEHICLE_DARK,
                   VEHICLE_GLASS, WALL, WHITE, YELLOW, NoRoom, Town, rng_for, wrap_angle)

LIDAR_FRAME_HEIGHT = 1.9
RSU_HEIGHT = 5.5
MAX_RANGE = 120.0
VEHICLE_BEAMS = (64, -25.0, 15.0, 1600)   # beams, lowest and highest elevation (deg), azimuth steps
RSU_BEAMS = (80, -55.0, 5.0, 1440)
RANGE_NOISE = 0.02                        # metres, along the ray
CHUNK = 2048                              # rays per slab-test batch

_GROUND_INTENSITY = {GRASS: 0.08, DIRT: 0.14, SIDEWALK: 0.25, ROAD: 0.12, WHITE: 0.75, YELLOW: 0.7}
_BOX_INTENSITY = {BUILDING: 0.22, TRUNK: 0.15, CANOPY: 0.1, WALL: 0.2, VEHICLE_BODY: 0.4,
                  VEHICLE_GLASS: 0.05, VEHICLE_DARK: 0.1}


def beam_directions(beams, lo, hi, steps):
    """[beams * steps, 3] unit rays, beam by beam from the lowest, azimuth from straight ahead
    counter-clockwise."""
    el = np.radians(np.linspace(lo, hi, beams))
    az = np.arange(steps) * (2 * math.pi / steps)
    e, a = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)


def cast(world, origin, dirs, exclude_owner=None):
    """Nearest hit of each ray from `origin` (world): (distance, box index or -1 for the ground,
    -2 for nothing within MAX_RANGE)."""
    b = world.boxes
    t_best = np.full(len(dirs), np.inf)
    hit = np.full(len(dirs), -2, dtype=np.int64)
    down = dirs[:, 2] < -1e-9
    t_ground = np.where(down, -origin[2] / np.where(down, dirs[:, 2], -1.0), np.inf)
    ground = t_ground <= MAX_RANGE
    t_best[ground] = t_ground[ground]
    hit[ground] = -1
    keep = np.linalg.norm(b.centre[:, :2] - origin[:2], axis=1) - world.radius < MAX_RANGE
    if exclude_owner is not None:
        keep &= b.owner != exclude_owner
    cand = np.nonzero(keep)[0]
    cs, sn = world.cos[cand], world.sin[cand]
    oc = origin[None] - b.centre[cand]
    ox = cs * oc[:, 0] + sn * oc[:, 1]
    oy = -sn * oc[:, 0] + cs * oc[:, 1]
    oz = oc[:, 2]
    half = b.half[cand]
    for s in range(0, len(dirs), CHUNK):
        d = dirs[s:s + CHUNK]
        dx = cs[None] * d[:, :1] + sn[None] * d[:, 1:2]
        dy = -sn[None] * d[:, :1] + cs[None] * d[:, 1:2]
        dz = np.broadcast_to(d[:, 2:3], dx.shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            enter = np.full(dx.shape, -np.inf)
            leave = np.full(dx.shape, np.inf)
            for o, dd, h in ((ox, dx, half[:, 0]), (oy, dy, half[:, 1]), (oz, dz, half[:, 2])):
                inv = 1.0 / np.where(dd == 0, 1e-12, dd)
                t1, t2 = (-h - o) * inv, (h - o) * inv
                enter = np.maximum(enter, np.minimum(t1, t2))
                leave = np.minimum(leave, np.maximum(t1, t2))
        ok = (leave >= enter) & (enter > 0.05)
        t = np.where(ok, enter, np.inf)
        j = t.argmin(axis=1)
        tj = t[np.arange(len(d)), j]
        better = tj < t_best[s:s + CHUNK]
        t_best[s:s + CHUNK][better] = tj[better]
        hit[s:s + CHUNK][better] = cand[j[better]]
    return t_best, hit


def rsu_site(town, ego):
    """A sidewalk spot near the town's centre, clear of buildings, within 45 m of the ego."""
    rng = rng_for(town.seed, 40 + 1000 * town.variant)
    e = np.array([ego["x"], ego["y"]])
    for _ in range(400):
        r, a = rng.uniform(6.0, 30.0), rng.uniform(-math.pi, math.pi)
        p = np.array([r * math.cos(a), r * math.sin(a)])
        if np.linalg.norm(p - e) > 45.0 or town.surface(p[None])[0] != SIDEWALK:
            continue
        st = town.static
        d = p[None] - st.centre[:, :2]
        c, s = np.cos(st.yaw), np.sin(st.yaw)
        lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        if ((np.abs(lx) < st.half[:, 0] + 0.5) & (np.abs(ly) < st.half[:, 1] + 0.5)).any():
            continue
        return p, float(rng.uniform(-math.pi, math.pi))
    return None


def frame_points(world, town, origin_frame, yaw, sensor_z, dirs, rng, exclude_owner=None):
    """One sensor's points [P, 4] f32 in its level frame (origin_frame at LIDAR_FRAME_HEIGHT)."""
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    wd = dirs @ rot.T
    sensor = np.array([origin_frame[0], origin_frame[1], sensor_z])
    t, hit = cast(world, sensor, wd, exclude_owner)
    ok = hit > -2
    t = t[ok] + rng.normal(0.0, RANGE_NOISE, ok.sum())
    hit = hit[ok]
    pts = sensor[None] + t[:, None] * wd[ok]
    inten = np.empty(len(pts))
    g = hit == -1
    mat = town.surface(pts[g, :2])
    inten[g] = np.vectorize(_GROUND_INTENSITY.get)(mat)
    kinds = world.boxes.kind[hit[~g]]
    inten[~g] = np.vectorize(_BOX_INTENSITY.get)(kinds)
    inten = np.clip(inten * (1 - 0.4 * t / MAX_RANGE) + rng.normal(0, 0.02, len(t)), 0, 1)
    local = (pts - np.array([origin_frame[0], origin_frame[1], LIDAR_FRAME_HEIGHT])) @ rot
    return np.concatenate([local, inten[:, None]], axis=1).astype(np.float32)


def truth_boxes(town, ego, skip):
    """Every vehicle but `skip` as [x, y, z, h, w, l, yaw] in the ego's lidar frame."""
    c, s = math.cos(ego["yaw"]), math.sin(ego["yaw"])
    rows = []
    for i, v in enumerate(town.vehicles):
        if i == skip:
            continue
        dx, dy = v["x"] - ego["x"], v["y"] - ego["y"]
        rows.append([c * dx + s * dy, -s * dx + c * dy, v["height"] / 2 - LIDAR_FRAME_HEIGHT, v["height"],
                     v["width"], v["length"], float(wrap_angle(v["yaw"] - ego["yaw"]))])
    return np.array(rows, dtype=np.float32).reshape(-1, 7)


def lidar_scene(seed):
    """dict: points [P, 4] f32 (the vehicle's, then the roadside unit's), point_offsets [3],
    poses [2, 6] f64 (ego first), gt_boxes [K, 7] f32, seed."""
    for variant in range(100):
        try:
            town = Town(seed, variant)
        except NoRoom:
            continue
        ego = town.vehicles[town.ego]
        site = rsu_site(town, ego)
        if site is not None:
            break
    else:
        raise NoRoom(f"seed {seed}: no town variant has room for a roadside unit")
    world = World(town, lighting(rng_for(seed, 6)))
    rng = rng_for(seed, 41)
    veh = frame_points(world, town, (ego["x"], ego["y"]), ego["yaw"], LIDAR_FRAME_HEIGHT,
                       beam_directions(*VEHICLE_BEAMS), rng, exclude_owner=town.ego)
    (rx, ry), ryaw = site
    rsu = frame_points(world, town, (rx, ry), ryaw, RSU_HEIGHT, beam_directions(*RSU_BEAMS), rng)
    poses = np.array([[ego["x"], ego["y"], LIDAR_FRAME_HEIGHT, 0.0, math.degrees(ego["yaw"]), 0.0],
                      [rx, ry, LIDAR_FRAME_HEIGHT, 0.0, math.degrees(ryaw), 0.0]])
    return {"points": np.concatenate([veh, rsu]), "point_offsets": np.array([0, len(veh), len(veh) + len(rsu)]),
            "poses": poses, "gt_boxes": truth_boxes(town, ego, town.ego), "seed": np.array(seed, dtype=np.int64),
            "layout": town.layout}
