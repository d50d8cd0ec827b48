"""Convert an official CoBEVMoE or CoBEVT checkpoint to our safetensors weights.

  tools/.venv/bin/python tools/convert.py CHECKPOINT.pth CONFIG.yaml OUT.safetensors [--f16]

CHECKPOINT is the state_dict the official trainer saves (net_epoch*.pth; a `module.` prefix and a
{'state_dict': ...} wrapper are accepted), CONFIG the config.yaml of its log folder. A checkpoint
with `comoe.*` and `fusion_module.*` tensors (and model.args.comoe, model.args.fusion_module in
its config) is CoBEVMoE as its authors released it; one without is plain CoBEVT.

Key checking is strict where the official loader is not: every tensor of the stages this runtime
runs (fusion_net, comoe, fusion_module, decoder, seg_head) must be present with its exact shape,
and no unknown tensor may appear under those prefixes; every problem is named, exit status 2,
nothing written. Tensors of the stages it does not run (the camera encoder, fax, anything else)
are dropped and listed by prefix with their counts. Floats are stored as f32, or f16 with --f16.
"""
import argparse
import json
import math
import os
import sys
from collections import Counter

import torch
import yaml

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from reference.comoe import PADDING_MODES, flattened_pool_size, pooled_shape  # noqa: E402
from reference.model import CoBEVMoE  # noqa: E402
from reference.swap_fusion import relative_position_index  # noqa: E402
from reference.weights import state_for_export  # noqa: E402
from scene import write_safetensors  # noqa: E402

RUN_PREFIXES = ("fusion_net.", "comoe.", "fusion_module.", "decoder.", "seg_head.")

COMOE_INTS = ("feature_dim", "mlp_input_dim", "mlp_hidden_dim", "latent_dim", "kernel_size",
              "pool_kernel_size", "pool_stride")
COMOE_FLOATS = ("mask_fill_value", "residual_weight")
COMOE_KEYS = COMOE_INTS + COMOE_FLOATS + ("pool_type", "padding_mode", "use_residual")
FUSION_MODULE_KEYS = ("in_channels", "out_channels", "attention_reduction")


class ConversionError(Exception):
    def __init__(self, problems):
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        super().__init__("\n  ".join(self.problems))


def _int(section, key, value, problems):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or int(value) != value:
        where = f"{section}.{key}" if section else key
        problems.append(f"model.args.{where} must be an integer, got {value!r}")
        return value
    return int(value)


def _float(section, key, value, problems):
    try:
        if isinstance(value, bool):
            raise ValueError
        return float(value)
    except (TypeError, ValueError):
        problems.append(f"model.args.{section}.{key} must be a number, got {value!r}")
        return value


def has_keys(section, raw, keys, problems, notes):
    """Whether model.args.<section> holds every key the released model reads (a problem names
    the missing ones); keys it does not read are noted and ignored."""
    missing = [k for k in keys if k not in raw]
    if missing:
        problems.append(f"model.args.{section} lacks " + ", ".join(missing))
        return False
    extra = sorted(k for k in raw if k not in keys)
    if extra:
        notes.append(f"model.args.{section}: ignored keys the released model does not read: " + ", ".join(extra))
    return True


def comoe_section(raw, problems, notes):
    """The 12 official arguments, with canonical types."""
    if not has_keys("comoe", raw, COMOE_KEYS, problems, notes):
        return None
    out = {k: _int("comoe", k, raw[k], problems) for k in COMOE_INTS}
    out.update({k: _float("comoe", k, raw[k], problems) for k in COMOE_FLOATS})
    out["pool_type"] = raw["pool_type"]
    if out["pool_type"] != "static":
        if out["pool_type"] != "dynamic":
            # The released code pools with avg_pool3d for every pool_type but 'static'.
            notes.append(f"model.args.comoe.pool_type {out['pool_type']!r} pools as 'dynamic' in the released code; written as 'dynamic'")
        out["pool_type"] = "dynamic"
    out["padding_mode"] = raw["padding_mode"]
    if isinstance(raw["use_residual"], bool) or raw["use_residual"] in (0, 1):
        out["use_residual"] = bool(raw["use_residual"])
    else:
        problems.append(f"model.args.comoe.use_residual must be true or false, got {raw['use_residual']!r}")
    return out


def fusion_module_section(raw, problems, notes):
    if not has_keys("fusion_module", raw, FUSION_MODULE_KEYS, problems, notes):
        return None
    return {k: _int("fusion_module", k, raw[k], problems) for k in FUSION_MODULE_KEYS}


