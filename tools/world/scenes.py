"""Scenes: a town, 2 to 5 connected vehicles in it, their cameras' images and calibrations, their
poses in OPV2V's convention and each one's BEV ground truth in its own frame.

Conventions (the contract with the runtime):
* world: right-handed, x east, y north, z up; a vehicle frame: x forward, y left, z up, origin
  on the ground at the footprint centre.
* poses [x, y, z, roll, yaw, pitch] in CARLA's left-handed world (OPV2V `lidar_pose`):
  y_carla = -y_world, yaw_carla = -heading (degrees), z = LIDAR_HEIGHT, roll = pitch = 0.
* cameras front, left, right, back at yaw 0, +90, -90, 180 degrees; extrinsics camera ->
  the camera's own vehicle frame, camera axes x right, y down, z forward; K = [[f, 0, S/2],
  [0, f, S/2], [0, 0, 1]], f = (S/2) / tan(fov/2).
* ground truth: 256 x 256 cells of 0.390625 m (100 m) around the vehicle, cell (r, c) at
  x_forward = (GT_ROW0 - r) * res, y_left = (GT_COL0 - c) * res: row 0 the front, column 0
  the left. The vehicle sits half a fusion cell (1.5625 m) off the map's centre, forward and
  to the right (GT_ROW0 = 123.5, GT_COL0 = 131.5, not 127.5): there lies the pivot of the
  official STTF warp (pixel (16, 16) of its transposed, flipped 32 x 32 frame), so that a
  collaborator's map lands on the ego's for every relative heading. With maps centred on the
  vehicle a turned collaborator's lands (R - I)(0.5, 0.5) cells off: 3.1 m at 90 degrees,
  4.4 m at 180 (tools/test_world.py measures both).
"""
import io
import math
import os
import sys
import zipfile

import numpy as np

from .render import World, lighting
from .town import CAR, ROAD, VAN, WHITE, YELLOW, NoRoom, Town, rng_for, wrap_angle

GT_SIZE = 256
GT_RES = 0.390625
# The vehicle's position in ground-truth cell units (centre of cell r at x_forward =
# (GT_ROW0 - r) * GT_RES): at the official warp's pivot, see the module's docstring.
GT_ROW0 = 123.5
GT_COL0 = 131.5
LIDAR_HEIGHT = 1.9
CAMERA_YAWS = (0.0, 90.0, -90.0, 180.0)  # front, left, right, back
CAMERA_NAMES = ("front", "left", "right", "back")
FOV = 110.0
CAMERA_HEIGHT = 1.7
KEYS = ("images", "intrinsics", "extrinsics", "poses", "gt_dynamic", "gt_static")
PIXEL_KEYS = ("pixel_labels", "pixel_depth")  # written with --labels

# camera axes (x right, y down, z forward) in the vehicle frame of a front camera, as columns
_FRONT = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def vehicle_to_world(v):
    """4x4 of a vehicle dict (world x, y, yaw; frame origin on the ground)."""
    m = np.eye(4)
    m[:3, :3] = rot_z(v["yaw"])
    m[0, 3], m[1, 3] = v["x"], v["y"]
    return m


def carla_pose(v):
    """[x, y, z, roll, yaw, pitch] of a vehicle in CARLA's left-handed convention."""
    yaw = -math.degrees(v["yaw"])
    yaw = (yaw + 180.0) % 360.0 - 180.0
    return np.array([v["x"], -v["y"], LIDAR_HEIGHT, 0.0, yaw, 0.0])


def camera_rig(v, rng):
    """(intrinsics [4, 3, 3] for a unit image size scale, extrinsics [4, 4, 4]) of a vehicle:
    fov and yaw jittered a little per camera. Intrinsics are returned per pixel of size 1
    (f/S, 0.5): multiply the first two rows by the image size."""
    L, W = v["length"], v["width"]
    mounts = [(L / 2 - 0.25, 0.0), (0.0, W / 2 - 0.05), (0.0, -(W / 2 - 0.05)), (-(L / 2 - 0.25), 0.0)]
    ks, es = [], []
    for (mx, my), yaw in zip(mounts, CAMERA_YAWS):
        fov = math.radians(FOV + rng.uniform(-1.0, 1.0))
        f = 0.5 / math.tan(fov / 2)
        ks.append(np.array([[f, 0.0, 0.5], [0.0, f, 0.5], [0.0, 0.0, 1.0]]))
        e = np.eye(4)
        e[:3, :3] = rot_z(math.radians(yaw + rng.uniform(-1.0, 1.0))) @ _FRONT
        e[:3, 3] = (mx, my, CAMERA_HEIGHT + rng.uniform(-0.03, 0.03))
        es.append(e)
    return np.stack(ks), np.stack(es)


