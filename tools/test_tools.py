"""Tests of the Python side: exported names and shapes against docs/numerics.md, the converter's
strictness, and the reference's own invariants and literal checks of CoMoE, FusionModule, DEML
and PCD. Run: tools/.venv/bin/python -m unittest discover -s tools -p "test_*.py"
"""
import contextlib
import copy
import io
import json
import math
import os
import sys
import tempfile
import unittest

import torch
import torch.nn.functional as F
import yaml
from safetensors.torch import load_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import convert  # noqa: E402
from reference import comoe, geometry  # noqa: E402
from reference.config import FULL, TINY, TINY_COMPRESS, TINY_STATIC  # noqa: E402
from reference.model import CoBEVMoE  # noqa: E402
from reference.weights import load_rounded, seeded_model, state_for_export  # noqa: E402


def official_keys(cfg):
    """The tensor list of docs/numerics.md sections 4-6, written out from the text, with shapes."""
    f = cfg["fax_fusion"]
    c, mlp, l, ws = f["input_dim"], f["mlp_dim"], f["agent_size"], f["window_size"]
    heads, n = c // f["dim_head"], l * ws * ws
    keys = {}
    for j in range(f["depth"]):
        for kind in ("window", "grid"):
            a = f"fusion_net.layers.{j}.{kind}_attention"
            keys.update({f"{a}.norm.weight": (c,), f"{a}.norm.bias": (c,),
                         f"{a}.fn.to_qkv.weight": (3 * c, c), f"{a}.fn.to_out.0.weight": (c, c),
                         f"{a}.fn.relative_position_bias_table.weight": ((2 * l - 1) * (2 * ws - 1) ** 2, heads),
                         f"{a}.fn.relative_position_index": (n, n)})
            d = f"fusion_net.layers.{j}.{kind}_ffd"
            keys.update({f"{d}.norm.weight": (c,), f"{d}.norm.bias": (c,),
                         f"{d}.fn.net.0.weight": (mlp, c), f"{d}.fn.net.0.bias": (mlp,),
                         f"{d}.fn.net.3.weight": (c, mlp), f"{d}.fn.net.3.bias": (c,)})
    keys.update({"fusion_net.mlp_head.2.weight": (c,), "fusion_net.mlp_head.2.bias": (c,),
                 "fusion_net.mlp_head.3.weight": (c, c), "fusion_net.mlp_head.3.bias": (c,)})
    chans = [cfg["decoder"]["input_dim"]] + list(reversed(cfg["decoder"]["num_ch_dec"]))
    for s in range(cfg["decoder"]["num_layer"]):
        cin, cout = chans[s], chans[s + 1]
        for k, ci in ((6 * s, cin), (6 * s + 3, cout)):
            keys[f"decoder.decoder.{k}.weight"] = (cout, ci, 3, 3)
            keys[f"decoder.decoder.{k}.bias"] = (cout,)
            for p in ("weight", "bias", "running_mean", "running_var"):
                keys[f"decoder.decoder.{k + 1}.{p}"] = (cout,)
    sh = cfg["seg_head_dim"]
    keys.update({"seg_head.dynamic_head.weight": (cfg["output_class"], sh, 3, 3),
                 "seg_head.dynamic_head.bias": (cfg["output_class"],)})
    static = cfg.get("output_class_static", cfg["output_class"])
    keys.update({"seg_head.static_head.weight": (static, sh, 3, 3), "seg_head.static_head.bias": (static,)})
    if cfg.get("comoe"):
        m, fm, l = cfg["comoe"], cfg["fusion_module"], cfg["max_cav"]
        lat, hid, k = m["latent_dim"], m["mlp_hidden_dim"], m["kernel_size"]
        for j in range(l):
            keys.update({f"comoe.mlplist.{j}.fc1.weight": (hid, m["mlp_input_dim"]), f"comoe.mlplist.{j}.fc1.bias": (hid,),
                         f"comoe.mlplist.{j}.fc2.weight": (lat, hid), f"comoe.mlplist.{j}.fc2.bias": (lat,)})
        keys.update({"comoe.moe.gate.weight": (l, c), "comoe.moe.gate.bias": (l,),
                     "comoe.kernel_generator.deconv.weight": (lat, c * c, k, k),
                     "comoe.kernel_generator.deconv.bias": (c * c,)})
        wide = (l + 1) * fm["in_channels"]
        se = wide // fm["attention_reduction"]
        out = fm["out_channels"]
        keys.update({"fusion_module.se.1.weight": (se, wide, 1, 1), "fusion_module.se.1.bias": (se,),
                     "fusion_module.se.3.weight": (l + 1, se, 1, 1), "fusion_module.se.3.bias": (l + 1,),
                     "fusion_module.conv.weight": (out, wide, 1, 1), "fusion_module.conv.bias": (out,)})
        for p in ("weight", "bias", "running_mean", "running_var"):
            keys[f"fusion_module.bn.{p}"] = (out,)
    if cfg.get("compression"):
        small = c // cfg["compression"]
        for part, k, cin, cout in (("encoder", 0, c, small), ("decoder", 0, small, c), ("decoder", 3, c, c)):
            name = f"naive_compressor.{part}"
            keys.update({f"{name}.{k}.weight": (cout, cin, 3, 3), f"{name}.{k}.bias": (cout,)})
            for p in ("weight", "bias", "running_mean", "running_var"):
                keys[f"{name}.{k + 1}.{p}"] = (cout,)
    return keys