def check_comoe(cfg, problems):
    """What the released model needs of its comoe and fusion_module arguments to run at all."""
    c = cfg["fax_fusion"]["input_dim"]
    h, w = cfg["bev_shape"]
    slots = cfg["max_cav"]
    m, fm = cfg["comoe"], cfg["fusion_module"]
    if m["feature_dim"] != c:
        problems.append(f"model.args.comoe.feature_dim {m['feature_dim']} differs from the slot maps' "
                        f"channels {c} (fax_fusion.input_dim)")
    k = m["kernel_size"]
    if k < 1 or k % 2 == 0:
        problems.append(f"model.args.comoe.kernel_size must be odd, got {k}")
    elif k != 3:
        problems.append(f"model.args.comoe.kernel_size {k}: the engine's expert convolution is 3x3 "
                        "(the published value); it refuses other sizes, so this file would not run")
    for key in COMOE_FLOATS:
        v = m[key]
        if not isinstance(v, float) or not math.isfinite(v) or abs(v) > 3.4e38:
            problems.append(f"model.args.comoe.{key} must be a finite f32, got {v!r}")
    if m["padding_mode"] not in PADDING_MODES:
        problems.append(f"model.args.comoe.padding_mode {m['padding_mode']!r} is not one of {', '.join(PADDING_MODES)}")
    elif m["padding_mode"] == "reflect" and k // 2 >= min(h, w):
        problems.append(f"reflect padding of {k // 2} cells needs maps larger than {h} x {w}")
    p = m["pool_kernel_size"]
    shape = pooled_shape(m, c, h, w)
    if m["pool_type"] == "static":
        how = f"static pooling to {p} x {p} gives {c}*{p}*{p}"
    else:
        how = f"dynamic pooling (kernel {p}, stride {m['pool_stride']}) of [{c}, {h}, {w}] gives"
        if shape is not None:
            how += f" [{shape[0]}, {shape[1]}, {shape[2]}]"
    if shape is None:
        problems.append(f"model.args.comoe: the pooling window (kernel {p}, stride {m['pool_stride']}) "
                        f"does not fit [{c}, {h}, {w}] slot maps")
    elif flattened_pool_size(m, c, h, w) != m["mlp_input_dim"]:
        problems.append(f"model.args.comoe: {how} = {flattened_pool_size(m, c, h, w)} values per slot, "
                        f"but mlp_input_dim is {m['mlp_input_dim']}: the released model cannot run this config")
    if fm["in_channels"] != c:
        problems.append(f"model.args.fusion_module.in_channels {fm['in_channels']} differs from the slot "
                        f"maps' channels {c}")
    if fm["out_channels"] != cfg["decoder"]["input_dim"]:
        problems.append(f"model.args.fusion_module.out_channels {fm['out_channels']} differs from "
                        f"decoder.input_dim {cfg['decoder']['input_dim']}")
    r = fm["attention_reduction"]
    if r < 1 or (slots + 1) * fm["in_channels"] // r < 1:
        problems.append(f"model.args.fusion_module.attention_reduction {r} leaves no squeeze-excitation channel")


def config_from_yaml(hypes, with_comoe, notes=None):
    """Our config (docs/numerics.md section 9) from the official config.yaml; raises ConversionError."""
    notes = [] if notes is None else notes
    args = hypes["model"]["args"]
    required = ("max_cav", "fax_fusion", "sttf", "decoder", "seg_head_dim", "target", "output_class")
    problems = [f"the config has no model.args.{k}" for k in required if k not in args]
    if problems:
        raise ConversionError(problems)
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
    if "output_class_static" in args:  # ours: a "both" model with its own static class count
        cfg["output_class_static"] = args["output_class_static"]
    # Counts must be counts: a string such as "3" is refused here, not by the engine later.
    for key in ("max_cav", "seg_head_dim", "output_class", "output_class_static"):
        if key in cfg:
            cfg[key] = _int("", key, cfg[key], problems)
    for key in ("input_dim", "mlp_dim", "agent_size", "window_size", "dim_head", "depth"):
        if key in cfg["fax_fusion"]:
            cfg["fax_fusion"][key] = _int("fax_fusion", key, cfg["fax_fusion"][key], problems)
    for key in ("input_dim", "num_layer"):
        if key in cfg["decoder"]:
            cfg["decoder"][key] = _int("decoder", key, cfg["decoder"][key], problems)
    if cfg["target"] not in ("dynamic", "static", "both"):
        problems.append(f"model.args.target {cfg['target']!r} is not dynamic, static or both")
    if with_comoe:
        cfg["comoe"] = comoe_section(args["comoe"], problems, notes)
        cfg["fusion_module"] = fusion_module_section(args["fusion_module"], problems, notes)
        if not problems:
            check_comoe(cfg, problems)
    if problems:
        raise ConversionError(problems)
    return cfg


