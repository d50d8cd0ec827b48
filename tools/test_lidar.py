"""Tests of the LiDAR track's reference (tools/reference/lidar.py, detection.py; docs/numerics.md
section 10) against literal computations, and of the world's LiDAR scenes (world/lidar.py).
Run: tools/.venv/bin/python -m unittest discover -s tools -p "test_*.py"
"""
import copy
import math
import os
import sys
import tempfile
import unittest

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from reference import detection  # noqa: E402
from reference import lidar as ld  # noqa: E402
from reference.config import LIDAR_DAIR, TINY_LIDAR  # noqa: E402
from reference.weights import seeded_model  # noqa: E402


def loop_voxelize(points, cfg):
    """spconv's point-to-voxel written as the loop it is: points in order, cells by f32 floor,
    new pillars until max_voxel, the first T points of each."""
    r = np.float32(cfg["lidar_range"])
    v = np.float32(cfg["voxel_size"])
    nx, ny = ld.grid_size(cfg)
    index, feats, coords = {}, [], []
    for p in np.asarray(points, np.float32):
        c = np.floor((p[:3] - r[:3]) / v).astype(np.int64)
        if not (0 <= c[0] < nx and 0 <= c[1] < ny and 0 <= c[2] < 1):
            continue
        key = (int(c[1]), int(c[0]))
        if key not in index:
            if len(index) >= cfg["max_voxel"]:
                continue
            index[key] = len(feats)
            feats.append([])
            coords.append(key)
        slot = feats[index[key]]
        if len(slot) < cfg["max_points_per_voxel"]:
            slot.append(p)
    return feats, coords


def lidar_cfg(**changes):
    cfg = copy.deepcopy(TINY_LIDAR)
    cfg["lidar"].update(changes)
    return cfg


class Voxels(unittest.TestCase):
    def test_against_the_loop(self):
        rng = np.random.default_rng(0)
        cfg = TINY_LIDAR["lidar"]
        pts = rng.uniform([-14, -7, -4, 0], [14, 7, 2, 1], (4000, 4)).astype(np.float32)
        # clusters over the 8-point cap, points on cell edges and on the range's bounds
        pts[:300, :2] = rng.normal([1.0, 0.5], 0.15, (300, 2))
        pts[300:320, 0] = np.float32(-12.8)
        pts[320:340, 0] = np.float32(12.8)
        pts[340:360, 1] = np.float32(6.4)
        pts[360:380, 2] = np.float32(1.5)
        pts[380:400, 2] = np.float32(-3.5)
        pts[400:420, :2] = np.float32(0.4) * rng.integers(-10, 10, (20, 2))
        features, coords, counts = ld.voxelize(pts, cfg)
        want_feats, want_coords = loop_voxelize(pts, cfg)
        self.assertEqual(len(features), cfg["max_voxel"])  # the pillar cap bites
        self.assertEqual(counts.max(), cfg["max_points_per_voxel"])  # and the point cap
        self.assertEqual([tuple(c) for c in coords.tolist()], want_coords)
        for f, n, w in zip(features, counts, want_feats):
            self.assertEqual(n, len(w))
            np.testing.assert_array_equal(f[:n], np.array(w))
            self.assertTrue((f[n:] == 0).all())

    def test_empty_and_outside(self):
        cfg = TINY_LIDAR["lidar"]
        for pts in (np.zeros((0, 4), np.float32), np.array([[100.0, 0, 0, 1]], np.float32)):
            f, c, n = ld.voxelize(pts, cfg)
            self.assertEqual((f.shape, c.shape, n.shape), ((0, 8, 4), (0, 2), (0,)))

    def test_ego_box_bounds_are_inclusive(self):
        box = TINY_LIDAR["lidar"]["ego_points_box"]
        pts = np.array([[box[0], 0, 0, 0], [box[2], box[3], 0, 0], [box[2] + 1e-3, 0, 0, 0], [0, box[1] - 1e-3, 0, 0]],
                       np.float32)
        kept = ld.remove_ego_points(pts, box)
        np.testing.assert_array_equal(kept, pts[2:])


