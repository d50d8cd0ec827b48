"""The training pipeline on a few fake scenes (one step per stage, about a minute on 2 cores), the
loss against its formula, and the evaluation's noise generator against the engine's numbers.
Run: tools/.venv/bin/python -m unittest discover -s tools -p "test_*.py"
"""
import contextlib
import io
import json
import math
import os
import sys
import tempfile
import unittest

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import encode  # noqa: E402
import evaluate  # noqa: E402
import train  # noqa: E402
from reference.config import TINY_CAMERA, TRAIN_CAMERA, TRAIN_CAMERA_COBEVT  # noqa: E402
from reference.encoder import encode_scene  # noqa: E402
from reference.weights import save_model, seeded_model  # noqa: E402
from scene import save_scene  # noqa: E402


def rig():
    k = np.array([[44.8, 0, 64], [0, 44.8, 64], [0, 0, 1.0]])
    forward = np.array([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])
    e = np.zeros((4, 4, 4))
    for c, yaw in enumerate((0, 90, -90, 180)):
        a = math.radians(yaw)
        rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        e[c, :3, :3] = rz @ forward
        e[c, :3, 3] = (0, 0, 1.7)
        e[c, 3, 3] = 1
    return np.repeat(k[None], 4, 0), e


def fake_world(folder, scenes, agents, seed, labels=False):
    os.makedirs(folder)
    rng = np.random.default_rng(seed)
    k, e = rig()
    for i in range(scenes):
        poses = np.array([[0, 0, 1.9, 0, 0, 0], [12, 3, 1.9, 0, 30, 0], [-20, 5, 1.9, 0, 90, 0]])[:agents]
        pixels = {}
        if labels:
            depth = rng.uniform(1, 80, (agents, 4, 128, 128)).astype(np.float16)
            depth[:, :, :40] = np.inf  # sky
            pixels = {"pixel_labels": rng.integers(0, 6, (agents, 4, 128, 128), dtype=np.uint8),
                      "pixel_depth": depth}
        np.savez_compressed(os.path.join(folder, f"s{i}.npz"), **pixels,
                            images=rng.integers(0, 255, (agents, 4, 128, 128, 3), dtype=np.uint8),
                            intrinsics=np.repeat(k[None], agents, 0), extrinsics=np.repeat(e[None], agents, 0),
                            poses=poses, gt_dynamic=rng.integers(0, 2, (agents, 256, 256), dtype=np.uint8),
                            gt_static=rng.integers(0, 3, (agents, 256, 256), dtype=np.uint8))


