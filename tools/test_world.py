"""Tests of the procedural world (tools/world): determinism, shapes, valid scenes, the pose and
ground-truth conventions against the runtime's STTF warp, the cameras against the renderer,
occlusion, and the writers. Run: tools/.venv/bin/python -m unittest discover -s tools -p "test_*.py"
"""
import functools
import io
import math
import os
import sys
import tempfile
import unittest
from contextlib import redirect_stdout

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import world  # noqa: E402
from world import EVAL_SEED_BASE, TRAIN_SEEDS, make_scene  # noqa: E402
from world.scenes import GT_COL0, GT_RES, GT_ROW0, GT_SIZE, LIDAR_HEIGHT, Scene, write_npz, write_scene_file  # noqa: E402
from world.town import obb_overlap  # noqa: E402

try:
    import torch
    from reference import geometry
except ImportError:  # torch not installed (yet)
    torch = None

SEEDS = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, EVAL_SEED_BASE, EVAL_SEED_BASE + 1, EVAL_SEED_BASE + 2]
RENDER_SEEDS = [0, 1, 2, 3, 4, EVAL_SEED_BASE]
RENDER_SIZE = 96


@functools.lru_cache(maxsize=None)
def scene(seed, agents=None):
    return Scene(seed, 128, agents)


@functools.lru_cache(maxsize=None)
def gt_static_of(s):
    """The ego's static ground truth of a Scene."""
    from world.scenes import gt_static
    return gt_static(s.town, s.vehicles[0])


@functools.lru_cache(maxsize=None)
def ego_views(seed):
    """The ego's four cameras at RENDER_SIZE with box ids and depths."""
    s = Scene(seed, RENDER_SIZE)
    return s, [s.render(0, c, return_ids=True) for c in range(4)]


def pose_matrix(pose):
    """docs/numerics.md section 2, written out again: CARLA agent -> CARLA world."""
    x, y, z, roll, yaw, pitch = pose
    r, yw, p = math.radians(roll), math.radians(yaw), math.radians(pitch)
    cr, sr, cy, sy, cp, sp = math.cos(r), math.sin(r), math.cos(yw), math.sin(yw), math.cos(p), math.sin(p)
    m = np.eye(4)
    m[:3, :3] = [[cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr],
                 [sy * cp, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr],
                 [sp, -cp * sr, cp * cr]]
    m[:3, 3] = x, y, z
    return m


def project(world_xyz, pose, extrinsic, k):
    """A right-handed world point through the written arrays only: world -> CARLA world
    (y mirrored) -> the agent's CARLA frame (pose) -> our vehicle frame (y mirrored, origin on
    the ground) -> camera (inverse extrinsic) -> pixels. Returns (u, v, depth)."""
    p_carla = np.array([world_xyz[0], -world_xyz[1], world_xyz[2], 1.0])
    q = np.linalg.inv(pose_matrix(pose)) @ p_carla
    vehicle = np.array([q[0], -q[1], q[2] + LIDAR_HEIGHT, 1.0])
    cam = np.linalg.inv(extrinsic) @ vehicle
    uvw = k @ cam[:3]
    return uvw[0] / uvw[2], uvw[1] / uvw[2], cam[2]


class TestSeeds(unittest.TestCase):
    def test_disjoint(self):
        self.assertEqual(TRAIN_SEEDS, range(0, 1_000_000))
        self.assertEqual(EVAL_SEED_BASE, 1_000_000)
        self.assertGreaterEqual(EVAL_SEED_BASE, TRAIN_SEEDS.stop)
        self.assertEqual(world.seed_for("eval", 3), EVAL_SEED_BASE + 3)
        self.assertEqual(world.seed_for("train", 3), 3)
        with self.assertRaises(ValueError):
            world.seed_for("train", 1_000_000)