class Encoder(unittest.TestCase):
    def test_augmented_features_and_the_padded_floor(self):
        """The 10 features of a two-point pillar written out, and the max over 8 slots taking
        ReLU(BN(0)) from the 6 empty ones (HEAL's PFN)."""
        cfg = TINY_LIDAR["lidar"]
        vfe = ld.PillarVFE(cfg).eval()
        f = torch.zeros(1, 8, 4)
        f[0, 0] = torch.tensor([1.1, -0.3, -1.0, 0.5])
        f[0, 1] = torch.tensor([1.3, -0.1, -0.5, 0.25])
        coords = torch.tensor([[15, 34]])  # row (y), column (x)
        x = vfe.augment(f, coords, torch.tensor([2]))
        cx, cy, cz = 34 * 0.4 - 12.8 + 0.2, 15 * 0.4 - 6.4 + 0.2, -3.5 + 2.5
        want = [1.1, -0.3, -1.0, 0.5, 1.1 - 1.2, -0.3 + 0.2, -1.0 + 0.75, 1.1 - cx, -0.3 - cy, -1.0 - cz]
        np.testing.assert_allclose(x[0, 0].numpy(), want, atol=1e-6)
        self.assertTrue((x[0, 2:] == 0).all())
        with torch.no_grad():
            layer = vfe.pfn_layers[0]
            layer.norm.running_mean.uniform_(-1, 1)
            layer.norm.bias.uniform_(0.1, 0.5)
            out = vfe(f, coords, torch.tensor([2]))
            floor = torch.relu(layer.norm.bias - layer.norm.running_mean * layer.norm.weight
                               / torch.sqrt(layer.norm.running_var + ld.BN_EPS))
        self.assertTrue((out[0] >= floor - 1e-6).all())
        self.assertTrue(torch.isclose(out[0], floor).any())

    def test_scatter_layout(self):
        pf = torch.arange(6.0).reshape(2, 3)
        canvas = ld.scatter(pf, torch.tensor([[1, 4], [0, 0]]), 5, 2)
        self.assertEqual(tuple(canvas.shape), (3, 2, 5))
        self.assertEqual(canvas[:, 1, 4].tolist(), [0.0, 1.0, 2.0])
        self.assertEqual(canvas[:, 0, 0].tolist(), [3.0, 4.0, 5.0])
        self.assertEqual(float(canvas.abs().sum()), 15.0)

    def test_heal_names_and_shapes(self):
        """The published model's tensors under HEAL's names (backbone_m1 builds BaseBEVBackbone;
        transposed convs are [in, out, k, k])."""
        shapes = {k: tuple(v.shape) for k, v in ld.LidarCoBEVMoE(LIDAR_DAIR).state_dict().items()}
        want = {"encoder_m1.pillar_vfe.pfn_layers.0.linear.weight": (64, 10),
                "encoder_m1.pillar_vfe.pfn_layers.0.norm.running_var": (64,),
                "backbone_m1.blocks.0.1.weight": (64, 64, 3, 3), "backbone_m1.blocks.0.11.weight": (64,),
                "backbone_m1.blocks.1.1.weight": (128, 64, 3, 3), "backbone_m1.blocks.1.16.weight": (128, 128, 3, 3),
                "backbone_m1.blocks.2.25.weight": (256, 256, 3, 3), "backbone_m1.blocks.2.26.running_mean": (256,),
                "backbone_m1.deblocks.0.0.weight": (64, 128, 1, 1), "backbone_m1.deblocks.2.0.weight": (256, 128, 4, 4),
                "backbone_m1.deblocks.1.1.weight": (128,),
                "shrinker_m1.layers.0.double_conv.0.weight": (256, 384, 3, 3),
                "shrinker_m1.layers.0.double_conv.2.bias": (256,),
                "fusion_net.layers.2.window_attention.fn.relative_position_bias_table.weight": (147, 8),
                "fusion_net.layers.0.grid_attention.fn.relative_position_index": (32, 32),
                "fusion_net.mlp_head.3.weight": (256, 256),
                "cls_head.weight": (2, 256, 1, 1), "reg_head.weight": (14, 256, 1, 1), "dir_head.weight": (4, 256, 1, 1),
                "comoe.mlplist.1.fc1.weight": (256, 4096), "comoe.kernel_generator.deconv.weight": (16, 65536, 3, 3),
                "fusion_module.conv.weight": (256, 768, 1, 1)}
        for k, s in want.items():
            self.assertEqual(shapes.get(k), s, k)
        self.assertFalse([k for k in shapes if k.startswith("backbone_m1.blocks.0.") and k.split(".")[3] == "12"])

    def test_flops_of_the_published_sizes(self):
        f = ld.flops(LIDAR_DAIR, 20000)
        self.assertAlmostEqual(f["backbone"] / 2e9, 23.6, delta=0.1)   # GMAC
        self.assertAlmostEqual(f["shrinker"] / 2e9, 12.08, delta=0.05)