def scale_intrinsics(k_unit, size):
    k = k_unit.copy()
    k[..., :2, :] *= size
    return k


def gt_cells(row0=GT_ROW0, col0=GT_COL0):
    """[256, 256, 2] (x_forward, y_left) of the ground-truth cells' centres; the vehicle at
    (row0, col0) in cell units (default: the STTF pivot, see the module's docstring)."""
    xf, yl = np.meshgrid((row0 - np.arange(GT_SIZE)) * GT_RES, (col0 - np.arange(GT_SIZE)) * GT_RES,
                         indexing="ij")
    return np.stack([xf, yl], axis=-1)


def gt_dynamic(town, v, row0=GT_ROW0, col0=GT_COL0):
    """u8 [256, 256]: 1 where some vehicle's footprint covers the cell centre; the vehicle v at
    (row0, col0) in cell units (default: the STTF pivot)."""
    out = np.zeros((GT_SIZE, GT_SIZE), dtype=np.uint8)
    cs, hs, ys = town.footprints()
    c, s = math.cos(v["yaw"]), math.sin(v["yaw"])
    d = cs - np.array([v["x"], v["y"]])
    lx = c * d[:, 0] + s * d[:, 1]
    ly = -s * d[:, 0] + c * d[:, 1]
    lyaw = ys - v["yaw"]
    reach = np.linalg.norm(hs, axis=1)
    half = GT_SIZE / 2 * GT_RES + 2 * GT_RES  # the map reaches at most 51.6 m from the vehicle
    for j in np.nonzero((np.abs(lx) < half + reach) & (np.abs(ly) < half + reach))[0]:
        # rows/cols the footprint may touch
        r0 = int(np.clip(math.floor(row0 - (lx[j] + reach[j]) / GT_RES), 0, GT_SIZE))
        r1 = int(np.clip(math.ceil(row0 - (lx[j] - reach[j]) / GT_RES) + 1, 0, GT_SIZE))
        c0 = int(np.clip(math.floor(col0 - (ly[j] + reach[j]) / GT_RES), 0, GT_SIZE))
        c1 = int(np.clip(math.ceil(col0 - (ly[j] - reach[j]) / GT_RES) + 1, 0, GT_SIZE))
        if r0 >= r1 or c0 >= c1:
            continue
        xf = (row0 - np.arange(r0, r1))[:, None] * GT_RES - lx[j]
        yl = (col0 - np.arange(c0, c1))[None, :] * GT_RES - ly[j]
        cy, sy = math.cos(lyaw[j]), math.sin(lyaw[j])
        a = np.abs(cy * xf + sy * yl) <= hs[j, 0]
        b = np.abs(-sy * xf + cy * yl) <= hs[j, 1]
        out[r0:r1, c0:c1] |= (a & b).astype(np.uint8)
    return out


def gt_static(town, v, row0=GT_ROW0, col0=GT_COL0):
    """u8 [256, 256]: 0 background, 1 road, 2 lane markings (a painted line within half a cell
    plus half its width of the cell centre); the vehicle v at (row0, col0) in cell units."""
    cells = gt_cells(row0, col0).reshape(-1, 2)
    c, s = math.cos(v["yaw"]), math.sin(v["yaw"])
    world = np.stack([v["x"] + c * cells[:, 0] - s * cells[:, 1], v["y"] + s * cells[:, 0] + c * cells[:, 1]], 1)
    mat = town.surface(world, grow=GT_RES / 2)
    out = np.zeros(len(mat), dtype=np.uint8)
    out[mat == ROAD] = 1
    out[(mat == WHITE) | (mat == YELLOW)] = 2
    return out.reshape(GT_SIZE, GT_SIZE)