def official_yaml(cfg):
    """model.args as the official trainer's config.yaml lays it out (without the loss and the
    data sections, which the converter does not read)."""
    args = {k: copy.deepcopy(cfg[k]) for k in ("max_cav", "fax_fusion", "sttf", "decoder", "seg_head_dim", "target", "output_class")}
    args["compression"] = cfg.get("compression", 0)
    args["encoder"] = {"num_layers": 34, "pretrained": True, "image_width": 512, "image_height": 512, "id_pick": [1, 2, 3]}
    args["fax"] = {"bev_embedding": {"bev_height": cfg["bev_shape"][0] * 8, "bev_width": cfg["bev_shape"][1] * 8}}
    core = "corpbevt"
    if cfg.get("comoe"):
        args["comoe"] = copy.deepcopy(cfg["comoe"])
        args["fusion_module"] = copy.deepcopy(cfg["fusion_module"])
        core = "cobevmoe"
    if "output_class_static" in cfg:
        args["output_class_static"] = cfg["output_class_static"]
    return {"model": {"core_method": core, "args": args}}


COBEVT = {k: v for k, v in FULL.items() if k not in ("comoe", "fusion_module", "output_class_static")} | {"target": "dynamic"}

# The comoe section of the published cobevmoe_static.yaml (released code, commit 998d69e): its
# feature_dim is not the maps' 128 channels, and static pooling to 4 x 4 gives 128*4*4 = 2048
# values per slot where its MLPs take 256. The released model cannot run it.
PUBLISHED_STATIC_COMOE = """
feature_dim: 2048
mlp_input_dim: 256
mlp_hidden_dim: 512
latent_dim: 128
kernel_size: 3
pool_type: 'static'
pool_kernel_size: 4
pool_stride: 8
padding_mode: reflect
mask_fill_value: -1.0e+9
use_residual: true
residual_weight: 0.1
"""


def camera_tensors():
    """A few camera-encoder tensors, not a whole encoder: only --bev-only converts them (by dropping)."""
    return {"encoder.encoder.conv1.weight": torch.zeros(64, 3, 7, 7),
            "encoder.encoder.bn1.weight": torch.ones(64),
            "fax.bev_embedding.learned_features": torch.zeros(128, 32, 32)}


def tiny_scene(cfg, agents, seed):
    g = torch.Generator().manual_seed(seed)
    c, (h, w) = cfg["fax_fusion"]["input_dim"], cfg["bev_shape"]
    feats = torch.rand(agents, c, h, w, generator=g, dtype=torch.float64) * 2 - 1
    feats = feats + torch.rand(agents, c, 1, 1, generator=g, dtype=torch.float64) * 2 - 1
    poses = torch.tensor([[3.0, 1.0, 0.0, 0.0, 10.0, 0.0], [9.0, -4.0, 0.0, 0.0, 40.0, 0.0],
                          [-12.0, 15.0, 0.0, 0.0, 130.0, 0.0]][:agents], dtype=torch.float64)
    return feats, poses


def read_config(path):
    with open(path, "rb") as f:
        header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
    return json.loads(header["__metadata__"]["config"])