class Warp(unittest.TestCase):
    def test_a_collaborator_ahead_lands_ahead(self):
        """An agent 8 cells (12.8 m at 1.6 m) ahead of the ego, same heading: its map's centre
        lands 8 columns to the right (x forward is the column axis) of the ego map's centre."""
        cfg = copy.deepcopy(TINY_LIDAR)
        h, w = 8, 16
        cell = (cfg["lidar"]["lidar_range"][3] - cfg["lidar"]["lidar_range"][0]) / w
        t = torch.eye(4, dtype=torch.float64)
        t[0, 3] = 4 * cell   # agent -> ego: the agent sits 4 cells ahead
        x = torch.zeros(1, 1, h, w)
        x[0, 0, 3, 7] = 1.0   # the agent's cell just behind-left of its centre
        r = cfg["lidar"]["lidar_range"]
        theta = ld.pairwise_affine(torch.linalg.inv(t), r[4] - r[1], r[3] - r[0])[None]
        out = ld.warp(x, theta)
        self.assertEqual(tuple(torch.nonzero(out[0, 0] > 0.99).tolist()[0]), (3, 11))
        self.assertAlmostEqual(float(out.sum()), 1.0, places=5)

    def test_identity(self):
        x = torch.randn(2, 3, 8, 16)
        theta = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0]]], dtype=torch.float64).repeat(2, 1, 1)
        torch.testing.assert_close(ld.warp(x, theta), x, atol=1e-5, rtol=0)


class PostProcessing(unittest.TestCase):
    def test_anchors(self):
        a = detection.anchors(LIDAR_DAIR)
        self.assertEqual(tuple(a.shape), (64, 128, 2, 7))
        self.assertAlmostEqual(float(a[0, 0, 0, 0]), -102.0, places=4)
        self.assertAlmostEqual(float(a[0, 1, 0, 0] - a[0, 0, 0, 0]), 204 / 127, places=4)
        self.assertAlmostEqual(float(a[1, 0, 0, 1] - a[0, 0, 0, 1]), 101.6 / 63, places=4)
        self.assertEqual(a[5, 7, 1, 2:].tolist(), [-1.0, 1.559999942779541, 1.600000023841858, 3.9000000953674316,
                                                   float(np.float32(math.pi / 2))])

    def heads(self, cfg):
        h, w = cfg["bev_shape"]
        return {"cls": torch.full((2, h, w), -9.0), "reg": torch.zeros(14, h, w), "dir": torch.zeros(4, h, w)}

    def test_one_box_decoded(self):
        cfg = TINY_LIDAR
        out = self.heads(cfg)
        out["cls"][1, 3, 5] = 2.0                    # anchor 1 (yaw pi/2) at row 3, column 5
        out["reg"][7:14, 3, 5] = torch.tensor([0.1, -0.2, 0.3, 0.0, 0.1, -0.1, 0.2])
        out["dir"][3, 3, 5] = 1.0                    # bin 1 for anchor 1
        boxes, scores = detection.postprocess(cfg, out)
        a = detection.anchors(cfg)[3, 5, 1]
        d = math.hypot(1.6, 3.9)
        yaw = math.pi / 2 + 0.2
        yaw = (yaw - 0.7853) % math.pi + 0.7853 + math.pi       # bin 1
        yaw = yaw - math.floor(yaw / (2 * math.pi) + 0.5) * 2 * math.pi
        want = [float(a[0]) + 0.1 * d, float(a[1]) - 0.2 * d, -1.0 + 0.3 * 1.56, 1.56, 1.6 * math.exp(0.1),
                3.9 * math.exp(-0.1), yaw]
        np.testing.assert_allclose(boxes.numpy(), [want], atol=1e-5)
        np.testing.assert_allclose(scores.numpy(), [1 / (1 + math.exp(-2))], atol=1e-6)

    def test_nms_keeps_the_better_of_two_overlapping(self):
        cfg = TINY_LIDAR
        out = self.heads(cfg)
        out["cls"][0, 3, 5] = 1.0
        out["cls"][1, 3, 5] = 3.0       # the same cell, turned 90 degrees: overlaps (IoU 0.41 > 0.15)
        out["cls"][0, 3, 12] = 0.5      # far from both
        boxes, scores = detection.postprocess(cfg, out)
        np.testing.assert_allclose(scores.numpy(), torch.sigmoid(torch.tensor([3.0, 0.5])).numpy(), atol=1e-6)

    def test_large_and_low_boxes_dropped(self):
        cfg = TINY_LIDAR
        out = self.heads(cfg)
        out["cls"][0, 2, 2] = 1.0
        out["reg"][5, 2, 2] = math.log(7.0 / 3.9)   # 7 m long: over the 6 m extent
        out["cls"][0, 5, 12] = 1.0
        out["reg"][2, 5, 12] = -2.0                # centre 3.1 m down: corners below -3
        boxes, _ = detection.postprocess(cfg, out)
        self.assertEqual(len(boxes), 0)