class TestScene(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.a = make_scene(11, image_size=32)
        cls.b = make_scene(11, image_size=32)
        cls.c = make_scene(12, image_size=32)

    def test_deterministic(self):
        self.assertEqual(set(self.a), set(self.b))
        for key in self.a:
            np.testing.assert_array_equal(self.a[key], self.b[key], err_msg=key)
        self.assertFalse(np.array_equal(self.a["poses"][0], self.c["poses"][0]))
        self.assertFalse(np.array_equal(self.a["gt_static"][0], self.c["gt_static"][0]))
        self.assertFalse(np.array_equal(self.a["images"][0], self.c["images"][0]))

    def test_npz_bytes(self):
        with tempfile.TemporaryDirectory() as d:
            pa, pb = os.path.join(d, "a.npz"), os.path.join(d, "b.npz")
            write_npz(pa, self.a)
            write_npz(pb, self.b)
            with open(pa, "rb") as f, open(pb, "rb") as g:
                self.assertEqual(f.read(), g.read())
            z = np.load(pa)
            for key in self.a:
                np.testing.assert_array_equal(z[key], self.a[key], err_msg=key)
            self.assertEqual(z["seed"].shape, ())

    def test_shapes(self):
        s = self.a
        n = s["poses"].shape[0]
        self.assertTrue(2 <= n <= 5)
        expect = {"images": ((n, 4, 32, 32, 3), np.uint8), "intrinsics": ((n, 4, 3, 3), np.float64),
                  "extrinsics": ((n, 4, 4, 4), np.float64), "poses": ((n, 6), np.float64),
                  "gt_dynamic": ((n, 256, 256), np.uint8), "gt_static": ((n, 256, 256), np.uint8)}
        for key, (shape, dtype) in expect.items():
            self.assertEqual(s[key].shape, shape, key)
            self.assertEqual(s[key].dtype, dtype, key)
        self.assertEqual(int(s["seed"]), 11)

    def test_calibration(self):
        k, e = self.a["intrinsics"], self.a["extrinsics"]
        for a in range(k.shape[0]):
            for c, yaw in enumerate((0.0, 90.0, -90.0, 180.0)):
                f = k[a, c, 0, 0]
                self.assertEqual(k[a, c, 0, 0], k[a, c, 1, 1])
                self.assertEqual((k[a, c, 0, 2], k[a, c, 1, 2]), (16.0, 16.0))
                fov = math.degrees(2 * math.atan(16.0 / f))
                self.assertLess(abs(fov - 110.0), 1.01)
                r = e[a, c, :3, :3]
                np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
                self.assertAlmostEqual(np.linalg.det(r), 1.0, places=12)
                # camera z (forward) along the camera's yaw; camera y down
                fwd = r[:, 2]
                off = (math.degrees(math.atan2(fwd[1], fwd[0])) - yaw + 180.0) % 360.0 - 180.0
                self.assertLess(abs(off), 1.01)
                self.assertAlmostEqual(fwd[2], 0.0, places=12)
                np.testing.assert_allclose(r[:, 1], [0, 0, -1], atol=1e-12)
                self.assertAlmostEqual(e[a, c, 2, 3], 1.7, delta=0.05)
            np.testing.assert_allclose(e[a, 0, :3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=0.02)

    def test_crowded_seeds_still_give_their_agents(self):
        """A town with no room for an ego (seed 209's first) or too few collaborators is
        replaced by the seed's next variant: every seed gives the agents it draws or is asked."""
        s = Scene(209)
        self.assertGreater(s.town.variant, 0)
        self.assertTrue(2 <= len(s.agents) <= 5)
        for seed in (209, 1_000_000, 1_000_001):
            self.assertEqual(len(Scene(seed, 16, 3).agents), 3)

    def test_negative_seed(self):
        s = Scene(-5)
        self.assertTrue(2 <= len(s.agents) <= 5)


class TestTowns(unittest.TestCase):
    def test_valid(self):
        counts = []
        for seed in SEEDS:
            s = scene(seed)
            town, ego = s.town, s.vehicles[0]
            self.assertTrue(2 <= len(s.agents) <= 5, seed)
            self.assertEqual(len(set(s.agents)), len(s.agents))
            for v in s.vehicles:
                self.assertTrue(v["driving"], seed)
            for v in s.vehicles[1:]:
                d = math.hypot(v["x"] - ego["x"], v["y"] - ego["y"])
                self.assertTrue(8.0 <= d <= 50.0, (seed, d))
            # poses: CARLA's convention
            for v, p in zip(s.vehicles, s.poses):
                self.assertEqual(p[0], v["x"])
                self.assertEqual(p[1], -v["y"])
                self.assertEqual((p[2], p[3], p[5]), (LIDAR_HEIGHT, 0.0, 0.0))
                self.assertAlmostEqual(math.cos(math.radians(p[4])), math.cos(v["yaw"]), places=12)
                self.assertAlmostEqual(math.sin(math.radians(p[4])), -math.sin(v["yaw"]), places=12)
            counts.append(sum(math.hypot(v["x"] - ego["x"], v["y"] - ego["y"]) <= 60 for v in town.vehicles))
            # no overlapping vehicles
            cs, hs, ys = town.footprints()
            for i in range(len(cs)):
                others = np.arange(len(cs)) != i
                self.assertFalse(obb_overlap(cs[i], hs[i], ys[i], cs[others], hs[others], ys[others]).any(),
                                 (seed, i))
        within = sum(15 <= c <= 40 for c in counts)
        self.assertGreaterEqual(within, len(counts) - 1, counts)
        self.assertGreater(len({scene(seed).town.layout for seed in SEEDS}), 3)

    def test_ground_truth(self):
        centre = [int(GT_ROW0), int(GT_ROW0) + 1], [int(GT_COL0), int(GT_COL0) + 1]
        for seed in SEEDS[:6]:
            s = scene(seed)
            dyn, sta = s.gt()
            self.assertTrue(set(np.unique(dyn)) <= {0, 1})
            self.assertTrue(set(np.unique(sta)) <= {0, 1, 2})
            for a in range(len(s.agents)):
                # every agent stands on the road, in its own footprint
                self.assertTrue(dyn[a][np.ix_(*centre)].all(), (seed, a))
                self.assertTrue((sta[a][np.ix_(*centre)] > 0).all(), (seed, a))
                self.assertGreater((sta[a] == 1).mean(), 0.04)
                self.assertGreater((sta[a] == 2).mean(), 0.003)
                self.assertGreater(dyn[a].sum(), 5 * 40)
            # a vehicle's footprint: cell centres inside its rectangle, nothing else
            v = s.town.vehicles[s.agents[0]]
            cells = np.argwhere(dyn[0][100:156, 100:156]) + 100
            near = [(r, c) for r, c in cells if abs(r - GT_ROW0) * GT_RES < v["length"] / 2
                    and abs(c - GT_COL0) * GT_RES < v["width"] / 2]
            self.assertGreaterEqual(len(near), int(v["length"] / GT_RES - 1) * int(v["width"] / GT_RES - 1))

    def test_lines_not_lost(self):
        """A 0.15-0.2 m painted line marks a run of cells along it in the ground truth."""
        s = scene(3)
        _, sta = s.gt()
        lane = sta[0] == 2
        # the lines are long: most lane cells have a lane neighbour
        nb = np.zeros_like(lane)
        nb[1:] |= lane[:-1]
        nb[:-1] |= lane[1:]
        nb[:, 1:] |= lane[:, :-1]
        nb[:, :-1] |= lane[:, 1:]
        self.assertGreater((lane & nb).sum() / max(lane.sum(), 1), 0.9)


@unittest.skipIf(torch is None, "torch is not installed")
class TestSttfAlignment(unittest.TestCase):
    """Each agent's ground truth, pooled to 32 x 32 and warped into the ego's frame with the
    runtime's STTF (as tools/reference/model.py does for features), matches the ego's own."""

    CELL = 0.390625 * 8

    @staticmethod
    def pool(dyn, sta):
        maps = np.stack([(sta == 1), (sta == 2), (dyn == 1)]).astype(np.float64)
        return maps.reshape(3, 32, 8, 32, 8).mean((2, 4))

    def warp(self, maps, t, pivot=None):
        a = geometry.sttf_affine(t, 32, 32, self.CELL)
        if pivot is not None:  # rotate about another pixel than the official (16, 16)
            c = torch.tensor([pivot, pivot], dtype=torch.float64)
            a[:, 2] = c - t[:2, :2] @ c + t[:2, 3] / self.CELL
        out = geometry.sttf_warp(torch.from_numpy(maps)[None], a[None])[0].numpy()
        inside = geometry.sttf_warp(torch.ones(1, 1, 32, 32, dtype=torch.float64), a[None])[0, 0].numpy() > 0.999
        return out, inside

    @staticmethod
    def corr(a, b, mask):
        return float(np.corrcoef(a[mask], b[mask])[0, 1])

    @staticmethod
    def poses(vehicles, mirror_y=True, negate_yaw=True):
        return torch.tensor([[v["x"], -v["y"] if mirror_y else v["y"], LIDAR_HEIGHT, 0.0,
                              (-1 if negate_yaw else 1) * math.degrees(v["yaw"]), 0.0] for v in vehicles],
                            dtype=torch.float64)

    def test_alignment(self):
        rows = []  # (relative yaw, official warp, official warp on maps centred on the vehicle,
        #              yaw not negated, y not mirrored)
        for seed in range(6):
            s = scene(seed, 5)
            dyn, sta = s.gt()
            pooled = [self.pool(dyn[a], sta[a]) for a in range(len(s.agents))]
            written = torch.from_numpy(s.poses)
            t_ok = geometry.agent_transforms(written)
            np.testing.assert_allclose(t_ok.numpy(), geometry.agent_transforms(self.poses(s.vehicles)).numpy(),
                                       atol=1e-9)
            t_yaw = geometry.agent_transforms(self.poses(s.vehicles, negate_yaw=False))
            t_y = geometry.agent_transforms(self.poses(s.vehicles, mirror_y=False))
            for a in range(1, len(s.agents)):
                rel = abs(math.degrees(math.atan2(float(t_ok[a, 1, 0]), float(t_ok[a, 0, 0]))))
                row = [rel]
                # Maps centred on the vehicle (OPV2V's layout) are the written ones moved by
                # half a fusion cell; the official warp, turning about pixel (16, 16), then
                # misplaces a turned agent's map by (R - I)(0.5, 0.5) cells. Modelled here by
                # the warp about (15.5, 15.5) on the written maps, which is the same mismatch.
                for t, pivot in ((t_ok, None), (t_ok, 15.5), (t_yaw, None), (t_y, None)):
                    w, m = self.warp(pooled[a], t[a], pivot)
                    self.assertGreater(m.sum(), 200)
                    row.append(self.corr(w[0], pooled[0][0], m))
                rows.append(row)
        rows = np.array(rows)
        turned = rows[:, 0] > 45
        self.assertGreater(turned.sum(), 3)
        # the written convention with the official warp: every agent, turned or not
        self.assertGreater(rows[:, 1].min(), 0.9, rows)
        # centred maps would misplace the turned agents
        self.assertGreater(rows[turned, 1].mean(), rows[turned, 2].mean() + 0.1, rows)
        # deliberately wrong conventions do much worse
        for col in (3, 4):
            self.assertLess(rows[:, col].mean(), rows[:, 1].mean() - 0.4, rows)


class TestCameras(unittest.TestCase):
    def test_projection(self):
        """Vehicles projected through the written poses, extrinsics and intrinsics land on
        pixels the renderer drew with that vehicle (or with something nearer in front)."""
        hits = wrong = 0
        misses = []
        for seed in RENDER_SEEDS[:4]:
            s, views = ego_views(seed)
            owner = s.world.boxes.owner
            ego = s.vehicles[0]
            for j, v in enumerate(s.town.vehicles):
                if j == s.agents[0] or math.hypot(v["x"] - ego["x"], v["y"] - ego["y"]) > 40:
                    continue
                for c in range(4):
                    u, vv, depth = project((v["x"], v["y"], 0.6), s.poses[0], s.extrinsics[0, c], s.intrinsics[0, c])
                    if depth <= 0.5 or not (1 <= u < RENDER_SIZE - 1 and 1 <= vv < RENDER_SIZE - 1):
                        continue
                    _, ids, dist = views[c]
                    i = ids[int(vv), int(u)]
                    if i >= 0 and owner[i] == j:
                        hits += 1
                    elif i >= 0 and dist[int(vv), int(u)] < math.hypot(*(np.array([v["x"], v["y"]]) - (
                            s.camera_to_world(0, c)[:2, 3]))):
                        pass  # occluded by something nearer
                    else:
                        wrong += 1
                        misses.append((seed, j, c, u, vv, int(i)))
        self.assertGreater(hits, 20)
        self.assertLessEqual(wrong, max(1, hits // 50), misses)

    def test_ground_truth_road_is_where_the_cameras_see_road(self):
        """The ego's road cells, placed in its frame as the ground truth places them (the STTF
        pivot), projected through each camera's extrinsics and intrinsics land on asphalt in
        the rendered image (the path the camera encoder learns); mirrored across the heading
        (the left-handed reading of the frame) they land on it clearly less often."""
        rates = {False: [], True: []}
        for seed in RENDER_SEEDS[:4]:
            s, views = ego_views(seed)
            road = gt_static_of(s) == 1
            rows, cols = np.nonzero(road)
            x, y = (GT_ROW0 - rows) * GT_RES, (GT_COL0 - cols) * GT_RES
            for c in range(4):
                img = views[c][0].astype(int)
                for mirror in (False, True):
                    p = np.stack([x, -y if mirror else y, np.zeros_like(x), np.ones_like(x)])
                    q = np.linalg.inv(s.extrinsics[0, c]) @ p
                    q = q[:, q[2] > 0.5]
                    uv = (s.intrinsics[0, c] @ q[:3]) / q[2]
                    u, v = uv[0].astype(int), uv[1].astype(int)
                    keep = (u >= 0) & (u < RENDER_SIZE) & (v > RENDER_SIZE // 2 + 2) & (v < RENDER_SIZE)
                    px = img[v[keep], u[keep]]
                    asphalt = (np.abs(px[:, 0] - px[:, 2]) < 25) & (px[:, 0] < 120)
                    if keep.sum() > 20:
                        rates[mirror].append(asphalt.mean())
        self.assertGreater(np.mean(rates[False]), 0.8, rates)
        self.assertLess(np.mean(rates[True]), np.mean(rates[False]) - 0.1, rates)

    def test_occlusion(self):
        """In most scenes some vehicles within 50 m are hidden from every ego camera."""
        hidden_scenes = 0
        for seed in RENDER_SEEDS:
            s, views = ego_views(seed)
            owner = s.world.boxes.owner
            seen = set()
            for _, ids, _ in views:
                seen |= set(owner[ids[ids >= 0]].tolist())
            ego = s.vehicles[0]
            near = [j for j, v in enumerate(s.town.vehicles) if j != s.agents[0]
                    and math.hypot(v["x"] - ego["x"], v["y"] - ego["y"]) <= 50]
            hidden = [j for j in near if j not in seen]
            self.assertGreater(len(near) - len(hidden), 3, seed)
            hidden_scenes += bool(hidden)
        self.assertGreaterEqual(hidden_scenes, len(RENDER_SEEDS) - 2)

    def test_images(self):
        s, views = ego_views(RENDER_SEEDS[0])
        for img, ids, _ in views:
            self.assertEqual(img.shape, (RENDER_SIZE, RENDER_SIZE, 3))
            self.assertEqual(img.dtype, np.uint8)
            self.assertGreater(img.std(), 20)
            # sky on top, ground at the bottom (cameras level)
            self.assertTrue((ids[-1] != -1).all())
            self.assertGreater((ids[:5] == -1).mean() + (ids[:5] >= 0).mean(), 0.99)


class TestWriters(unittest.TestCase):

    def test_pixel_labels(self):
        """The backbone pretraining's labels agree with what the ray hit: the same image, sky
        where no ground or box was hit, vehicles on vehicle boxes, the ground's classes from the
        town's materials under the pixel, and the ray's distance."""
        from world.render import PX_GROUND, PX_MARKING, PX_ROAD, PX_SKY, PX_STATIC, PX_VEHICLE
        from world.town import ROAD, VEHICLE_BODY, WHITE, YELLOW
        s, views = ego_views(RENDER_SEEDS[1])
        kind = s.world.boxes.kind
        for c, (img, ids, dist) in enumerate(views):
            img2, cls, depth = s.render(0, c, labels=True)
            np.testing.assert_array_equal(img2, img)
            np.testing.assert_array_equal(depth, dist)
            self.assertTrue((cls[ids == -1] == PX_SKY).all())
            box = ids >= 0
            np.testing.assert_array_equal(cls[box] == PX_VEHICLE, kind[ids[box]] >= VEHICLE_BODY)
            self.assertTrue(np.isin(cls[box], [PX_VEHICLE, PX_STATIC]).all())
            # ground pixels: the material under the ray's hit
            K = s.intrinsics[0, c]  # the scene is rendered at RENDER_SIZE
            cam = s.camera_to_world(0, c)
            vv, uu = np.nonzero(ids == -2)
            rays = np.linalg.inv(K) @ np.stack([uu + 0.5, vv + 0.5, np.ones_like(uu)])
            d = cam[:3, :3] @ rays
            d /= np.linalg.norm(d, axis=0)
            near = dist[vv, uu] < 15  # finer than the material map's cells: the exact surface
            hit = cam[:2, 3, None] + dist[vv, uu] * d[:2]
            mat = s.town.surface(hit.T[near])
            want = np.where(mat == ROAD, PX_ROAD, np.where((mat == WHITE) | (mat == YELLOW), PX_MARKING, PX_GROUND))
            agree = (cls[vv[near], uu[near]] == want).mean()
            self.assertGreater(agree, 0.97, c)
            self.assertTrue(np.isin(cls[ids == -2], [PX_ROAD, PX_MARKING, PX_GROUND]).all())
        self.assertGreater((cls == PX_ROAD).mean(), 0.05)
    @unittest.skipIf(torch is None, "torch is not installed")
    def test_scene_file(self):
        from safetensors import safe_open
        arrays = make_scene(13, image_size=24)
        n = arrays["poses"].shape[0]
        with tempfile.TemporaryDirectory() as d:
            path = os.path.join(d, "s.scene.bin")
            write_scene_file(path, arrays)
            with safe_open(path, "pt") as f:
                self.assertEqual(f.metadata(), {"format": "cobevmoe-scene", "version": "1"})
                shapes = {k: (f.get_slice(k).get_shape(), f.get_slice(k).get_dtype()) for k in f.keys()}
                self.assertEqual(shapes, {"images": ([n, 4, 24, 24, 3], "U8"), "intrinsics": ([n, 4, 3, 3], "F64"),
                                          "extrinsics": ([n, 4, 4, 4], "F64"), "poses": ([n, 6], "F32"),
                                          "gt_dynamic": ([256, 256], "U8"), "gt_static": ([256, 256], "U8")})
                np.testing.assert_array_equal(f.get_tensor("images").numpy(), arrays["images"])
                np.testing.assert_array_equal(f.get_tensor("gt_static").numpy(), arrays["gt_static"][0])
                np.testing.assert_array_equal(f.get_tensor("extrinsics").numpy(), arrays["extrinsics"])
                np.testing.assert_allclose(f.get_tensor("poses").numpy(), arrays["poses"], rtol=1e-6, atol=1e-4)

    def test_command_line(self):
        from world.__main__ import main
        with tempfile.TemporaryDirectory() as d:
            with redirect_stdout(io.StringIO()) as out:
                main(["--kind", "eval", "--first", "2", "--count", "1", "--size", "16", "--out", d])
            z = np.load(os.path.join(d, "eval_0000002.npz"))
            self.assertEqual(int(z["seed"]), EVAL_SEED_BASE + 2)
            self.assertEqual(z["images"].shape[2:], (16, 16, 3))
            self.assertIn("[1/1]", out.getvalue())

    def test_png(self):
        import zlib
        from world.png import write_png
        img = (np.arange(5 * 7 * 3) % 256).astype(np.uint8).reshape(5, 7, 3)
        with tempfile.TemporaryDirectory() as d:
            path = os.path.join(d, "a.png")
            write_png(path, img)
            with open(path, "rb") as f:
                data = f.read()
        self.assertEqual(data[:8], b"\x89PNG\r\n\x1a\n")
        idat = data[data.index(b"IDAT") + 4:data.index(b"IEND") - 8]
        raw = np.frombuffer(zlib.decompress(idat), dtype=np.uint8).reshape(5, 1 + 7 * 3)
        np.testing.assert_array_equal(raw[:, 1:].reshape(5, 7, 3), img)


if __name__ == "__main__":
    unittest.main()
