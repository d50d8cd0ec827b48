"""Tests of the camera encoder's reference (docs/numerics.md section 7) and its conversion: key
names and shapes written out from torchvision's and the official layout, shapes, determinism,
and literal computations (the image-plane embedding of a toy camera, the window and grid
index maps, the BEV grid's corners, one window's cross-attention by loops). The comparison with
the official code itself needs einops and torchvision and is not run here.
Run: tools/.venv/bin/python -m unittest discover -s tools -p "test_*.py"
"""
import copy
import math
import os
import sys
import tempfile
import unittest

import torch
import yaml
from safetensors.torch import load_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import convert  # noqa: E402
from reference import encoder as enc  # noqa: E402
from reference.config import ENCODER_OPV2V, FAX_OPV2V, FULL, TINY_CAMERA  # noqa: E402
from reference.model import CoBEVMoE  # noqa: E402
from reference.weights import load_rounded, seeded_model, state_for_export  # noqa: E402
from test_tools import read_config, run_main  # noqa: E402


def resnet_keys(num_layers):
    """torchvision's ResNet parameter and buffer names and shapes (without fc), under encoder.encoder."""
    keys = {"conv1.weight": (64, 3, 7, 7)}
    bn = lambda p, c: {f"{p}.{k}": (c,) for k in ("weight", "bias", "running_mean", "running_var")} | \
        {f"{p}.num_batches_tracked": ()}
    keys |= bn("bn1", 64)
    c_in = 64
    for s, (blocks, c) in enumerate(zip({18: (2, 2, 2, 2), 34: (3, 4, 6, 3)}[num_layers], (64, 128, 256, 512))):
        for b in range(blocks):
            p = f"layer{s + 1}.{b}"
            keys[f"{p}.conv1.weight"] = (c, c_in if b == 0 else c, 3, 3)
            keys[f"{p}.conv2.weight"] = (c, c, 3, 3)
            keys |= bn(f"{p}.bn1", c) | bn(f"{p}.bn2", c)
            if b == 0 and s > 0:
                keys[f"{p}.downsample.0.weight"] = (c, c_in, 1, 1)
                keys |= bn(f"{p}.downsample.1", c)
        c_in = c
    return {f"encoder.encoder.{k}": v for k, v in keys.items()}