def run_main(argv):
    """convert.main with its stdout and stderr captured: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = convert.main(argv)
    return rc, out.getvalue(), err.getvalue()


def write_checkpoint(d, state, hypes):
    ckpt, hyp = os.path.join(d, "net_epoch_bestval.pth"), os.path.join(d, "config.yaml")
    torch.save(state, ckpt)
    with open(hyp, "w") as f:
        yaml.safe_dump(hypes, f)
    return ckpt, hyp


class ExportedNames(unittest.TestCase):
    def test_full_model_keys_and_shapes_equal_the_reference_list(self):
        got = {k: tuple(v.shape) for k, v in state_for_export(CoBEVMoE(FULL), torch.float32).items()}
        self.assertEqual(got, official_keys(FULL))
        self.assertEqual(got["comoe.kernel_generator.deconv.weight"], (128, 16384, 3, 3))
        self.assertEqual(got["comoe.mlplist.4.fc1.weight"], (512, 256))
        self.assertEqual(got["fusion_module.se.1.weight"], (192, 768, 1, 1))
        self.assertEqual(got["fusion_module.se.3.weight"], (6, 192, 1, 1))

    def test_tiny_static_squeeze_width_is_not_a_multiple_of_four(self):
        got = {k: tuple(v.shape) for k, v in state_for_export(CoBEVMoE(TINY_STATIC), torch.float32).items()}
        self.assertEqual(got, official_keys(TINY_STATIC))
        self.assertEqual(got["fusion_module.se.1.weight"], (42, 128, 1, 1))
        self.assertEqual(got["comoe.mlplist.0.fc1.weight"], (64, 128))

    def test_the_batchnorm_counter_exists_but_is_not_exported(self):
        self.assertIn("fusion_module.bn.num_batches_tracked", CoBEVMoE(TINY).state_dict())
        self.assertNotIn("fusion_module.bn.num_batches_tracked", state_for_export(CoBEVMoE(TINY), torch.float32))

    def test_plain_cobevt_dynamic_model_has_the_official_unused_static_head(self):
        got = {k: tuple(v.shape) for k, v in state_for_export(CoBEVMoE(COBEVT), torch.float32).items()}
        self.assertEqual(got, official_keys(COBEVT))
        self.assertEqual(got["seg_head.static_head.weight"], (2, 32, 3, 3))

    def test_relative_position_index_follows_the_reference_formula(self):
        idx = CoBEVMoE(FULL).fusion_net.layers[0].window_attention.fn.relative_position_index
        ws, l = 8, 5
        i, j = 3 * 64 + 2 * 8 + 7, 1 * 64 + 5 * 8 + 0
        want = (3 - 1 + l - 1) * 15 * 15 + (2 - 5 + ws - 1) * 15 + (7 - 0 + ws - 1)
        self.assertEqual(int(idx[i, j]), want)

    def test_pool_sizes_of_the_configs(self):
        self.assertEqual(comoe.pooled_shape(FULL["comoe"], 128, 32, 32), (16, 4, 4))
        self.assertEqual(comoe.pooled_shape(TINY["comoe"], 32, 16, 16), (4, 2, 2))
        self.assertEqual(comoe.flattened_pool_size(TINY_STATIC["comoe"], 32, 16, 16), 128)
        static8 = dict(FULL["comoe"], pool_type="static", pool_kernel_size=8)
        self.assertEqual(comoe.flattened_pool_size(static8, 128, 32, 32), 8192)


class Convert(unittest.TestCase):
    """A plain CoBEVT checkpoint."""

    def setUp(self):
        self.state = {k: v.clone() for k, v in seeded_model(COBEVT, 3).state_dict().items()}
        self.hypes = official_yaml(COBEVT)

    def test_a_complete_checkpoint_converts_and_lists_what_it_drops(self):
        self.state["encoder.resnet.conv1.weight"] = torch.zeros(64, 3, 7, 7)
        self.state["fax.bev_embedding.learned_features"] = torch.zeros(128, 32, 32)
        tensors, cfg, dropped = convert.convert(self.state, self.hypes, bev_only=True)
        self.assertEqual(set(tensors), set(official_keys(COBEVT)))
        self.assertEqual(cfg["bev_shape"], [32, 32])
        self.assertNotIn("comoe", cfg)
        self.assertNotIn("encoder", cfg)
        self.assertEqual(dropped, ["encoder.resnet.conv1.weight", "fax.bev_embedding.learned_features"])
        # without --bev-only the camera tensors are kept, and need the full encoder and fax config
        with self.assertRaisesRegex(convert.ConversionError, "model.args.fax lacks dim, middle, cross_view"):
            convert.convert(self.state, self.hypes)

    def test_end_to_end_through_files(self):
        with tempfile.TemporaryDirectory() as d:
            ckpt, hyp = write_checkpoint(d, self.state, self.hypes)
            out = os.path.join(d, "out.safetensors")
            rc, stdout, _ = run_main([ckpt, hyp, out])
            self.assertEqual(rc, 0)
            self.assertIn("CoBEVT", stdout)
            self.assertEqual(set(load_file(out)), set(official_keys(COBEVT)))
            self.assertEqual(read_config(out)["target"], "dynamic")
            del self.state["decoder.decoder.3.bias"]
            torch.save(self.state, ckpt)
            rc, _, stderr = run_main([ckpt, hyp, out + "2"])
            self.assertEqual(rc, 2)
            self.assertIn("missing tensor: decoder.decoder.3.bias", stderr)
            self.assertFalse(os.path.exists(out + "2"))

    def test_files_that_are_not_checkpoints_get_a_message_not_a_traceback(self):
        with tempfile.TemporaryDirectory() as d:
            ckpt, hyp = write_checkpoint(d, self.state, self.hypes)
            out = os.path.join(d, "out.safetensors")
            garbage = os.path.join(d, "garbage.pth")
            with open(garbage, "wb") as f:
                f.write(b"not a checkpoint")
            bare = os.path.join(d, "bare.pth")
            torch.save(torch.zeros(3), bare)
            bad_types = os.path.join(d, "bad.yaml")
            hypes = copy.deepcopy(self.hypes)
            hypes["model"]["args"]["max_cav"] = "3"
            with open(bad_types, "w") as f:
                yaml.safe_dump(hypes, f)
            for argv, want in [
                ([os.path.join(d, "missing.pth"), hyp, out], "not a readable PyTorch checkpoint"),
                ([garbage, hyp, out], "not a readable PyTorch checkpoint"),
                ([bare, hyp, out], "not a state_dict"),
                ([ckpt, os.path.join(d, "missing.yaml"), out], "not a readable YAML config"),
                ([ckpt, hyp, d], "must be a file in an existing folder"),
                ([ckpt, hyp, os.path.join(d, "no", "such", "out.safetensors")], "existing folder"),
                ([ckpt, bad_types, out], "model.args.max_cav must be an integer"),
            ]:
                rc, _, stderr = run_main(argv)
                self.assertEqual(rc, 2, (argv, stderr))
                self.assertIn(want, stderr)
                self.assertFalse(os.path.exists(out))
            self.assertEqual([f for f in os.listdir(d) if f.startswith(".convert-partial")], [])

    def test_values_the_engine_refuses_are_refused_here(self):
        state = dict(self.state)
        state["decoder.decoder.1.running_var"] = -torch.ones_like(state["decoder.decoder.1.running_var"])
        with self.assertRaisesRegex(convert.ConversionError, "negative variance"):
            convert.convert(state, self.hypes)
        state = dict(self.state)
        w = state["decoder.decoder.0.weight"].clone()
        w[0, 0, 0, 0] = float("nan")
        state["decoder.decoder.0.weight"] = w
        with self.assertRaisesRegex(convert.ConversionError, "NaN or infinite"):
            convert.convert(state, self.hypes)
        state = dict(self.state)
        w = state["decoder.decoder.0.weight"].clone()
        w[0, 0, 0, 0] = 1e5
        state["decoder.decoder.0.weight"] = w
        with self.assertRaisesRegex(convert.ConversionError, "beyond f16"):
            convert.convert(state, self.hypes, torch.float16)

    def test_a_missing_key_is_rejected_by_name(self):
        del self.state["fusion_net.layers.1.grid_ffd.fn.net.3.bias"]
        with self.assertRaisesRegex(convert.ConversionError, "missing tensor: fusion_net.layers.1.grid_ffd.fn.net.3.bias"):
            convert.convert(self.state, self.hypes)

    def test_an_unexpected_key_is_rejected_by_name(self):
        self.state["fusion_net.layers.0.window_attention.fn.extra"] = torch.zeros(3)
        with self.assertRaisesRegex(convert.ConversionError, "unexpected tensor: fusion_net.layers.0.window_attention.fn.extra"):
            convert.convert(self.state, self.hypes)

    def test_a_misshaped_tensor_is_rejected_by_name(self):
        self.state["seg_head.dynamic_head.weight"] = torch.zeros(3, 32, 3, 3)
        with self.assertRaisesRegex(convert.ConversionError, "seg_head.dynamic_head.weight has shape"):
            convert.convert(self.state, self.hypes)

    def test_comoe_tensors_need_a_comoe_config(self):
        self.state["comoe.moe.gate.weight"] = torch.zeros(5, 128)
        with self.assertRaisesRegex(convert.ConversionError, "comoe.* tensors but the config has no model.args.comoe"):
            convert.convert(self.state, self.hypes)

    def test_a_relative_position_index_is_verified_and_computed_when_absent(self):
        key = "fusion_net.layers.2.grid_attention.fn.relative_position_index"
        want = self.state[key].clone()
        del self.state[key]
        notes = []
        tensors, _, _ = convert.convert(self.state, self.hypes, notes=notes)
        self.assertTrue(torch.equal(tensors[key], want))
        self.assertTrue(any(key in n for n in notes))
        self.state[key] = want.flip(0)
        with self.assertRaisesRegex(convert.ConversionError, f"{key} differs"):
            convert.convert(self.state, self.hypes)


class ConvertCoBEVMoE(unittest.TestCase):
    """A checkpoint of the released CoBEVMoE (comoe.* and fusion_module.*), tiny sizes."""

    def setUp(self):
        self.model = seeded_model(TINY, 5)
        self.state = {k: v.clone() for k, v in self.model.state_dict().items()}
        self.hypes = official_yaml(TINY)

    def outputs(self, model, cfg=TINY):
        feats, poses = tiny_scene(cfg, 3, 1)
        with torch.no_grad():
            return model(feats.float(), poses=poses)

    def test_the_converted_file_gives_the_reference_identical_outputs(self):
        with tempfile.TemporaryDirectory() as d:
            ckpt, hyp = write_checkpoint(d, {"state_dict": {f"module.{k}": v for k, v in self.state.items()}}, self.hypes)
            out = os.path.join(d, "model.safetensors")
            rc, stdout, _ = run_main([ckpt, hyp, out])
            self.assertEqual(rc, 0)
            cfg = read_config(out)
            self.assertEqual(cfg, TINY)
            loaded = CoBEVMoE(cfg)
            missing, unexpected = loaded.load_state_dict(load_file(out), strict=False)
            self.assertEqual(unexpected, [])
            self.assertTrue(all(k.endswith("num_batches_tracked") for k in missing))
            want, got = self.outputs(self.model), self.outputs(loaded.eval())
            for k in ("f_c", "gate", "experts_all", "f_res", "se_weights", "fused", "dynamic_logits", "static_logits"):
                self.assertTrue(torch.equal(want[k], got[k]), k)
            self.assertIn("CoBEVMoE", stdout)

    def test_f16_storage_holds_the_rounded_weights(self):
        with tempfile.TemporaryDirectory() as d:
            ckpt, hyp = write_checkpoint(d, self.state, self.hypes)
            out = os.path.join(d, "model.safetensors")
            self.assertEqual(run_main([ckpt, hyp, out, "--f16"])[0], 0)
            tensors = load_file(out)
            self.assertEqual(tensors["comoe.kernel_generator.deconv.weight"].dtype, torch.float16)
            self.assertEqual(tensors["fusion_net.layers.0.grid_attention.fn.relative_position_index"].dtype, torch.int64)
            want = state_for_export(load_rounded(seeded_model(TINY, 5), torch.float16), torch.float16)
            self.assertEqual(set(tensors), set(want))
            for k in want:
                self.assertTrue(torch.equal(tensors[k], want[k]), k)

    def test_dropped_stages_are_listed_by_prefix_with_counts(self):
        with tempfile.TemporaryDirectory() as d:
            ckpt, hyp = write_checkpoint(d, self.state | camera_tensors(), self.hypes)
            rc, stdout, _ = run_main([ckpt, hyp, os.path.join(d, "m.safetensors"), "--bev-only"])
        self.assertEqual(rc, 0)
        self.assertIn("from BEV features", stdout)
        self.assertIn("dropped 3 tensors", stdout)
        self.assertIn("  encoder. (2)", stdout)
        self.assertIn("  fax. (1)", stdout)
        self.assertIn("num_batches_tracked", stdout)

    def test_missing_extra_and_misshapen_comoe_tensors_are_all_named(self):
        del self.state["comoe.mlplist.2.fc1.bias"]
        self.state["comoe.mlplist.3.fc1.weight"] = torch.zeros(64, 16)
        self.state["fusion_module.se.1.weight"] = torch.zeros(31, 128, 1, 1)
        with self.assertRaises(convert.ConversionError) as e:
            convert.convert(self.state, self.hypes)
        text = str(e.exception)
        self.assertIn("missing tensor: comoe.mlplist.2.fc1.bias", text)
        self.assertIn("unexpected tensor: comoe.mlplist.3.fc1.weight", text)
        self.assertIn("tensor fusion_module.se.1.weight has shape (31, 128, 1, 1), expected (32, 128, 1, 1)", text)

    def test_a_dmoe_checkpoint_is_refused(self):
        state = {k: v for k, v in self.state.items() if not k.startswith(("comoe.", "fusion_module."))}
        state["dmoe.gate.weight"] = torch.zeros(3, 32)
        hypes = official_yaml({k: v for k, v in TINY.items() if k not in ("comoe", "fusion_module")})
        with self.assertRaisesRegex(convert.ConversionError, "replaced by the released CoMoE"):
            convert.convert(state, hypes)
        with tempfile.TemporaryDirectory() as d:
            ckpt, hyp = write_checkpoint(d, state, hypes)
            rc, _, stderr = run_main([ckpt, hyp, os.path.join(d, "m.safetensors")])
            self.assertEqual(rc, 2)
            self.assertIn("no released checkpoint holds it", stderr)
            self.assertFalse(os.path.exists(os.path.join(d, "m.safetensors")))

    def test_a_comoe_config_needs_comoe_tensors(self):
        state = {k: v for k, v in self.state.items() if not k.startswith("comoe.")}
        with self.assertRaisesRegex(convert.ConversionError, "holds no comoe.\\* tensors"):
            convert.convert(state, self.hypes)

    def test_a_static_pool_whose_size_is_not_mlp_input_dim_is_refused_with_both_numbers(self):
        hypes = official_yaml(FULL)
        hypes["model"]["args"]["comoe"].update(pool_type="static", pool_kernel_size=8)
        state = {"comoe.moe.gate.weight": torch.zeros(5, 128), "fusion_module.conv.weight": torch.zeros(128, 768, 1, 1)}
        with self.assertRaises(convert.ConversionError) as e:
            convert.convert(state, hypes)
        self.assertRegex(str(e.exception), "128\\*8\\*8 = 8192 values per slot, but mlp_input_dim is 256")

    def test_a_kernel_size_the_engine_does_not_run_and_non_finite_options_are_refused(self):
        state = {"comoe.moe.gate.weight": torch.zeros(5, 128), "fusion_module.conv.weight": torch.zeros(128, 768, 1, 1)}
        for key, value, want in [("kernel_size", 5, "expert convolution is 3x3"),
                                 ("residual_weight", float("nan"), "residual_weight must be a finite f32"),
                                 ("mask_fill_value", float("-inf"), "mask_fill_value must be a finite f32")]:
            hypes = official_yaml(FULL)
            hypes["model"]["args"]["comoe"][key] = value
            with self.assertRaisesRegex(convert.ConversionError, want):
                convert.convert(state, hypes)

    def test_the_published_static_config_is_refused(self):
        hypes = official_yaml(FULL)
        hypes["model"]["args"]["comoe"] = yaml.safe_load(PUBLISHED_STATIC_COMOE)
        state = {"comoe.moe.gate.weight": torch.zeros(5, 128), "fusion_module.conv.weight": torch.zeros(128, 768, 1, 1)}
        with self.assertRaises(convert.ConversionError) as e:
            convert.convert(state, hypes)
        text = str(e.exception)
        self.assertIn("feature_dim 2048 differs from the slot maps' channels 128", text)
        self.assertIn("128*4*4 = 2048 values per slot, but mlp_input_dim is 256", text)

    def test_config_types_are_canonical_and_other_pool_types_pool_dynamically(self):
        self.hypes["model"]["args"]["comoe"].update(residual_weight=1, mask_fill_value="-1e9", pool_type="avg")
        notes = []
        _, cfg, _ = convert.convert(self.state, self.hypes, notes=notes)
        self.assertEqual(cfg["comoe"]["residual_weight"], 1.0)
        self.assertIsInstance(cfg["comoe"]["residual_weight"], float)
        self.assertEqual(cfg["comoe"]["mask_fill_value"], -1e9)
        self.assertEqual(cfg["comoe"]["pool_type"], "dynamic")
        self.assertTrue(any("'avg'" in n for n in notes))

    def test_official_hypes_round_trips_every_shipped_config(self):
        for cfg in (TINY, TINY_STATIC, FULL):
            hypes = yaml.safe_load(yaml.safe_dump(convert.official_hypes(cfg)))
            self.assertEqual(convert.config_from_yaml(hypes, True), cfg)


class ConvertCompression(unittest.TestCase):
    """A checkpoint with the NaiveCompressor (model.args.compression > 0, naive_compressor.*)."""

    def setUp(self):
        self.model = seeded_model(TINY_COMPRESS, 21)
        self.state = {k: v.clone() for k, v in self.model.state_dict().items()}
        self.hypes = official_yaml(TINY_COMPRESS)

    def test_keys_and_shapes_are_the_documented_list(self):
        got = {k: tuple(v.shape) for k, v in state_for_export(self.model, torch.float32).items()}
        self.assertEqual(got, official_keys(TINY_COMPRESS))

    def test_a_compression_checkpoint_converts_and_gives_the_reference_identical_outputs(self):
        with tempfile.TemporaryDirectory() as d:
            ckpt, hyp = write_checkpoint(d, self.state, self.hypes)
            out = os.path.join(d, "model.safetensors")
            rc, stdout, _ = run_main([ckpt, hyp, out])
            self.assertEqual(rc, 0)
            self.assertIn("naive_compressor. (18)", stdout)
            cfg = read_config(out)
            self.assertEqual(cfg, TINY_COMPRESS)
            loaded = CoBEVMoE(cfg)
            missing, unexpected = loaded.load_state_dict(load_file(out), strict=False)
            self.assertEqual(unexpected, [])
            self.assertTrue(all(k.endswith("num_batches_tracked") for k in missing))
        feats, poses = tiny_scene(TINY_COMPRESS, 2, 3)
        with torch.no_grad():
            want, got = self.model(feats.float(), poses=poses), loaded.eval()(feats.float(), poses=poses)
        for k in ("compressed", "restored", "warped", "f_c", "fused", "dynamic_logits", "static_logits"):
            self.assertTrue(torch.equal(want[k], got[k]), k)
        self.assertEqual(tuple(want["compressed"].shape), (2, 8, 16, 16))

    def test_a_ratio_that_does_not_divide_the_channels_or_is_no_integer_is_refused(self):
        for ratio, message in ((3, r"compression \(3\) must divide the map's channels \(fax_fusion.input_dim 32\)"),
                               (64, r"compression \(64\) must divide"),
                               ("4", "model.args.compression must be an integer, got '4'"),
                               (2.5, "model.args.compression must be an integer, got 2.5"),
                               (True, "model.args.compression must be an integer, got True")):
            self.hypes["model"]["args"]["compression"] = ratio
            with self.assertRaisesRegex(convert.ConversionError, message):
                convert.convert(self.state, self.hypes)

    def test_compressor_tensors_and_the_ratio_come_together(self):
        self.hypes["model"]["args"]["compression"] = 0
        with self.assertRaisesRegex(convert.ConversionError, "unexpected tensor: naive_compressor.encoder.0.weight"):
            convert.convert(self.state, self.hypes)
        self.hypes["model"]["args"]["compression"] = 4
        state = {k: v for k, v in self.state.items() if not k.startswith("naive_compressor.decoder.3.")}
        with self.assertRaisesRegex(convert.ConversionError, "missing tensor: naive_compressor.decoder.3.weight"):
            convert.convert(state, self.hypes)
        state = dict(self.state, **{"naive_compressor.encoder.0.weight": torch.zeros(16, 32, 3, 3)})
        with self.assertRaisesRegex(convert.ConversionError, r"naive_compressor.encoder.0.weight has shape \(16, 32, 3, 3\), expected \(8, 32, 3, 3\)"):
            convert.convert(state, self.hypes)

    def test_a_ratio_not_above_zero_builds_no_compressor_as_the_official_code(self):
        plain = {k: v for k, v in self.state.items() if not k.startswith("naive_compressor.")}
        self.hypes["model"]["args"]["compression"] = -1
        notes = []
        _, cfg, _ = convert.convert(plain, self.hypes, notes=notes)
        self.assertNotIn("compression", cfg)
        self.assertTrue(any("not above 0" in n for n in notes), notes)

    def test_the_compressor_by_hand_before_the_warp(self):
        """Conv, BN with eps 1e-3, ReLU; conv, BN, ReLU, conv, BN, ReLU; on each kept agent's map
        before it is padded into its slot and warped."""
        m = self.model.double()
        feats, poses = tiny_scene(TINY_COMPRESS, 2, 4)
        with torch.no_grad():
            out = m(feats, poses=poses)
            k = m.naive_compressor

            def cbr(x, conv, bn):
                y = F.conv2d(x, conv.weight, conv.bias, padding=1)
                y = (y - bn.running_mean[:, None, None]) / torch.sqrt(bn.running_var[:, None, None] + 1e-3)
                return torch.relu(y * bn.weight[:, None, None] + bn.bias[:, None, None])

            code = cbr(feats, k.encoder[0], k.encoder[1])
            restored = cbr(cbr(code, k.decoder[0], k.decoder[1]), k.decoder[3], k.decoder[4])
            slots = torch.zeros(3, *restored.shape[1:], dtype=restored.dtype)
            slots[:2] = restored
            t = out["transforms"]  # the slots' agent-to-ego matrices, identity when padded
            h, w = TINY_COMPRESS["bev_shape"]
            aff = torch.stack([geometry.sttf_affine(t[i], w, h, 3.125) for i in range(3)])
            warped = geometry.sttf_warp(slots, aff)
        self.assertEqual(out["kept"], [0, 1])
        torch.testing.assert_close(out["compressed"], code, rtol=0, atol=1e-12)
        torch.testing.assert_close(out["restored"], restored, rtol=0, atol=1e-12)
        torch.testing.assert_close(out["warped"], warped, rtol=0, atol=1e-12)
        self.assertEqual(float(out["warped"][2].abs().max()), 0.0, "the padded slot stays zero")
        self.assertEqual([b.eps for b in (k.encoder[1], k.decoder[1], k.decoder[4])], [1e-3] * 3)


def hand_pad(x, p, mode):
    """F.pad's four modes written out by index: x [C, H, W]."""
    c, h, w = x.shape
    if mode == "constant":
        out = torch.zeros(c, h + 2 * p, w + 2 * p, dtype=x.dtype)
        out[:, p:p + h, p:p + w] = x
        return out

    def index(i, n):
        if mode == "reflect":
            return -i if i < 0 else (2 * (n - 1) - i if i >= n else i)
        if mode == "replicate":
            return min(max(i, 0), n - 1)
        return i % n  # circular

    rows = [index(i, h) for i in range(-p, h + p)]
    cols = [index(j, w) for j in range(-p, w + p)]
    return x[:, rows][:, :, cols]


