"""Tests of the Python side: exported names and shapes against REFERENCE.md, the converter's
strictness, and the reference's own invariants. Run: tools/.venv/bin/python -m unittest discover tools
"""
import copy
import os
import sys
import tempfile
import unittest

import torch
import yaml

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import convert  # noqa: E402
from reference import geometry  # noqa: E402
from reference.config import FULL  # noqa: E402
from reference.model import CoBEVMoE  # noqa: E402
from reference.weights import seeded_model, state_for_export  # noqa: E402


def official_keys(cfg):
    """The tensor list of REFERENCE.md sections 4-6, written out from the text, with shapes."""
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
    if cfg.get("dmoe"):
        lat = cfg["dmoe"]["latent_dim"]
        keys.update({"dmoe.kernel_generator.mlp.0.weight": (lat, c), "dmoe.kernel_generator.mlp.0.bias": (lat,),
                     "dmoe.kernel_generator.mlp.2.weight": (lat, lat), "dmoe.kernel_generator.mlp.2.bias": (lat,),
                     "dmoe.kernel_generator.deconv.weight": (lat, c * c, 3, 3),
                     "dmoe.kernel_generator.deconv.bias": (c * c,),
                     "dmoe.gate.weight": (cfg["max_cav"], c), "dmoe.gate.bias": (cfg["max_cav"],)})
        if cfg["dmoe"]["channel_attention"]:
            r = max(c // 16, 1)
            keys.update({"dmoe.channel_attention.fc.0.weight": (r, c), "dmoe.channel_attention.fc.0.bias": (r,),
                         "dmoe.channel_attention.fc.2.weight": (c, r), "dmoe.channel_attention.fc.2.bias": (c,)})
        if cfg["dmoe"]["norm"]:
            for p in ("weight", "bias", "running_mean", "running_var"):
                keys[f"dmoe.norm.{p}"] = (c,)
    return keys


def official_yaml(cfg):
    args = {k: copy.deepcopy(cfg[k]) for k in ("max_cav", "fax_fusion", "sttf", "decoder", "seg_head_dim", "target", "output_class")}
    args["fax"] = {"bev_embedding": {"bev_height": cfg["bev_shape"][0] * 8, "bev_width": cfg["bev_shape"][1] * 8}}
    return {"model": {"core_method": "corpbevt", "args": args}}


COBEVT = {k: v for k, v in FULL.items() if k not in ("dmoe", "output_class_static")} | {"target": "dynamic"}


class ExportedNames(unittest.TestCase):
    def test_full_model_keys_and_shapes_equal_the_reference_list(self):
        got = {k: tuple(v.shape) for k, v in state_for_export(CoBEVMoE(FULL), torch.float32).items()}
        self.assertEqual(got, official_keys(FULL))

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


class Convert(unittest.TestCase):
    def setUp(self):
        self.state = {k: v.clone() for k, v in seeded_model(COBEVT, 3).state_dict().items()}
        self.state["encoder.resnet.conv1.weight"] = torch.zeros(64, 3, 7, 7)
        self.state["fax.bev_embedding.learned_features"] = torch.zeros(128, 32, 32)
        self.hypes = official_yaml(COBEVT)

    def test_a_complete_checkpoint_converts_and_lists_what_it_drops(self):
        tensors, cfg, dropped = convert.convert(self.state, self.hypes)
        self.assertEqual(set(tensors), set(official_keys(COBEVT)))
        self.assertEqual(cfg["bev_shape"], [32, 32])
        self.assertIn("encoder.resnet.conv1.weight", dropped)
        self.assertIn("fax.bev_embedding.learned_features", dropped)

    def test_end_to_end_through_files(self):
        with tempfile.TemporaryDirectory() as d:
            ckpt, hyp, out = (os.path.join(d, n) for n in ("net.pth", "config.yaml", "out.safetensors"))
            torch.save(self.state, ckpt)
            with open(hyp, "w") as f:
                yaml.safe_dump(self.hypes, f)
            self.assertEqual(convert.main([ckpt, hyp, out]), 0)
            self.assertTrue(os.path.getsize(out) > 0)
            del self.state["decoder.decoder.3.bias"]
            torch.save(self.state, ckpt)
            self.assertEqual(convert.main([ckpt, hyp, out + "2"]), 2)
            self.assertFalse(os.path.exists(out + "2"))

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