def convert(state, hypes, dtype=torch.float32, notes=None):
    """Returns (tensors to write, config, dropped key names). Raises ConversionError."""
    notes = [] if notes is None else notes
    if "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    state = {k[len("module."):] if k.startswith("module.") else k: v for k, v in state.items()}
    if not isinstance(hypes, dict) or not isinstance(hypes.get("model"), dict) or \
            not isinstance(hypes["model"].get("args"), dict):
        raise ConversionError("the config has no model.args section (is it the log folder's config.yaml?)")
    args = hypes["model"]["args"]
    dmoe = sorted(k for k in state if k.startswith("dmoe."))
    if dmoe or "dmoe" in args:
        raise ConversionError(
            f"the checkpoint holds {len(dmoe)} dmoe.* tensors{' and the config a model.args.dmoe' if 'dmoe' in args else ''}: "
            "that variant (our earlier reading of the paper) was replaced by the released CoMoE and "
            "FusionModule (comoe.*, fusion_module.*), and no released checkpoint holds it")
    compression = args.get("compression") or 0
    if compression > 0:
        raise ConversionError(
            f"model.args.compression is {compression}: the model compresses each agent's map with its "
            "NaiveCompressor (naive_compressor.*) before the fusion; this runtime does not run it, and "
            "dropping it would change the outputs")
    problems = []
    for section in ("comoe", "fusion_module"):
        has_tensors = any(k.startswith(section + ".") for k in state)
        has_config = bool(args.get(section))
        if has_tensors and not has_config:
            problems.append(f"the checkpoint holds {section}.* tensors but the config has no model.args.{section}")
        if has_config and not has_tensors:
            problems.append(f"the config has model.args.{section} but the checkpoint holds no {section}.* tensors")
    if problems:
        raise ConversionError(problems)
    cfg = config_from_yaml(hypes, bool(args.get("comoe")), notes)
    expected = state_for_export(CoBEVMoE(cfg), torch.float32)
    bn_counters = {k[:-len("running_mean")] + "num_batches_tracked" for k in expected if k.endswith(".running_mean")}
    index_keys = {k for k in expected if k.endswith(".relative_position_index")}
    missing = sorted(k for k in expected if k not in state and k not in index_keys)
    unexpected = sorted(k for k in state if k.startswith(RUN_PREFIXES) and k not in expected and k not in bn_counters)
    problems = [f"missing tensor: {k}" for k in missing] + [f"unexpected tensor: {k}" for k in unexpected]
    out = {}
    for k, ref in expected.items():
        if k not in state:
            if k in index_keys:  # a buffer we compute; docs/numerics.md section 4
                out[k] = ref
                notes.append(f"{k} not in the checkpoint: computed")
            continue
        v = state[k]
        if tuple(v.shape) != tuple(ref.shape):
            problems.append(f"tensor {k} has shape {tuple(v.shape)}, expected {tuple(ref.shape)}")
        elif v.is_floating_point() != ref.is_floating_point():
            problems.append(f"tensor {k} has dtype {v.dtype}, expected {'a float' if ref.is_floating_point() else 'an integer'} type")
        elif k in index_keys and not torch.equal(v.to(torch.int64), ref):
            problems.append(f"tensor {k} differs from the index docs/numerics.md section 4 defines")
        else:
            out[k] = v.detach().to(dtype) if v.is_floating_point() else v.detach().to(torch.int64)
            problems += value_problems(k, v, out[k])
    if problems:
        raise ConversionError(problems)
    counters = sorted(k for k in state if k in bn_counters)
    if counters:
        notes.append(f"ignored {len(counters)} BatchNorm num_batches_tracked counters (training bookkeeping)")
    dropped = sorted(k for k in state if not k.startswith(RUN_PREFIXES))
    return {k: v.contiguous() for k, v in out.items()}, cfg, dropped


def value_problems(name, original, stored):
    """What the engine would refuse in a tensor's values: NaN or infinity (also from an f16
    overflow), a negative BatchNorm variance."""
    if not original.is_floating_point():
        return []
    problems = []
    if not torch.isfinite(original).all():
        problems.append(f"tensor {name} holds NaN or infinite values")
    elif not torch.isfinite(stored).all():
        problems.append(f"tensor {name} holds values beyond f16 (largest |x| "
                        f"{original.abs().max().item():.3g}): convert without --f16")
    if name.endswith("running_var") and (original < 0).any():
        problems.append(f"tensor {name} holds a negative variance ({original.min().item():.3g})")
    return problems