class TrainingPipeline(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        d = cls.tmp.name
        cls.data, cls.val, cls.run_dir = os.path.join(d, "train"), os.path.join(d, "val"), os.path.join(d, "run")
        fake_world(cls.data, 2, 2, 0, labels=True)
        fake_world(cls.val, 1, 3, 1)
        common = ["--run", cls.run_dir, "--warmup", "1", "--val-every", "1"]
        cls.stdout = io.StringIO()
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(cls.stdout):
            train.main(["backbone", "--data", cls.data, "--steps", "1"] + common)
            train.main(["encoder", "--data", cls.data, "--val", cls.val, "--steps", "1"] + common)
            # resumes at step 1 and goes on to 2
            train.main(["encoder", "--data", cls.data, "--steps", "2"] + common)
            train.main(["cache", "--data", cls.data, "--val", cls.val] + common)
            train.main(["fusion", "--data", cls.data, "--val", cls.val, "--steps", "1"] + common)
            cls.out = os.path.join(d, "model.safetensors")
            train.main(["export", "--out", cls.out] + common)
            # the CoBEVT twin on the first training scene only, exported without its encoder
            train.main(["fusion", "--cobevt", "--data", cls.data, "--scenes", "1", "--steps", "1"] + common)
            cls.twin = os.path.join(d, "twin.safetensors")
            train.main(["export", "--cobevt", "--features-only", "--out", cls.twin] + common)

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def test_stages_resume_and_log(self):
        enc = torch.load(os.path.join(self.run_dir, "encoder", "encoder.pt"), weights_only=False)
        self.assertEqual(enc["step"], 2)
        with open(os.path.join(self.run_dir, "encoder", "encoder.log.jsonl")) as f:
            val = [json.loads(line) for line in f if "val" in line]
        self.assertEqual(len(val[0]["val"]), 5)  # vehicle, road, lane IoU; road, vehicle correlation
        fusion = torch.load(os.path.join(self.run_dir, "cobevmoe", "fusion.pt"), weights_only=False)
        self.assertEqual(fusion["step"], 1)
        # the fusion stage kept the frozen encoder's weights
        for k, v in enc["model"].items():
            if k.startswith(("encoder.", "fax.")):
                self.assertTrue(torch.equal(v, fusion["model"][k]), k)

    def test_the_encoder_starts_from_the_backbone_stage(self):
        backbone = torch.load(os.path.join(self.run_dir, "backbone", "backbone.pt"), weights_only=False)
        self.assertEqual(backbone["step"], 1)
        with open(os.path.join(self.run_dir, "backbone", "backbone.log.jsonl")) as f:
            val = [json.loads(line) for line in f if "val" in line]
        self.assertEqual(len(val[0]["val"]), 6)  # pixel IoU per class of the held-out scene
        self.assertIn("encoder stage starts from the backbone stage at step 1", self.stdout.getvalue())
        enc = torch.load(os.path.join(self.run_dir, "encoder", "encoder.pt"), weights_only=False)
        self.assertEqual(enc["origin"], {"backbone_steps": 1})
        # a fresh ResNet (the same seed) is not what the encoder stage started from
        fresh = train.PixelNet(TRAIN_CAMERA).state_dict()["encoder.encoder.conv1.weight"]
        self.assertFalse(torch.equal(fresh, backbone["model"]["encoder.encoder.conv1.weight"]))

    def test_pixel_loss_ignores_sky_distance(self):
        out = torch.zeros(1, 7, 2, 2)
        labels = torch.zeros(1, 2, 2, dtype=torch.uint8)
        depth = torch.tensor([[[math.inf, math.e], [math.e, math.e]]])
        loss, parts = train.PixelLoss()(out, labels, depth)
        self.assertAlmostEqual(parts["log_depth_l1"], 1.0, places=5)
        self.assertAlmostEqual(parts["pixel_ce"], math.log(6), places=5)
        self.assertAlmostEqual(float(loss), math.log(6) + 0.5, places=5)

    def test_cache_holds_every_agent(self):
        maps = np.load(os.path.join(self.run_dir, "cache", "val", "s0.maps.npy"))
        self.assertEqual(maps.shape, (3, 128, 32, 32))
        self.assertEqual(maps.dtype, np.float16)

    def test_export_goes_through_the_converter(self):
        with open(self.out, "rb") as f:
            header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
        meta = header["__metadata__"]
        self.assertEqual(json.loads(meta["config"]), TRAIN_CAMERA)
        training = json.loads(meta["training"])
        self.assertEqual((training["backbone_steps"], training["encoder_steps"], training["fusion_steps"]), (1, 2, 1))
        self.assertEqual(header["encoder.encoder.conv1.weight"]["dtype"], "F16")
        for f in ("net_epoch_bestval.pth", "config.yaml"):
            self.assertTrue(os.path.exists(os.path.join(self.run_dir, "export-cobevmoe", f)))

    def test_a_features_only_export_has_no_camera_encoder(self):
        with open(self.twin, "rb") as f:
            header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
        cfg = json.loads(header["__metadata__"]["config"])
        self.assertNotIn("encoder", cfg)
        self.assertNotIn("comoe", cfg)
        self.assertFalse([k for k in header if k.startswith(("encoder.", "fax."))])
        self.assertIn("fusion_net.mlp_head.3.weight", header)
        self.assertIn("(BEV maps in)", json.loads(header["__metadata__"]["training"])["model"])


class EncoderStart(unittest.TestCase):
    def test_geometric_init_aligns_rays_with_cells(self):
        """After geometric_init, level 0's key embedding of a pixel's ray and its query
        embedding of a ground cell agree most for the cell the ray points at."""
        from reference.encoder import unit_channels
        from reference.model import CoBEVMoE
        torch.manual_seed(0)
        model = CoBEVMoE(TRAIN_CAMERA).float()
        before = {k: v.shape for k, v in model.state_dict().items()}
        train.geometric_init(model.fax)
        self.assertEqual({k: v.shape for k, v in model.state_dict().items()}, before)
        cv = model.fax.cross_views[0]
        k, e = (torch.from_numpy(a).float() for a in rig())
        cam = e[0, :, 3]  # the front camera's centre (homogeneous)
        # rays to ground points straight ahead, 45 degrees left and 45 right, at 10 m
        targets = torch.tensor([[10.0, 0.0], [7.07, 7.07], [7.07, -7.07]])
        rays = torch.cat([targets - cam[:2], -cam[2:3].expand(3, 1)], 1)  # to the ground, z = 0
        points = torch.cat([cam[:3] + rays / rays.norm(dim=1, keepdim=True), torch.ones(3, 1)], 1)
        with torch.no_grad():
            c = cv.cam_embed(cam.reshape(1, 4, 1, 1))
            key = unit_channels(cv.img_embed(points.reshape(3, 4, 1, 1)) - c)[:, :, 0, 0]
            query = unit_channels(cv.bev_embed(targets.reshape(3, 2, 1, 1)) - c)[:, :, 0, 0]
        sim = key @ query.T
        for i in range(3):
            self.assertEqual(int(sim[i].argmax()), i, sim)
        # and it starts the closing self-attention local (a Gaussian in its position bias)
        bias = model.fax.self_attn.rel_pos_bias.weight
        ws = int(round(math.sqrt(model.fax.self_attn.rel_pos_indices.shape[0])))
        centre = (ws - 1) * (2 * ws - 1) + (ws - 1)
        self.assertTrue(torch.all(bias[centre] == 0))
        self.assertTrue(torch.all(bias.max(0).values <= 0))

    def test_freeze_backbone_keeps_the_resnet(self):
        with tempfile.TemporaryDirectory() as d:
            data, run = os.path.join(d, "train"), os.path.join(d, "run")
            fake_world(data, 1, 1, 2)
            with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
                train.main(["encoder", "--data", data, "--run", run, "--steps", "1", "--warmup", "1",
                            "--freeze-backbone", "--geometric-init"])
            state = torch.load(os.path.join(run, "encoder", "encoder.pt"), weights_only=False)
        torch.manual_seed(0)
        from reference.model import CoBEVMoE
        fresh = CoBEVMoE(TRAIN_CAMERA).float().state_dict()
        for k, v in state["model"].items():
            if k.startswith("encoder."):  # weights and BatchNorm statistics untouched
                self.assertTrue(torch.equal(v, fresh[k]), k)
        self.assertFalse(torch.equal(state["model"]["fax.self_attn.to_qkv.weight"], fresh["fax.self_attn.to_qkv.weight"]))
        self.assertEqual(state["origin"], {"geometric_init": True})


class SceneCorrelation(unittest.TestCase):
    def test_prior_scores_zero_and_the_truth_one(self):
        rng = np.random.default_rng(3)
        truths = [rng.integers(0, 2, (8, 8)) for _ in range(5)]
        prior = [np.full((8, 8), 0.3) + np.arange(64).reshape(8, 8) for _ in range(5)]
        self.assertEqual(train.scene_correlation(prior, truths), 0.0)
        self.assertAlmostEqual(train.scene_correlation([2.0 * t - 1 for t in truths], truths), 1.0)
        self.assertLess(train.scene_correlation([-t for t in truths], truths), -0.99)


class LossAndConfig(unittest.TestCase):
    def test_loss_is_the_released_formula(self):
        args = train.main.__globals__["argparse"].Namespace(d_coe=2.0, s_coe=1.0, deml_coe=0.5, d_weight=8.0,
                                                            road_weight=1.0, lane_weight=4.0)
        loss = train.Loss(args)
        g = torch.Generator().manual_seed(0)
        logits = {"dynamic": torch.randn(2, 8, 8, generator=g), "static": torch.randn(3, 8, 8, generator=g)}
        gd = torch.randint(0, 2, (8, 8), generator=g)
        gs = torch.randint(0, 3, (8, 8), generator=g)
        deml = torch.tensor(0.7)
        total, _ = loss(logits, gd, gs, deml)
        # class-weighted CE by hand: sum of w_y * -log p_y over cells / sum of w_y
        def ce(lg, y, w):
            logp = lg.log_softmax(0)
            picked = logp.gather(0, y[None])[0]
            wy = torch.tensor(w)[y]
            return -(wy * picked).sum() / wy.sum()
        want = 2.0 * ce(logits["dynamic"], gd, [1.0, 8.0]) + ce(logits["static"], gs, [1.0, 1.0, 4.0]) + 0.5 * 0.7
        self.assertAlmostEqual(float(total), float(want), places=5)
        self.assertAlmostEqual(float(F.cross_entropy(logits["dynamic"][None], gd[None])),
                               float(ce(logits["dynamic"], gd, [1.0, 1.0])), places=5)

    def test_training_configs(self):
        self.assertEqual(TRAIN_CAMERA["encoder"]["image_height"], 128)
        self.assertEqual(TRAIN_CAMERA["fax"]["cross_view_swap"]["feat_win_size"], [[2, 2], [2, 2], [4, 4]])
        self.assertNotIn("comoe", TRAIN_CAMERA_COBEVT)
        self.assertIn("comoe", TRAIN_CAMERA)
        self.assertIsInstance(train.bf16_units(), bool)

    def test_noise_generator_matches_the_engine(self):
        # src/eval.rs tests the same numbers.
        r = evaluate.NoiseRng.for_scene(3, "a.scene.bin")
        want = [0.22888514311469707, -0.29646552437685253, 0.4740352040031889, -0.4560163215470704]
        self.assertEqual([r.gaussian() for _ in range(4)], want)
        self.assertEqual(evaluate.NoiseRng(0).next_u64(), 0xE220A8397B1DCDAF)


class Encode(unittest.TestCase):
    def test_a_camera_scene_becomes_the_reference_maps_with_its_placement_and_truth(self):
        """tools/encode.py (table1.py --encoder torch): the maps of the weights file's own
        encoder, the poses and the ground truth carried over, a features scene file."""
        torch.manual_seed(0)
        with tempfile.TemporaryDirectory() as d:
            weights = os.path.join(d, "m.safetensors")
            save_model(seeded_model(TINY_CAMERA, 3), TINY_CAMERA, weights, torch.float16)
            h, w = TINY_CAMERA["encoder"]["image_height"], TINY_CAMERA["encoder"]["image_width"]
            k, e = (torch.from_numpy(a) for a in rig())
            images = torch.randint(0, 256, (2, 4, h, w, 3), dtype=torch.uint8)
            poses = torch.tensor([[0, 0, 0, 0, 0, 0], [5, 1, 0, 0, 20, 0]], dtype=torch.float64)
            gd = torch.randint(0, 2, (64, 64), dtype=torch.uint8)  # carried, not checked
            src = os.path.join(d, "s.scene.bin")
            save_scene(src, images=images, intrinsics=k[None].repeat(2, 1, 1, 1),
                       extrinsics=e[None].repeat(2, 1, 1, 1), poses=poses, gt_dynamic=gd)
            with contextlib.redirect_stderr(io.StringIO()):
                self.assertEqual(encode.main([weights, os.path.join(d, "out"), src]), 0)
            got = evaluate.read_scene(os.path.join(d, "out", "s.scene.bin"))
            self.assertEqual(set(got), {"features", "poses", "gt_dynamic"})
            model, _ = evaluate.load_model(weights)
            with torch.no_grad():
                want = encode_scene(model.encoder, model.fax, images, k[None].repeat(2, 1, 1, 1),
                                    e[None].repeat(2, 1, 1, 1))
            self.assertEqual(got["features"].dtype, torch.float32)
            self.assertTrue(torch.equal(got["features"], want.float()))
            self.assertTrue(torch.equal(got["gt_dynamic"], gd))
            self.assertTrue(torch.equal(got["poses"], poses.float()))


if __name__ == "__main__":
    unittest.main()
