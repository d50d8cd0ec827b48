"""Convert an official CoBEVT checkpoint to our safetensors weights.

  tools/.venv/bin/python tools/convert.py CHECKPOINT.pth CONFIG.yaml OUT.safetensors

CHECKPOINT is the raw state_dict the official trainer saves (net_epoch*.pth), CONFIG the
config.yaml of its log folder. Key checking is strict where the official loader is not: every
tensor of the stages this runtime runs (fusion_net, dmoe, decoder, seg_head) must be present
with its exact shape, and no unknown tensor may appear under those prefixes. Tensors of the
stages we do not run (the camera encoder, fax, compression) are dropped and listed.
"""
import argparse
import json
import os
import sys

import torch
import yaml

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from reference.model import CoBEVMoE  # noqa: E402
from reference.weights import state_for_export  # noqa: E402
from scene import write_safetensors  # noqa: E402

RUN_PREFIXES = ("fusion_net.", "dmoe.", "decoder.", "seg_head.")


class ConversionError(Exception):
    pass


def config_from_yaml(hypes, has_dmoe):
    args = hypes["model"]["args"]
    sttf = args["sttf"]
    bev = args.get("fax", {}).get("bev_embedding", {})
    height = bev.get("bev_height", 256) // sttf["downsample_rate"]
    width = bev.get("bev_width", 256) // sttf["downsample_rate"]
    cfg = {
        "max_cav": args["max_cav"],
        "bev_shape": [height, width],
        "com_range": float(hypes.get("comm_range", 70.0)),
        "fax_fusion": dict(args["fax_fusion"]),
        "sttf": dict(sttf),
        "decoder": dict(args["decoder"]),
        "seg_head_dim": args["seg_head_dim"],
        "target": args["target"],
        "output_class": args["output_class"],
    }
    if has_dmoe:
        cfg["dmoe"] = dict(args["dmoe"])
    return cfg


def convert(state, hypes):
    """Returns (tensors to write, config, dropped key names). Raises ConversionError."""
    if "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    state = {k[len("module."):] if k.startswith("module.") else k: v for k, v in state.items()}
    has_dmoe = any(k.startswith("dmoe.") for k in state)
    if has_dmoe and "dmoe" not in hypes["model"]["args"]:
        raise ConversionError("the checkpoint holds dmoe.* tensors but the config has no model.args.dmoe")
    cfg = config_from_yaml(hypes, has_dmoe)
    expected = state_for_export(CoBEVMoE(cfg), torch.float32)
    missing = sorted(k for k in expected if k not in state)
    unexpected = sorted(k for k in state if k.startswith(RUN_PREFIXES) and k not in expected
                        and not k.endswith("num_batches_tracked"))
    if missing or unexpected:
        lines = [f"missing tensor: {k}" for k in missing] + [f"unexpected tensor: {k}" for k in unexpected]
        raise ConversionError("; ".join(lines))
    out = {}
    for k, ref in expected.items():
        v = state[k]
        if tuple(v.shape) != tuple(ref.shape):
            raise ConversionError(f"tensor {k} has shape {tuple(v.shape)}, expected {tuple(ref.shape)}")
        out[k] = v.detach().to(torch.float32) if v.is_floating_point() else v.detach().to(torch.int64)
    dropped = sorted(k for k in state if k not in expected)
    return out, cfg, dropped


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("config")
    p.add_argument("out")
    a = p.parse_args(argv)
    state = torch.load(a.checkpoint, map_location="cpu", weights_only=True)
    with open(a.config) as f:
        hypes = yaml.safe_load(f)
    try:
        tensors, cfg, dropped = convert(state, hypes)
    except ConversionError as e:
        print(f"convert: {e}", file=sys.stderr)
        return 2
    write_safetensors(a.out, tensors, {"config": json.dumps(cfg, sort_keys=True)})
    print(f"wrote {len(tensors)} tensors to {a.out}")
    if dropped:
        print(f"dropped {len(dropped)} tensors of stages this runtime does not run:")
        for k in dropped:
            print(f"  {k}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