def pick_agents(town, n, rng):
    """Vehicle indices, ego first: the town's ego, then n-1 driving cars/vans 8-50 m from it,
    preferring ones on another road or heading another way (to see around corners) and farther
    ones (to see past occluders)."""
    ego = town.ego
    e = town.vehicles[ego]
    cand, weight = [], []
    for i, v in enumerate(town.vehicles):
        if i == ego or not v["driving"] or v["type"] not in (CAR, VAN):
            continue
        dist = math.hypot(v["x"] - e["x"], v["y"] - e["y"])
        if 8.0 <= dist <= 50.0:
            turn = abs(float(wrap_angle(v["yaw"] - e["yaw"])))
            other = v["group"] != e["group"] or (0.5 < turn < math.pi - 0.5)
            cand.append(i)
            weight.append(1.0 + 2.0 * other + (dist > 20.0))
    n = min(n, len(cand) + 1)
    if n <= 1:
        return [ego]
    w = np.array(weight)
    chosen = rng.choice(len(cand), size=n - 1, replace=False, p=w / w.sum())
    return [ego] + [cand[k] for k in sorted(chosen)]


class Scene:
    """A scene for one seed: town, agents (vehicle indices, ego first), per-agent camera rigs,
    light. Renders on demand."""

    def __init__(self, seed, image_size=128, agents=None):
        self.seed = int(seed)
        self.size = int(image_size)
        rng = rng_for(seed, 4)
        n = int(rng.integers(2, 6)) if agents is None else int(agents)
        # Every seed gives a valid scene: a town without room for an ego or for n agents is
        # replaced by the seed's next variant (rare: about 1 seed in 200 for the ego).
        for variant in range(100):
            try:
                self.town = Town(seed, variant)
            except NoRoom:
                continue
            self.agents = pick_agents(self.town, n, rng if variant == 0 else rng_for(seed, 4 + 1000 * variant))
            if len(self.agents) == n:
                break
        else:
            raise NoRoom(f"seed {seed}: no town variant holds {n} agents")
        rig_rng = rng_for(seed, 5)
        self.vehicles = [self.town.vehicles[i] for i in self.agents]
        rigs = [camera_rig(v, rig_rng) for v in self.vehicles]
        self.intrinsics = np.stack([scale_intrinsics(k, self.size) for k, _ in rigs])
        self.extrinsics = np.stack([e for _, e in rigs])
        self.poses = np.stack([carla_pose(v) for v in self.vehicles])
        self.light = lighting(rng_for(seed, 6))
        self._world = None

    @property
    def world(self):
        if self._world is None:
            self._world = World(self.town, self.light)
        return self._world

    def camera_to_world(self, a, c):
        return vehicle_to_world(self.vehicles[a]) @ self.extrinsics[a, c]

    def render(self, a, c, return_ids=False, size=None, labels=False):
        """Agent a's camera c (its own vehicle not drawn); see World.render for return_ids and
        labels."""
        size = self.size if size is None else int(size)
        k = self.intrinsics[a, c] if size == self.size else scale_intrinsics(self.intrinsics[a, c] / np.array(
            [[self.size], [self.size], [1.0]]), size)
        rng = rng_for(self.seed, 100 + 4 * a + c)
        return self.world.render(k, self.camera_to_world(a, c), size, rng=rng, exclude_owner=self.agents[a],
                                 return_ids=return_ids, labels=labels)

    def images(self):
        return np.stack([np.stack([self.render(a, c) for c in range(4)]) for a in range(len(self.agents))])

    def images_and_labels(self):
        """images [N, 4, S, S, 3] u8, per-pixel classes [N, 4, S, S] u8 (render.PIXEL_CLASSES)
        and distances along the rays [N, 4, S, S] f16 (inf for sky), from one render each."""
        out = [[self.render(a, c, labels=True) for c in range(4)] for a in range(len(self.agents))]
        return tuple(np.stack([np.stack([o[k] for o in row]) for row in out]) for k in range(3))

    def gt(self):
        dyn = np.stack([gt_dynamic(self.town, v) for v in self.vehicles])
        sta = np.stack([gt_static(self.town, v) for v in self.vehicles])
        return dyn, sta

    def arrays(self, labels=False):
        """The scene's arrays (make_scene); labels: also `pixel_labels` and `pixel_depth`
        (images_and_labels), for the backbone pretraining."""
        dyn, sta = self.gt()
        extra = {}
        if labels:
            images, cls, depth = self.images_and_labels()
            extra = {"pixel_labels": cls, "pixel_depth": depth.astype(np.float16)}
        else:
            images = self.images()
        return {"images": images, **extra, "intrinsics": self.intrinsics.copy(), "extrinsics": self.extrinsics.copy(),
                "poses": self.poses.copy(), "gt_dynamic": dyn, "gt_static": sta,
                "seed": np.array(self.seed, dtype=np.int64)}