class AveragePrecision(unittest.TestCase):
    @staticmethod
    def box(x, y, yaw=0.0):
        return [x, y, -1.0, 1.5, 1.8, 4.0, yaw]

    def test_known_ap(self):
        """Two truths; detections by score: a hit, a miss, a hit: recall 0.5, 0.5, 1 at
        precision 1, 1/2, 2/3, so AP = 0.5 x 1 + 0.5 x 2/3."""
        acc = detection.APAccumulator((0.5,))
        gt = torch.tensor([self.box(0, 0), self.box(10, 0)])
        det = torch.tensor([self.box(10.1, 0), self.box(30, 0), self.box(0.2, 0.1)])
        acc.add(det, torch.tensor([0.9, 0.8, 0.7]), gt)
        self.assertAlmostEqual(acc.ap(0.5), 0.5 + 0.5 * 2 / 3, places=9)

    def test_frames_accumulate_and_a_truth_is_matched_once(self):
        acc = detection.APAccumulator((0.3, 0.7))
        acc.add(torch.tensor([self.box(0, 0), self.box(0.1, 0)]), torch.tensor([0.6, 0.9]), torch.tensor([self.box(0, 0)]))
        acc.add(torch.zeros(0, 7), torch.zeros(0), torch.tensor([self.box(5, 5)]))
        # by score: 0.9 hit, 0.6 a duplicate (miss); 2 truths in all
        self.assertAlmostEqual(acc.ap(0.3), 0.5, places=9)
        self.assertAlmostEqual(acc.ap(0.7), 0.5, places=9)
        self.assertIsNone(detection.APAccumulator().ap(0.5))

    def test_iou_threshold_is_inclusive(self):
        acc = detection.APAccumulator((0.5, 1.0))
        # half-overlapping along the length: intersection 2 x 1.8, union 6 x 1.8 -> 1/3: a miss
        acc.add(torch.tensor([self.box(2.0, 0)]), torch.tensor([0.9]), torch.tensor([self.box(0, 0)]))
        self.assertEqual(acc.ap(0.5), 0.0)
        # the same box: IoU 1 matches at a threshold of 1 (>=, not >)
        acc = detection.APAccumulator((1.0,))
        acc.add(torch.tensor([self.box(0, 0)]), torch.tensor([0.9]), torch.tensor([self.box(0, 0)]))
        self.assertEqual(acc.ap(1.0), 1.0)


class WholeModel(unittest.TestCase):
    def test_seeded_tiny_model_runs_and_is_deterministic(self):
        rng = np.random.default_rng(3)
        pts = rng.uniform([-13, -7, -3, 0], [13, 7, 1, 1], (3000, 4)).astype(np.float32)
        poses = torch.tensor([[0, 0, 1.9, 0, 0, 0], [6, 2, 1.9, 0, 40, 0]], dtype=torch.float64)
        outs = []
        for _ in range(2):
            m = seeded_model(TINY_LIDAR, 5)
            with torch.no_grad():
                outs.append(m(pts, [0, 1500, 3000], poses=poses))
        for k in ("bev", "warped", "f_c", "fused", "cls", "reg", "dir"):
            self.assertTrue(torch.equal(outs[0][k], outs[1][k]), k)
        self.assertGreater(float(outs[0]["cls"].std()), 0.05)
        self.assertEqual(outs[0]["kept"], [0, 1])


class Selection(unittest.TestCase):
    def test_communication_range_is_the_world_distance_of_the_poses(self):
        """HEAL drops an agent by the x-y distance of the two poses in the world; with a tilted
        ego that differs from the distance in the ego's frame (here 100.1 m against 99.9 m)."""
        from reference import geometry
        poses = torch.tensor([[0, 0, 1.9, 0, 0, -2.0], [100.1, 0, 7.9, 0, 0, 0]], dtype=torch.float64)
        t = geometry.agent_transforms(poses)
        self.assertLess(math.hypot(float(t[1, 0, 3]), float(t[1, 1, 3])), 100.0)
        rng = np.random.default_rng(1)
        pts = rng.uniform([-13, -7, -3, 0], [13, 7, 1, 1], (400, 4)).astype(np.float32)
        with torch.no_grad():
            out = seeded_model(TINY_LIDAR, 5)(pts, [0, 200, 400], poses=poses)
        self.assertEqual((out["kept"], [i for i, _ in out["dropped"]]), ([0], [1]))