def fax_keys(cfg, level_channels):
    """The official FAX state_dict names and shapes, written out from fax_modules' layout."""
    f = cfg["fax"]
    dims, cv, sw = f["dim"], f["cross_view"], f["cross_view_swap"]
    bev = f["bev_embedding"]
    s0 = bev["upsample_scales"][0]
    keys = {"bev_embedding.learned_features": (dims[0], bev["bev_height"] // s0, bev["bev_width"] // s0)}
    bn = lambda p, c: {f"{p}.{k}": (c,) for k in ("weight", "bias", "running_mean", "running_var")} | \
        {f"{p}.num_batches_tracked": ()}
    ln = lambda p, c: {f"{p}.weight": (c,), f"{p}.bias": (c,)}
    for i, (d, c) in enumerate(zip(dims, level_channels)):
        p = f"cross_views.{i}"
        inner = cv["heads"][i] * cv["dim_head"][i]
        keys |= bn(f"{p}.feature_linear.0", c) | {f"{p}.feature_linear.2.weight": (d, c, 1, 1)}
        keys |= bn(f"{p}.feature_proj.0", c) | {f"{p}.feature_proj.2.weight": (d, c, 1, 1)}
        if sw["bev_embedding_flag"][i]:
            keys |= {f"{p}.bev_embed.weight": (d, 2, 1, 1), f"{p}.bev_embed.bias": (d,)}
        keys |= {f"{p}.img_embed.weight": (d, 4, 1, 1), f"{p}.cam_embed.weight": (d, 4, 1, 1)}
        for a in ("cross_win_attend_1", "cross_win_attend_2"):
            for t in ("to_q", "to_k", "to_v"):
                keys |= ln(f"{p}.{a}.{t}.0", d) | {f"{p}.{a}.{t}.1.weight": (inner, d), f"{p}.{a}.{t}.1.bias": (inner,)}
            keys |= {f"{p}.{a}.proj.weight": (d, inner), f"{p}.{a}.proj.bias": (d,)}
        for m in ("mlp_1", "mlp_2"):
            keys |= {f"{p}.{m}.0.weight": (2 * d, d), f"{p}.{m}.0.bias": (2 * d,),
                     f"{p}.{m}.2.weight": (d, 2 * d), f"{p}.{m}.2.bias": (d,)}
        keys |= ln(f"{p}.prenorm_1", d) | ln(f"{p}.prenorm_2", d) | ln(f"{p}.postnorm", d)
        for j in range(f["middle"][i]):
            q = f"layers.{i}.{j}"
            keys |= {f"{q}.conv1.weight": (d // 4, d, 1, 1), f"{q}.conv2.weight": (d // 4, d // 4, 3, 3),
                     f"{q}.conv3.weight": (d, d // 4, 1, 1)}
            keys |= bn(f"{q}.bn1", d // 4) | bn(f"{q}.bn2", d // 4) | bn(f"{q}.bn3", d)
        if i < len(dims) - 1:
            q = f"downsample_layers.{i}.0"
            keys |= {f"{q}.0.weight": (d // 4, d, 3, 3), f"{q}.2.weight": (dims[i + 1], dims[i + 1], 3, 3),
                     f"{q}.5.weight": (dims[i + 1], dims[i + 1], 1, 1)}
            keys |= bn(f"{q}.3", dims[i + 1]) | bn(f"{q}.6", dims[i + 1])
    heads, ws = dims[-1] // f["self_attn"]["dim_head"], f["self_attn"]["window_size"]
    keys |= {"self_attn.to_qkv.weight": (3 * dims[-1], dims[-1]), "self_attn.to_out.0.weight": (dims[-1], dims[-1]),
             "self_attn.rel_pos_bias.weight": ((2 * ws - 1) ** 2, heads)}
    return {f"fax.{k}": v for k, v in keys.items()}


def cameras(n, size, seed=0):
    """Intrinsics of a ~60 degree camera and rigid camera-to-vehicle extrinsics for cameras facing
    front, right, back, left (camera x right, y down, z forward)."""
    g = torch.Generator().manual_seed(seed)
    k = torch.zeros(n, 4, 3, 3, dtype=torch.float64)
    e = torch.zeros(n, 4, 4, 4, dtype=torch.float64)
    for a in range(n):
        for c in range(4):
            j = torch.rand(3, generator=g, dtype=torch.float64) - 0.5
            f = size * (0.6 + 0.05 * j[0])
            k[a, c] = torch.tensor([[f, 0, size / 2 + j[1]], [0, f, size / 2 + j[2]], [0, 0, 1]])
            yaw = math.radians(-90 * c + 4 * float(j[0]))
            fwd = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0], dtype=torch.float64)
            right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0], dtype=torch.float64)
            down = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
            e[a, c, :3, 0], e[a, c, :3, 1], e[a, c, :3, 2] = right, down, fwd
            e[a, c, :3, 3] = torch.tensor([1.5 * math.cos(yaw), 0.8 * math.sin(yaw), 1.7])
            e[a, c, 3, 3] = 1
    return k, e


def camera_scene(n, size, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (n, 4, size, size, 3), generator=g, dtype=torch.uint8)
    return (images, *cameras(n, size, seed))


class Layout(unittest.TestCase):
    def test_resnet34_names_are_torchvisions(self):
        got = {f"encoder.{k}": tuple(v.shape) for k, v in enc.ResnetEncoder(ENCODER_OPV2V).state_dict().items()}
        self.assertEqual(got, resnet_keys(34))
        self.assertEqual(sum(math.prod(s) for k, s in got.items() if "running" not in k and "num_batches" not in k),
                         21797672 - 513000)  # torchvision's resnet34 less its fc (512 * 1000 + 1000)

    def test_the_published_fax_names_and_shapes(self):
        fax = enc.FAXModule(FAX_OPV2V, enc.resnet_level_shapes(ENCODER_OPV2V))
        got = {f"fax.{k}": tuple(v.shape) for k, v in fax.state_dict().items()}
        self.assertEqual(got, fax_keys({"fax": FAX_OPV2V}, [128, 256, 512]))
        # the grids, the image planes and the self-attention's index are computed, never stored
        self.assertFalse(any("grid" in k or "image_plane" in k or "rel_pos_indices" in k for k in got))

    def test_the_camera_model_exports_both_stages_and_the_bev_model_neither(self):
        keys = state_for_export(CoBEVMoE(TINY_CAMERA), torch.float32)
        want = {k: s for k, s in resnet_keys(34).items() if not k.endswith("num_batches_tracked")}
        want |= {k: s for k, s in fax_keys(TINY_CAMERA, [128, 256, 512]).items() if not k.endswith("num_batches_tracked")}
        self.assertEqual({k: tuple(v.shape) for k, v in keys.items() if k.startswith(("encoder.", "fax."))}, want)
        self.assertFalse(any(k.startswith(("encoder.", "fax.")) for k in state_for_export(CoBEVMoE(FULL), torch.float32)))

    def test_level_shapes_follow_the_convs_arithmetic(self):
        resnet = enc.ResNet(18).eval()
        for h, w in ((64, 64), (100, 76), (33, 47)):
            with torch.no_grad():
                levels = resnet(torch.zeros(1, 3, h, w))
            cfg = {"image_height": h, "image_width": w, "id_pick": [0, 1, 2, 3]}
            self.assertEqual(enc.resnet_level_shapes(cfg), [tuple(x.shape[1:]) for x in levels])
        self.assertEqual(enc.resnet_level_shapes(ENCODER_OPV2V), [(128, 64, 64), (256, 32, 32), (512, 16, 16)])


class Indexing(unittest.TestCase):
    def test_window_and_grid_partitions_by_index(self):
        h, w, wh, ww = 6, 8, 3, 2
        x = torch.arange(h * w, dtype=torch.float64).reshape(1, h, w, 1)
        win, grid = enc.to_windows(x, wh, ww)[0, ..., 0], enc.to_grid(x, wh, ww)[0, ..., 0]
        self.assertEqual(tuple(win.shape), (2, 4, 3, 2))
        for gx in range(h // wh):
            for gy in range(w // ww):
                for i in range(wh):
                    for j in range(ww):
                        self.assertEqual(win[gx, gy, i, j], (gx * wh + i) * w + gy * ww + j)
                        self.assertEqual(grid[gx, gy, i, j], (i * (h // wh) + gx) * w + j * (w // ww) + gy)
        self.assertTrue(torch.equal(enc.from_windows(enc.to_windows(x, wh, ww)), x))

    def test_keys_are_zero_padded_at_the_bottom_and_right(self):
        x = torch.ones(1, 1, 5, 3)
        p = enc.pad_to_multiple(x, 4, 2)
        self.assertEqual(tuple(p.shape), (1, 1, 8, 4))
        self.assertEqual(p.sum().item(), 15)
        self.assertEqual(p[0, 0, :5, :3].sum().item(), 15)
        self.assertEqual(tuple(enc.pad_to_multiple(torch.ones(1, 8, 4), 4, 2).shape), (1, 8, 4))

    def test_self_attention_index_for_a_two_by_two_window(self):
        # tokens (0,0), (0,1), (1,0), (1,1); index (dy + 1) * 3 + (dx + 1)
        want = torch.tensor([[4, 3, 1, 0], [5, 4, 2, 1], [7, 6, 4, 3], [8, 7, 5, 4]])
        self.assertTrue(torch.equal(enc.self_attention_index(2), want))

    def test_the_downsample_unshuffles_channel_major(self):
        x = torch.arange(2 * 4 * 6, dtype=torch.float64).reshape(1, 2, 4, 6)
        y = enc.downsample_block(8, 8)[0][1](x)  # the PixelUnshuffle(2)
        for c in range(2):
            for i in range(2):
                for j in range(2):
                    self.assertTrue(torch.equal(y[0, c * 4 + 2 * i + j], x[0, c, i::2, j::2]))

    def test_the_bev_grid_runs_from_the_front_left_corner_to_the_back_right(self):
        bev = FAX_OPV2V["bev_embedding"]
        g = enc.bev_world_grid(bev, 2)  # [2, 128, 128]: x forward, y left, metres
        self.assertEqual(tuple(g.shape), (2, 128, 128))
        self.assertTrue(torch.allclose(g[:, 0, 0], torch.tensor([50.0, 50.0], dtype=torch.float64)))
        self.assertTrue(torch.allclose(g[:, -1, -1], torch.tensor([-50.0, -50.0], dtype=torch.float64)))
        # rows go backwards, columns to the right, in steps of 100 m / 127 (linspace's ends included)
        self.assertAlmostEqual((g[0, 0, 0] - g[0, 1, 0]).item(), 100 / 127, places=12)
        self.assertAlmostEqual((g[1, 0, 0] - g[1, 0, 1]).item(), 100 / 127, places=12)
        self.assertTrue(torch.equal(g[0, :, 0], g[0, :, 5]))


class Images(unittest.TestCase):
    def test_normalisation_by_hand(self):
        img = torch.tensor([[[[255, 0, 128]]]], dtype=torch.uint8)  # [1, 1, 1, 3]
        x = enc.prepare_images(img, 1, 1)
        want = [(1 - 0.485) / 0.229, (0 - 0.456) / 0.224, (128 / 255 - 0.406) / 0.225]
        self.assertEqual(tuple(x.shape), (1, 3, 1, 1))
        for c in range(3):
            self.assertAlmostEqual(x[0, c, 0, 0].item(), want[c], places=14)

    def test_bilinear_resize_with_half_pixel_centres(self):
        x = torch.tensor([[[[0.0, 1.0]]]], dtype=torch.float64)  # [1, 1, 1, 2]
        y = enc.resize_images(x, 1, 4)[0, 0, 0]
        # sources (i + 0.5) / 2 - 0.5 = -0.25, 0.25, 0.75, 1.25, clamped to [0, 1]
        self.assertTrue(torch.allclose(y, torch.tensor([0.0, 0.25, 0.75, 1.0], dtype=torch.float64)))
        img = torch.full((1, 2, 10, 14, 3), 200, dtype=torch.uint8)
        out = enc.prepare_images(img, 8, 8)
        self.assertEqual(tuple(out.shape), (1, 2, 3, 8, 8))
        self.assertTrue(torch.allclose(out, enc.prepare_images(img[:, :, :8, :8], 8, 8)))

    def test_images_must_be_u8(self):
        with self.assertRaisesRegex(ValueError, "u8"):
            enc.prepare_images(torch.zeros(1, 4, 4, 3), 4, 4)


class Encoder(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.model = seeded_model(TINY_CAMERA, 21).double()
        cls.scene = camera_scene(2, 64, 3)
        cls.trace = {}
        with torch.no_grad():
            cls.bev = enc.encode_scene(cls.model.encoder, cls.model.fax, *cls.scene, trace=cls.trace)

    def test_shapes_and_the_trace(self):
        self.assertEqual(tuple(self.bev.shape), (2, 32, 16, 16))
        self.assertEqual(self.bev.dtype, torch.float64)
        shapes = {k: tuple(v.shape) for k, v in self.trace.items()}
        self.assertEqual(shapes["input"], (8, 3, 64, 64))
        self.assertEqual([shapes[f"resnet.layer{k}"] for k in (2, 3, 4)], [(8, 128, 8, 8), (8, 256, 4, 4), (8, 512, 2, 2)])
        for i, s in enumerate((64, 32, 16)):
            for stage in ("attend_1", "window", "attend_2", "cross_view", "bottlenecks"):
                self.assertEqual(shapes[f"fax.{i}.{stage}"], (2, 32, s, s), (i, stage))
        self.assertEqual(shapes["fax.0.bev_embed"], (8, 32, 64, 64))
        self.assertNotIn("fax.1.bev_embed", shapes)
        self.assertEqual(shapes["fax.1.downsample"], (2, 32, 16, 16))
        self.assertNotIn("fax.2.downsample", shapes)
        self.assertTrue(torch.equal(self.trace["fax.self_attn"], self.bev))
        self.assertGreater(self.bev.std().item(), 0.1)  # not a constant map

    def test_deterministic_and_per_agent(self):
        with torch.no_grad():
            again = enc.encode_scene(self.model.encoder, self.model.fax, *self.scene)
            one = enc.encode_scene(self.model.encoder, self.model.fax, *(t[1:] for t in self.scene))
        self.assertTrue(torch.equal(again, self.bev))
        self.assertTrue(torch.allclose(one[0], self.bev[1], rtol=0, atol=1e-12))
        self.assertFalse(torch.allclose(self.bev[0], self.bev[1]))
        self.assertTrue(torch.equal(seeded_model(TINY_CAMERA, 21).state_dict()["fax.bev_embedding.learned_features"],
                                    self.model.state_dict()["fax.bev_embedding.learned_features"].float()))

    def test_the_image_plane_embedding_of_a_toy_camera_by_hand(self):
        cv = self.model.fax.cross_views[0]
        k, e = self.scene[1][0, 2], self.scene[2][0, 2]  # agent 0, camera 2
        w_img, w_cam = cv.img_embed.weight[:, :, 0, 0], cv.cam_embed.weight[:, :, 0, 0]
        got = self.trace["fax.0.img_embed"][2]  # (agent, camera) flattened
        h, w = got.shape[1:]
        for r, c in ((0, 0), (3, 5), (h - 1, w - 1)):
            # the pixel is linspace(0, 1) scaled by the image size: the corners are (0, 0) and (64, 64)
            pixel = torch.tensor([c / (w - 1) * 64, r / (h - 1) * 64, 1.0], dtype=torch.float64)
            ray = torch.linalg.solve(k, pixel)
            point = e @ torch.cat([ray, torch.ones(1, dtype=torch.float64)])
            v = w_img @ point - w_cam @ e[:, 3]
            self.assertTrue(torch.allclose(got[:, r, c], v / (v.norm() + 1e-7), rtol=0, atol=1e-12), (r, c))

    def test_one_window_of_the_cross_attention_by_loops(self):
        torch.manual_seed(4)
        att = enc.CrossWinAttention(6, 2, 3, True).double()
        with torch.no_grad():
            for p in att.parameters():
                p.uniform_(-0.5, 0.5)
            q = torch.randn(1, 3, 2, 1, 2, 2, 6, dtype=torch.float64)  # 3 query cameras, 2 x 1 windows
            k = torch.randn(1, 4, 1, 2, 3, 1, 6, dtype=torch.float64)  # 4 cameras, 1 x 2 windows of 3 x 1
            v = torch.randn(1, 4, 1, 2, 3, 1, 6, dtype=torch.float64)
            skip = torch.randn(1, 2, 1, 2, 2, 6, dtype=torch.float64)
            got = att(q, k, v, skip)
            lin = lambda seq, x: seq[1](seq[0](x))
            for gx in range(2):
                # query window (gx, 0) pairs with key window of the same flat index: (0, gx)
                keys = torch.stack([k[0, n, 0, gx, i, 0] for n in range(4) for i in range(3)])
                vals = torch.stack([v[0, n, 0, gx, i, 0] for n in range(4) for i in range(3)])
                kk, vv = lin(att.to_k, keys), lin(att.to_v, vals)
                for i in range(2):
                    for j in range(2):
                        outs = []
                        for n in range(3):
                            qq = lin(att.to_q, q[0, n, gx, 0, i, j])
                            heads = []
                            for m in range(2):
                                s = slice(3 * m, 3 * m + 3)
                                weights = torch.softmax(kk[:, s] @ qq[s] / math.sqrt(3), dim=0)  # all 12 keys
                                heads.append(weights @ vv[:, s])
                            outs.append(att.proj(torch.cat(heads)))
                        want = torch.stack(outs).mean(0) + skip[0, gx, 0, i, j]
                        self.assertTrue(torch.allclose(got[0, gx, 0, i, j], want, rtol=0, atol=1e-12))


class Model(unittest.TestCase):
    def test_from_images_equals_from_the_encoders_maps(self):
        model = seeded_model(TINY_CAMERA, 8).double()
        images, k, e = camera_scene(2, 64, 9)
        poses = torch.tensor([[0.0, 0, 0, 0, 0, 0], [8.0, 3.0, 0, 0, 30.0, 0]], dtype=torch.float64)
        with torch.no_grad():
            a = model(images=images, intrinsics=k, extrinsics=e, poses=poses)
            b = model(a["bev"], poses=poses)
        self.assertEqual(tuple(a["bev"].shape), (2, 32, 16, 16))
        for key in ("warped", "f_c", "gate", "fused", "dynamic_prob", "static_prob"):
            self.assertTrue(torch.equal(a[key], b[key]), key)
        self.assertNotIn("bev", b)

    def test_a_bev_model_refuses_images_and_both_inputs_are_refused(self):
        images, k, e = camera_scene(1, 64)
        poses = torch.zeros(1, 6, dtype=torch.float64)
        with self.assertRaisesRegex(ValueError, "no camera encoder"):
            CoBEVMoE(FULL)(images=images, intrinsics=k, extrinsics=e, poses=poses)
        with self.assertRaisesRegex(ValueError, "not both"):
            CoBEVMoE(TINY_CAMERA)(torch.zeros(1, 32, 16, 16), images=images, intrinsics=k, extrinsics=e, poses=poses)
        with self.assertRaisesRegex(ValueError, "intrinsics"):
            enc.encode_scene(None, None, images, k[:, :3], e)


def trainer_yaml(hypes):
    """The config.yaml as the official trainer writes it: yaml.dump after the model was built, so
    fax holds backbone_output_shape as torch.Size objects."""
    hypes = copy.deepcopy(hypes)
    shapes = enc.resnet_level_shapes(hypes["model"]["args"]["encoder"])
    hypes["model"]["args"]["fax"]["backbone_output_shape"] = [torch.Size([1, 1, 4, *s]) for s in shapes]
    return yaml.dump(hypes)


class ConvertCamera(unittest.TestCase):
    """A camera checkpoint (encoder.*, fax.*) as the official trainer saves it, tiny sizes."""

    @classmethod
    def setUpClass(cls):
        cls.model = seeded_model(TINY_CAMERA, 5)  # shared, never changed: each test edits a copy
        cls.rounded = state_for_export(load_rounded(seeded_model(TINY_CAMERA, 5), torch.float16), torch.float16)

    def setUp(self):
        self.state = dict(self.model.state_dict())
        self.state["encoder.encoder.fc.weight"] = torch.zeros(1000, 512)
        self.state["encoder.encoder.fc.bias"] = torch.zeros(1000)
        self.hypes = convert.official_hypes(TINY_CAMERA)

    def convert_files(self, extra=()):
        d = tempfile.mkdtemp()
        ckpt, hyp, out = (os.path.join(d, n) for n in ("net_epoch_bestval.pth", "config.yaml", "m.safetensors"))
        torch.save(self.state, ckpt)
        with open(hyp, "w") as f:
            f.write(trainer_yaml(self.hypes))
        return (*run_main([ckpt, hyp, out, *extra]), out)

    def test_kept_with_the_config_sections_and_the_classifier_dropped(self):
        rc, stdout, stderr, out = self.convert_files()
        self.assertEqual(rc, 0, stderr)
        self.assertIn("from images", stdout)
        self.assertIn("encoder.encoder.fc.", stdout)
        cfg = read_config(out)
        self.assertEqual(cfg, TINY_CAMERA)
        tensors = load_file(out)
        want = state_for_export(self.model, torch.float32)
        self.assertEqual(set(tensors), set(want))
        self.assertTrue(all(torch.equal(tensors[k], want[k]) for k in want))
        loaded = CoBEVMoE(cfg).double().eval()
        loaded.load_state_dict(tensors, strict=False)
        scene = camera_scene(1, 64, 2)
        original = copy.deepcopy(self.model).double()
        with torch.no_grad():
            a = enc.encode_scene(loaded.encoder, loaded.fax, *scene)
            b = enc.encode_scene(original.encoder, original.fax, *scene)
        self.assertTrue(torch.equal(a, b))

    def test_f16_and_bev_only(self):
        rc, _, stderr, out = self.convert_files(["--f16"])
        self.assertEqual(rc, 0, stderr)
        tensors = load_file(out)
        want = self.rounded
        self.assertEqual(tensors["encoder.encoder.conv1.weight"].dtype, torch.float16)
        self.assertTrue(all(torch.equal(tensors[k], want[k]) for k in want))
        rc, stdout, stderr, out = self.convert_files(["--bev-only"])
        self.assertEqual(rc, 0, stderr)
        self.assertNotIn("encoder", read_config(out))
        self.assertFalse(any(k.startswith(("encoder.", "fax.")) for k in load_file(out)))
        self.assertIn("from BEV features", stdout)

    def test_missing_and_one_sided_camera_tensors_are_named(self):
        del self.state["fax.cross_views.1.img_embed.weight"]
        self.state["fax.cross_views.1.bev_embed.weight"] = torch.zeros(32, 2, 1, 1)
        with self.assertRaises(convert.ConversionError) as e:
            convert.convert(self.state, self.hypes)
        self.assertIn("missing tensor: fax.cross_views.1.img_embed.weight", str(e.exception))
        self.assertIn("unexpected tensor: fax.cross_views.1.bev_embed.weight", str(e.exception))
        state = {k: v for k, v in self.state.items() if not k.startswith("fax.")}
        with self.assertRaisesRegex(convert.ConversionError, "holds encoder.\\* tensors but no fax.\\*"):
            convert.convert(state, self.hypes)
        del self.hypes["model"]["args"]["fax"]
        with self.assertRaisesRegex(convert.ConversionError, "no model.args.fax"):
            convert.convert(self.state, self.hypes)

    def refused(self, edit, *wants):
        hypes = copy.deepcopy(self.hypes)
        edit(hypes["model"]["args"])
        with self.assertRaises(convert.ConversionError) as e:
            convert.convert(self.state, hypes)
        for want in wants:
            self.assertIn(want, str(e.exception))

    def test_configs_the_official_code_cannot_run_are_refused_naming_the_numbers(self):
        swap = lambda key, i, v: lambda a: a["fax"]["cross_view_swap"][key].__setitem__(i, v)
        self.refused(swap("feat_win_size", 1, [1, 1]),
                     "at level 1: 2 x 2 = 4 BEV windows of 16 x 16 but 4 x 4 = 16 image windows of 1 x 1 over the 4 x 4 ResNet level")
        self.refused(swap("q_win_size", 0, [12, 16]), "q_win_size[0] [12, 16] must divide level 0's BEV of 64 x 64")
        self.refused(lambda a: a["fax"].update(dim=[32, 32, 64]), "every level must have the same width")
        self.refused(lambda a: a["fax"].update(dim=[30, 30, 30]), "multiple of 4")
        self.refused(lambda a: a["fax"]["self_attn"].update(window_size=8), "window_size 8", "16 x 16")
        self.refused(lambda a: a["fax"]["bev_embedding"].update(upsample_scales=[4, 8, 16]),
                     "the camera encoder gives 8 x 8 maps, but bev_height / downsample_rate x bev_width / downsample_rate is 16 x 16")
        self.refused(lambda a: a["encoder"].update(num_layers=18), "num_layers 18: the engine runs ResNet34 only")
        self.refused(lambda a: a["encoder"].update(image_height=80), "80 x 64 must be multiples of 32")
        self.refused(lambda a: a["encoder"].update(id_pick=[1, 2]), "model.args.fax.dim must be a list of 2")
        self.refused(swap("bev_embedding_flag", 2, "yes"), "bev_embedding_flag[2] must be true or false")
        self.refused(lambda a: a["fax"].update(backbone_output_shape=[[1, 1, 4, 128, 8, 8]] * 3),
                     "backbone_output_shape")
        self.refused(lambda a: a["fax"].pop("self_attn"), "model.args.fax lacks self_attn")

    def test_the_published_camera_config_reads(self):
        args = convert.official_hypes(FULL)["model"]["args"]
        args["encoder"] = dict(ENCODER_OPV2V, pretrained=True)
        args["fax"] = copy.deepcopy(FAX_OPV2V)
        hypes = convert.load_hypes(trainer_yaml({"model": {"args": args}}))
        self.assertIsInstance(hypes["model"]["args"]["fax"]["backbone_output_shape"][0], list)
        cfg = convert.config_from_yaml(hypes, True, with_camera=True)
        self.assertEqual(cfg["fax"], FAX_OPV2V)
        self.assertEqual(cfg["encoder"], ENCODER_OPV2V)
        with self.assertRaises(yaml.YAMLError):  # still no arbitrary Python objects
            convert.load_hypes("x: !!python/object/apply:os.system ['true']")


if __name__ == "__main__":
    unittest.main()