def by_prefix(keys):
    """[(first name component + '.', count)] in name order."""
    return sorted(Counter(k.split(".", 1)[0] + "." for k in keys).items())


def official_hypes(cfg):
    """The config.yaml layout of the official trainer (model.args.*) for one of our configs: the
    inverse of config_from_yaml, for the shipped model and the tests."""
    args = {k: json.loads(json.dumps(cfg[k])) for k in ("max_cav", "fax_fusion", "sttf", "decoder",
                                                         "seg_head_dim", "target", "output_class")}
    if "output_class_static" in cfg:
        args["output_class_static"] = cfg["output_class_static"]
    args["compression"] = 0
    args["encoder"] = {"num_layers": 34, "pretrained": True, "image_width": 512, "image_height": 512, "id_pick": [1, 2, 3]}
    rate = cfg["sttf"]["downsample_rate"]
    args["fax"] = {"dim": [cfg["fax_fusion"]["input_dim"]] * 3, "middle": [2, 2, 2],
                   "bev_embedding": {"sigma": 1.0, "bev_height": cfg["bev_shape"][0] * rate,
                                     "bev_width": cfg["bev_shape"][1] * rate, "h_meters": 100,
                                     "w_meters": 100, "offset": 0.0, "upsample_scales": [2, 4, 8]}}
    for section in ("comoe", "fusion_module"):
        if cfg.get(section):
            args[section] = dict(cfg[section])
    hypes = {"name": "cobevmoe" if cfg.get("comoe") else "corpbevt",
             "model": {"core_method": "cobevmoe" if cfg.get("comoe") else "corpbevt", "args": args}}
    if cfg.get("com_range", 70.0) != 70.0:
        hypes["comm_range"] = cfg["com_range"]
    return hypes


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("config")
    p.add_argument("out")
    p.add_argument("--f16", action="store_true", help="store floats as f16 (default f32)")
    a = p.parse_args(argv)
    fail = lambda why: (print(f"convert: refused, nothing written: {why}", file=sys.stderr), 2)[1]
    try:
        state = torch.load(a.checkpoint, map_location="cpu", weights_only=True)
    except Exception as e:  # a missing, unreadable or foreign file: one message, exit 2
        return fail(f"{a.checkpoint}: not a readable PyTorch checkpoint ({type(e).__name__}: {e})")
    if not isinstance(state, dict):
        return fail(f"{a.checkpoint}: holds a {type(state).__name__}, not a state_dict")
    try:
        with open(a.config) as f:
            hypes = yaml.safe_load(f)
    except (OSError, yaml.YAMLError) as e:
        return fail(f"{a.config}: not a readable YAML config ({e})")
    out_dir = os.path.dirname(os.path.abspath(a.out))
    if os.path.isdir(a.out) or not os.path.isdir(out_dir):
        return fail(f"{a.out}: the output must be a file in an existing folder")
    notes = []
    dtype = torch.float16 if a.f16 else torch.float32
    try:
        tensors, cfg, dropped = convert(state, hypes, dtype, notes)
    except ConversionError as e:
        print("convert: refused, nothing written:", file=sys.stderr)
        for line in e.problems:
            print(f"  {line}", file=sys.stderr)
        return 2
    except (KeyError, TypeError, ValueError, ZeroDivisionError, AttributeError) as e:
        # A config whose values are of the wrong kind (a string for a count, a zero stride).
        return fail(f"{a.config}: an argument of the wrong type or value ({type(e).__name__}: {e})")
    # Written beside the target and renamed: an interrupted run leaves no half file.
    partial = os.path.join(out_dir, f".convert-partial-{os.getpid()}")
    try:
        write_safetensors(partial, tensors, {"config": json.dumps(cfg, sort_keys=True, allow_nan=False)})
        os.replace(partial, a.out)
    except OSError as e:
        if os.path.exists(partial):
            os.remove(partial)
        return fail(f"{a.out}: {e}")
    kind = "CoBEVMoE (CoMoE + FusionModule)" if cfg.get("comoe") else "CoBEVT"
    stages = ", ".join(f"{p} ({n})" for p, n in by_prefix(tensors))
    print(f"wrote {len(tensors)} tensors, {kind}, {'f16' if a.f16 else 'f32'}, to {a.out}: {stages}")
    if dropped:
        print(f"dropped {len(dropped)} tensors of stages this runtime does not run:")
        for prefix, n in by_prefix(dropped):
            print(f"  {prefix} ({n})")
    for line in notes:
        print(f"note: {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