class Conversion(unittest.TestCase):
    """tools/convert.py on HEAL checkpoints of the LiDAR model: its config.yaml layout in, our
    config out (the inverse of heal_hypes), every tensor checked by name and shape."""

    def convert(self, cfg, edit=None):
        import contextlib
        import io
        import yaml
        import convert
        state = seeded_model(cfg, 3).state_dict()
        if edit:
            edit(state)
        with tempfile.TemporaryDirectory() as d:
            ck, hp, out = (os.path.join(d, n) for n in ("c.pth", "c.yaml", "o.safetensors"))
            torch.save(state, ck)
            with open(hp, "w") as f:
                yaml.safe_dump(convert.official_hypes(cfg), f, sort_keys=False)
            err = io.StringIO()
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                code = convert.main([ck, hp, out])
            meta = None
            if code == 0:
                from safetensors import safe_open
                with safe_open(out, "pt") as f:
                    meta = f.metadata()
            return code, meta, err.getvalue()

    def test_round_trip(self):
        import json
        for cfg in (TINY_LIDAR, {k: v for k, v in TINY_LIDAR.items() if k not in ("comoe", "fusion_module")}):
            code, meta, _ = self.convert(cfg)
            self.assertEqual(code, 0)
            self.assertEqual(json.loads(meta["config"]), cfg)

    def test_strict(self):
        code, _, err = self.convert(TINY_LIDAR, lambda s: s.pop("backbone_m1.blocks.1.4.weight"))
        self.assertEqual(code, 2)
        self.assertIn("missing tensor: backbone_m1.blocks.1.4.weight", err)
        code, _, err = self.convert(TINY_LIDAR, lambda s: s.update({"shrinker_m1.layers.1.double_conv.0.weight": torch.zeros(1)}))
        self.assertEqual(code, 2)
        self.assertIn("unexpected tensor: shrinker_m1.layers.1.double_conv.0.weight", err)
        code, _, err = self.convert(TINY_LIDAR, lambda s: s.update({"cls_head.weight": torch.zeros(3, 16, 1, 1)}))
        self.assertEqual(code, 2)
        self.assertIn("tensor cls_head.weight has shape (3, 16, 1, 1), expected (2, 16, 1, 1)", err)


class World(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        from world.lidar import lidar_scene
        cls.scene = lidar_scene(1000000)

    def test_points_and_boxes(self):
        s = self.scene
        o = s["point_offsets"]
        self.assertEqual(o[0], 0)
        self.assertEqual(o[-1], len(s["points"]))
        for i in range(2):
            n = o[i + 1] - o[i]
            self.assertGreater(n, 50000)
            q = s["points"][o[i]:o[i + 1]]
            self.assertTrue(((q[:, 3] >= 0) & (q[:, 3] <= 1)).all())
            # the ground lies 1.9 m below the frame for both agents
            self.assertAlmostEqual(float(np.percentile(q[:, 2], 5)), -1.9, delta=0.1)
        # truth boxes near the ego hold its points
        pts = s["points"][:o[1]]
        near = [b for b in s["gt_boxes"] if math.hypot(b[0], b[1]) < 15]
        self.assertGreater(len(near), 0)
        hits = 0
        for x, y, z, h, w, l, yaw in near:
            c, sn = math.cos(yaw), math.sin(yaw)
            dx, dy = pts[:, 0] - x, pts[:, 1] - y
            lx, ly = c * dx + sn * dy, -sn * dx + c * dy
            inside = (abs(lx) < l / 2) & (abs(ly) < w / 2) & (abs(pts[:, 2] - z) < h / 2)
            hits += inside.sum() > 20
        self.assertGreaterEqual(hits, len(near) - 1)

    def test_deterministic(self):
        from world.lidar import lidar_scene
        again = lidar_scene(1000000)
        for k in ("points", "point_offsets", "poses", "gt_boxes"):
            np.testing.assert_array_equal(again[k], self.scene[k])

    def test_scene_file(self):
        from world.scenes import write_lidar_scene_file
        from safetensors.numpy import load_file
        with tempfile.TemporaryDirectory() as d:
            path = os.path.join(d, "s.lidar.scene.bin")
            write_lidar_scene_file(path, self.scene)
            t = load_file(path)
        self.assertEqual(sorted(t), ["gt_boxes", "point_offsets", "points", "poses"])
        self.assertEqual(t["point_offsets"].dtype, np.int64)
        np.testing.assert_array_equal(t["points"], self.scene["points"])


if __name__ == "__main__":
    unittest.main()