def make_scene(seed, image_size=128, agents=None):
    """dict of numpy arrays: images [N, 4, S, S, 3] u8, intrinsics [N, 4, 3, 3] f64, extrinsics
    [N, 4, 4, 4] f64 (camera -> own vehicle), poses [N, 6] f64 (CARLA convention), gt_dynamic
    and gt_static [N, 256, 256] u8 (each agent's own frame), seed (int64 scalar). `agents`:
    how many connected vehicles (default: 2 to 5 drawn from the seed)."""
    return Scene(seed, image_size, agents).arrays()


def write_npz(path, scene):
    """A compressed .npz of the scene's arrays, byte-for-byte the same for the same scene
    (fixed zip timestamps, keys in a fixed order)."""
    tmp = f"{path}.tmp{os.getpid()}"
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf:
        for key in (*KEYS, *(k for k in PIXEL_KEYS if k in scene), "seed"):
            buf = io.BytesIO()
            arr = np.asarray(scene[key])
            np.lib.format.write_array(buf, arr if arr.flags.c_contiguous else arr.copy(), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue(), compresslevel=6)
    os.replace(tmp, path)


def write_scene_file(path, scene):
    """The project's scene format (tools/scene.py): camera inputs of every agent, the poses, and
    the ego's ground truth (the format holds one agent's; a scene without `gt_dynamic` and
    `gt_static` is written without ground truth)."""
    import torch
    tools_dir = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if tools_dir not in sys.path:
        sys.path.insert(0, tools_dir)
    from scene import save_scene
    tmp = f"{path}.tmp{os.getpid()}"
    save_scene(tmp, images=torch.from_numpy(scene["images"]), intrinsics=torch.from_numpy(scene["intrinsics"]),
               extrinsics=torch.from_numpy(scene["extrinsics"]), poses=torch.from_numpy(scene["poses"]),
               gt_dynamic=torch.from_numpy(scene["gt_dynamic"][0]) if "gt_dynamic" in scene else None,
               gt_static=torch.from_numpy(scene["gt_static"][0]) if "gt_static" in scene else None)
    os.replace(tmp, path)




def write_lidar_scene_file(path, arrays):
    """A LiDAR scene (world/lidar.py) in the project's scene format: points, point_offsets,
    poses and the truth boxes."""
    import torch
    tools_dir = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if tools_dir not in sys.path:
        sys.path.insert(0, tools_dir)
    from scene import save_scene
    tmp = f"{path}.tmp{os.getpid()}"
    save_scene(tmp, points=torch.from_numpy(arrays["points"]), point_offsets=torch.from_numpy(arrays["point_offsets"]),
               poses=torch.from_numpy(arrays["poses"]), gt_boxes=torch.from_numpy(arrays["gt_boxes"]))
    os.replace(tmp, path)


def generate(task):
    """One scene to one file: task (seed, image_size, agents, format "npz" or "scene", path,
    skip_existing, labels). Returns a line for the progress log."""
    seed, size, agents, fmt, path, skip, labels = task
    if skip and os.path.exists(path):
        return f"seed {seed}: {path} exists, kept"
    if fmt == "lidar":
        from .lidar import lidar_scene
        arrays = lidar_scene(seed)
        write_lidar_scene_file(path, arrays)
        n = arrays["point_offsets"]
        return (f"seed {seed}: {arrays['layout']}, vehicle {n[1]} and roadside unit {n[2] - n[1]} points, "
                f"{len(arrays['gt_boxes'])} truth boxes -> {path}")
    scene = Scene(seed, size, agents)
    arrays = scene.arrays(labels=labels)
    if fmt == "npz":
        write_npz(path, arrays)
    else:
        write_scene_file(path, arrays)
    return (f"seed {seed}: {scene.town.layout}, {len(scene.agents)} agents, {len(scene.town.vehicles)} vehicles "
            f"-> {path}")