class Reference(unittest.TestCase):
    """The reference against literal computations written from docs/numerics.md section 6."""

    def run_model(self, cfg, seed, agents):
        model = seeded_model(cfg, seed).double()
        feats, poses = tiny_scene(cfg, agents, seed)
        with torch.no_grad():
            return model, model(feats, poses=poses)

    def hand_comoe(self, model, out):
        """Pooling, per-slot MLPs, the generated kernels and the gate by hand; returns
        (latents [L, latent], kernels [L, C, C, k, k], gate [L])."""
        cfg, sd = model.cfg["comoe"], model.state_dict()
        x = out["warped"]
        l, c, h, w = x.shape
        p = cfg["pool_kernel_size"]
        if cfg["pool_type"] == "static":  # H, W divisible by p here: equal bins
            z = x.reshape(l, c, p, h // p, p, w // p).mean(dim=(3, 5))
        else:  # kernel == stride here: disjoint cubes over (c, y, x)
            z = x.reshape(l, c // p, p, h // p, p, w // p, p).mean(dim=(2, 4, 6))
        z = z.reshape(l, -1)
        lat = []
        for k in range(l):
            pre = z[k] @ sd[f"comoe.mlplist.{k}.fc1.weight"].T + sd[f"comoe.mlplist.{k}.fc1.bias"]
            lat.append(pre.clamp(min=0) @ sd[f"comoe.mlplist.{k}.fc2.weight"].T + sd[f"comoe.mlplist.{k}.fc2.bias"])
        lat = torch.stack(lat)
        d = sd["comoe.kernel_generator.deconv.weight"]  # [latent, C*C, k, k]
        ks = cfg["kernel_size"]
        kernels = (lat @ d.reshape(d.shape[0], -1) + sd["comoe.kernel_generator.deconv.bias"].repeat_interleave(ks * ks))
        kernels = kernels.reshape(l, c, c, ks, ks)
        g = out["f_c"].mean(dim=(1, 2)) @ sd["comoe.moe.gate.weight"].T + sd["comoe.moe.gate.bias"]
        m = out["cav_mask"]
        logits = [g[k] if m[k] == 1 else torch.tensor(cfg["mask_fill_value"], dtype=g.dtype) for k in range(l)]
        e = torch.exp(torch.stack(logits) - max(logits))
        return lat, kernels, e / e.sum()

    def test_latents_kernels_and_gate_by_hand(self):
        for cfg, seed, agents in ((TINY, 1, 2), (TINY_STATIC, 12, 2)):
            model, out = self.run_model(cfg, seed, agents)
            lat, kernels, gate = self.hand_comoe(model, out)
            self.assertTrue(torch.allclose(out["latents"], lat, atol=1e-12, rtol=0))
            self.assertTrue(torch.allclose(out["gate"], gate, atol=1e-12, rtol=0))
            self.assertTrue(torch.allclose(model.comoe.kernel_generator(lat), kernels, atol=1e-12, rtol=0))
            p = cfg["comoe"]["kernel_size"] // 2
            padded = hand_pad(out["f_c"], p, cfg["comoe"]["padding_mode"])
            experts = torch.stack([F.conv2d(padded[None], w)[0] for w in kernels])
            self.assertTrue(torch.allclose(out["experts_all"], experts, atol=1e-12, rtol=0))
            self.assertTrue(torch.equal(out["experts"], out["experts_all"][:agents]))

    def test_a_padded_slot_weighs_exactly_zero_with_the_published_fill_and_not_with_minus_two(self):
        _, out = self.run_model(TINY, 1, 2)
        self.assertEqual(float(out["gate"][2]), 0.0)
        self.assertEqual(float(out["gate"].float()[2]), 0.0)
        _, out = self.run_model(TINY_STATIC, 12, 2)
        self.assertGreater(float(out["gate"][2]), 1e-3)
        self.assertAlmostEqual(float(out["gate"].sum()), 1.0, places=12)

    def test_moe_is_the_conv_with_the_gate_mixed_kernel(self):
        # docs/numerics.md section 6: the experts share pad(F_c), so F_moe = conv(pad(F_c), sum a_k W_k),
        # and sum a_k W_k = reshape((sum a_k h_k) D + b) since the a_k sum to 1.
        for cfg, seed, agents in ((TINY, 1, 3), (TINY, 2, 2), (TINY_STATIC, 12, 2)):
            model, out = self.run_model(cfg, seed, agents)
            a, h = out["gate"], out["latents"]
            sd = model.state_dict()
            d = sd["comoe.kernel_generator.deconv.weight"]
            c, ks = cfg["fax_fusion"]["input_dim"], cfg["comoe"]["kernel_size"]
            mixed = ((a @ h) @ d.reshape(d.shape[0], -1) + sd["comoe.kernel_generator.deconv.bias"].repeat_interleave(ks * ks))
            mixed = mixed.reshape(c, c, ks, ks)
            padded = hand_pad(out["f_c"], ks // 2, cfg["comoe"]["padding_mode"])
            f_moe = F.conv2d(padded[None], mixed)[0]
            self.assertTrue(torch.allclose(out["f_moe"], f_moe, atol=1e-10, rtol=0))
            if cfg["comoe"]["use_residual"]:
                want = out["f_c"] + cfg["comoe"]["residual_weight"] * f_moe
            else:
                want = f_moe
            self.assertTrue(torch.allclose(out["f_res"], want, atol=1e-10, rtol=0))

    def test_every_padding_mode_matches_the_hand_padding(self):
        x = torch.rand(2, 5, 6, dtype=torch.float64)
        for mode in comoe.PADDING_MODES:
            m = comoe.CoMoE(dict(TINY["comoe"], padding_mode=mode), 3).double()
            self.assertTrue(torch.equal(m.padded(x)[0], hand_pad(x, 1, mode)), mode)
        self.assertTrue(torch.equal(hand_pad(x, 1, "reflect")[:, 1:-1, 0], x[:, :, 1]))

    def test_fusion_module_by_hand(self):
        for cfg, seed, agents in ((TINY, 1, 2), (TINY_STATIC, 12, 3)):
            model, out = self.run_model(cfg, seed, agents)
            sd = model.state_dict()
            maps = torch.cat([out["warped"], out["f_res"][None]])  # slots, then F_res
            n, c, h, w = maps.shape
            s = maps.mean(dim=(2, 3)).reshape(-1)
            hidden = (sd["fusion_module.se.1.weight"][:, :, 0, 0] @ s + sd["fusion_module.se.1.bias"]).clamp(min=0)
            v = torch.sigmoid(sd["fusion_module.se.3.weight"][:, :, 0, 0] @ hidden + sd["fusion_module.se.3.bias"])
            self.assertTrue(torch.allclose(out["se_weights"], v, atol=1e-12, rtol=0))
            scaled = (maps * v[:, None, None, None]).reshape(n * c, h * w)
            y = sd["fusion_module.conv.weight"][:, :, 0, 0] @ scaled + sd["fusion_module.conv.bias"][:, None]
            bn = lambda t: sd[f"fusion_module.bn.{t}"][:, None]
            y = (y - bn("running_mean")) / torch.sqrt(bn("running_var") + 1e-5) * bn("weight") + bn("bias")
            fused = y.clamp(min=0).reshape(-1, h, w)
            self.assertTrue(torch.allclose(out["fused"], fused, atol=1e-12, rtol=0))

    def test_deml_on_a_hand_made_two_expert_example(self):
        # D = 2 values. E_0 = [1, 0], E_1 = [0, 0], F_c = [0, 0]: d_pos = (0.5, 0), d_neg = (0.5, 0.5),
        # hinges max(0, 0.5 - 0.5 + 0.5) = 0.5 and max(0, 0 - 0.5 + 0.5) = 0.
        e = torch.tensor([[[[1.0, 0.0]]], [[[0.0, 0.0]]]], dtype=torch.float64)
        f_c = torch.zeros(1, 1, 2, dtype=torch.float64)
        got = comoe.deml(e, f_c, torch.tensor([1.0, 1.0], dtype=torch.float64))
        self.assertAlmostEqual(float(got), (0.5 + 0.0 + 0.5 + 0.0) / (2 + 1e-6), places=14)
        # Slot 1 padded: only slot 0 counts, but slot 1 is still its hard negative.
        got = comoe.deml(e, f_c, torch.tensor([1.0, 0.0], dtype=torch.float64))
        self.assertAlmostEqual(float(got), (0.5 + 0.5) / (1 + 1e-6), places=14)
        # A third, padded expert nearer E_0 than E_1 is becomes its hard negative: E_2 = [1, 0.2],
        # d(0, 2) = 0.02; slot 0's hinge 0.5 - 0.02 + 0.5 = 0.98; slot 1's d_neg stays 0.5.
        e3 = torch.cat([e, torch.tensor([[[[1.0, 0.2]]]], dtype=torch.float64)])
        got = comoe.deml(e3, f_c, torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64))
        self.assertAlmostEqual(float(got), (0.5 + 0.0 + 0.98 + 0.0) / (2 + 1e-6), places=12)

    def test_deml_of_the_model_follows_the_formula(self):
        _, out = self.run_model(TINY, 1, 2)
        e, f_c, m = out["experts_all"], out["f_c"], out["cav_mask"]
        dim = f_c.numel()
        d_pos = [float(((e[k] - f_c) ** 2).sum()) / dim for k in range(3)]
        d_neg = [min(float(((e[k] - e[j]) ** 2).sum()) / dim for j in range(3) if j != k) for k in range(3)]
        want = sum(d_pos[k] + max(0.0, d_pos[k] - d_neg[k] + 0.5) for k in range(2)) / (2 + 1e-6)
        self.assertAlmostEqual(float(out["deml"]), want, places=10)

    def test_pcd_by_hand(self):
        e = torch.zeros(3, 2, 2, 2, dtype=torch.float64)
        e[0, 0], e[1, 1], e[2, 0], e[2, 1] = 1.0, 1.0, 1.0, 1.0  # mean vectors (1,0), (0,1), (1,1)
        cos = [0.0, 1 / math.sqrt(2), 1 / math.sqrt(2)]
        self.assertAlmostEqual(float(comoe.pcd(e)), 1 - sum(cos) / 3, places=14)
        self.assertEqual(float(comoe.pcd(e[:1])), 0.0)
        self.assertAlmostEqual(float(comoe.pcd(torch.stack([e[0], 2 * e[0]]))), 0.0, places=14)
        _, out = self.run_model(TINY, 1, 1)
        self.assertEqual(float(out["pcd"]), 0.0)

    def test_without_comoe_the_decoder_reads_f_c(self):
        cfg = {k: v for k, v in TINY.items() if k not in ("comoe", "fusion_module")}
        model, out = self.run_model(cfg, 1, 2)
        self.assertIsNone(model.comoe)
        self.assertTrue(torch.equal(out["fused"], out["f_c"]))
        self.assertNotIn("gate", out)


class Geometry(unittest.TestCase):
    def test_identity_transform_leaves_the_map_unchanged(self):
        x = torch.rand(1, 4, 16, 16, dtype=torch.float64)
        a = geometry.sttf_affine(torch.eye(4, dtype=torch.float64), 16, 16, 3.125)
        self.assertTrue(torch.allclose(geometry.sttf_warp(x, a[None]), x))

    def test_agents_beyond_range_and_beyond_slots_are_dropped(self):
        t = torch.eye(4, dtype=torch.float64).repeat(4, 1, 1)
        t[1, 0, 3], t[2, 0, 3], t[3, 1, 3] = 200.0, 10.0, 5.0
        kept, dropped = geometry.select_agents(t, 70.0, 2)
        self.assertEqual(kept, [0, 3])
        self.assertEqual(dropped, [(1, "out_of_range"), (2, "too_many_agents")])


if __name__ == "__main__":
    unittest.main()
