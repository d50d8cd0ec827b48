"""Convert an official CoBEVMoE or CoBEVT checkpoint to our safetensors weights.

  tools/.venv/bin/python tools/convert.py CHECKPOINT.pth CONFIG.yaml OUT.safetensors [--f16] [--bev-only]

CHECKPOINT is the state_dict the official trainer saves (net_epoch*.pth; a `module.` prefix and a
{'state_dict': ...} wrapper are accepted), CONFIG the config.yaml of its log folder. A checkpoint
with `comoe.*` and `fusion_module.*` tensors (and model.args.comoe, model.args.fusion_module in
its config) is CoBEVMoE as its authors released it; one without is plain CoBEVT.

A checkpoint with the camera encoder's tensors (`encoder.*`, `fax.*`) keeps them, with the
`encoder` and `fax` sections of model.args in the written config (docs/numerics.md section 7);
`--bev-only` drops them instead (a model that runs from BEV features only).

A HEAL LiDAR checkpoint (model `heter_model_baseline` with an `m1` point_pillar encoder and
`fusion_method: cobevt`, as HEAL's dairv2x LiDAROnly/lidar_cobevt.yaml builds it; with
model.args.comoe and fusion_module and their tensors for CoBEVMoE) is converted to the LiDAR
track's config (docs/numerics.md section 10): `lidar` from m1's encoder, backbone and shrink
arguments and the m1 preprocess (max_voxel_test), `detection` from in_head, anchor_number,
dir_args and the postprocess section; its tensors keep HEAL's names (encoder_m1.*,
backbone_m1.*, shrinker_m1.*, fusion_net.*, cls_head.*, reg_head.*, dir_head.*). HEAL removes
the points on each sensor's own vehicle with a box its loader hard-codes; the config carries it
as `lidar.ego_points_box`.

Key checking is strict where the official loader is not: every tensor of the stages kept
(fusion_net, comoe, fusion_module, decoder, seg_head, and encoder, fax) must be present with its
exact shape, and no unknown tensor may appear under those prefixes; every problem is named, exit
status 2, nothing written. Other tensors (ResNet's unused classifier `encoder.encoder.fc.*`,
anything else) are dropped and listed by prefix with their counts. Floats are stored as f32, or
f16 with --f16.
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
from reference.encoder import resnet_level_shapes  # noqa: E402
from reference.config import detection as detection_section  # noqa: E402
from reference.model import CoBEVMoE  # noqa: E402
from reference.weights import model_for  # noqa: E402
from reference.swap_fusion import relative_position_index  # noqa: E402
from reference.weights import state_for_export  # noqa: E402
from scene import write_safetensors  # noqa: E402

RUN_PREFIXES = ("naive_compressor.", "fusion_net.", "comoe.", "fusion_module.", "decoder.", "seg_head.")
LIDAR_PREFIXES = ("encoder_m1.", "backbone_m1.", "shrinker_m1.", "fusion_net.", "cls_head.", "reg_head.", "dir_head.",
                  "comoe.", "fusion_module.")
HEAL_EGO_BOX = [-1.95, -1.1, 2.95, 1.1]  # HEAL's mask_ego_points (pcd_utils), for every agent
CAMERA_PREFIXES = ("encoder.", "fax.")
UNUSED_CLASSIFIER = "encoder.encoder.fc."  # torchvision's fc: the official encoder never runs it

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


ENCODER_KEYS = ("num_layers", "image_height", "image_width", "id_pick")
FAX_KEYS = ("dim", "middle", "bev_embedding", "cross_view", "cross_view_swap", "self_attn")
BEV_EMBEDDING_KEYS = ("sigma", "bev_height", "bev_width", "h_meters", "w_meters", "offset", "upsample_scales")
CROSS_VIEW_KEYS = ("image_height", "image_width", "no_image_features", "skip", "heads", "dim_head", "qkv_bias")
CROSS_VIEW_SWAP_KEYS = ("rel_pos_emb", "q_win_size", "feat_win_size", "bev_embedding_flag")
SELF_ATTN_KEYS = ("dim_head", "dropout", "window_size")


def _bool(section, key, value, problems):
    if isinstance(value, bool) or value in (0, 1):
        return bool(value)
    problems.append(f"model.args.{section}.{key} must be true or false, got {value!r}")
    return value


def _list(section, key, value, length, item, problems):
    """A list of `length` values, each read by item(section, key[i], value, problems)."""
    if not isinstance(value, (list, tuple)) or len(value) != length:
        problems.append(f"model.args.{section}.{key} must be a list of {length}, got {value!r}")
        return None
    return [item(section, f"{key}[{i}]", v, problems) for i, v in enumerate(value)]


def _pair(section, key, value, problems):
    return _list(section, key, value, 2, _int, problems)


def _int_list(section, key, value, problems):
    if not isinstance(value, (list, tuple)) or not value:
        problems.append(f"model.args.{section}.{key} must be a list of integers, got {value!r}")
        return None
    return [_int(section, f"{key}[{i}]", v, problems) for i, v in enumerate(value)]


def _subsection(section, raw, keys, problems, notes, quiet=()):
    """has_keys for a mapping that may not be one; keys in `quiet` are dropped without a note
    (the official code reads them, but running the model does not need them)."""
    if not isinstance(raw, dict):
        problems.append(f"model.args.{section} must be a mapping, got {raw!r}")
        return False
    return has_keys(section, {k: v for k, v in raw.items() if k not in quiet}, keys, problems, notes)


def encoder_section(raw, problems, notes):
    """The ResNet's arguments; `pretrained` (how training started) is not needed to run it."""
    if not _subsection("encoder", raw, ENCODER_KEYS, problems, notes, quiet=("pretrained",)):
        return None
    out = {k: _int("encoder", k, raw[k], problems) for k in ("num_layers", "image_height", "image_width")}
    ids = raw["id_pick"]
    if not isinstance(ids, (list, tuple)) or not ids:
        problems.append(f"model.args.encoder.id_pick must be a list of ResNet levels, got {ids!r}")
        return out
    out["id_pick"] = [_int("encoder", f"id_pick[{i}]", v, problems) for i, v in enumerate(ids)]
    return out


def fax_section(raw, levels, problems, notes):
    """FAX's arguments with canonical types; `levels` is the encoder's id_pick length. The
    official trainer saves `backbone_output_shape` (derived from the encoder) into the config:
    it is returned apart to be checked, not kept."""
    if not _subsection("fax", raw, FAX_KEYS, problems, notes, quiet=("backbone_output_shape",)):
        return None, None
    out = {"dim": _list("fax", "dim", raw["dim"], levels, _int, problems),
           "middle": _list("fax", "middle", raw["middle"], levels, _int, problems)}
    parts = (("bev_embedding", BEV_EMBEDDING_KEYS), ("cross_view", CROSS_VIEW_KEYS),
             ("cross_view_swap", CROSS_VIEW_SWAP_KEYS), ("self_attn", SELF_ATTN_KEYS))
    for part, keys in parts:
        if not _subsection(f"fax.{part}", raw[part], keys, problems, notes):
            return None, None
    b, cv, sw, sa = (raw[p] for p, _ in parts)
    where = lambda p: f"fax.{p}"
    out["bev_embedding"] = {
        **{k: _int(where("bev_embedding"), k, b[k], problems) for k in ("bev_height", "bev_width")},
        **{k: _float(where("bev_embedding"), k, b[k], problems) for k in ("sigma", "h_meters", "w_meters", "offset")},
        "upsample_scales": _int_list(where("bev_embedding"), "upsample_scales", b["upsample_scales"], problems)}
    out["cross_view"] = {
        **{k: _int(where("cross_view"), k, cv[k], problems) for k in ("image_height", "image_width")},
        **{k: _bool(where("cross_view"), k, cv[k], problems) for k in ("no_image_features", "skip", "qkv_bias")},
        **{k: _list(where("cross_view"), k, cv[k], levels, _int, problems) for k in ("heads", "dim_head")}}
    out["cross_view_swap"] = {
        "rel_pos_emb": _bool(where("cross_view_swap"), "rel_pos_emb", sw["rel_pos_emb"], problems),
        **{k: _list(where("cross_view_swap"), k, sw[k], levels, _pair, problems) for k in ("q_win_size", "feat_win_size")},
        "bev_embedding_flag": _list(where("cross_view_swap"), "bev_embedding_flag", sw["bev_embedding_flag"],
                                    levels, _bool, problems)}
    out["self_attn"] = {"dim_head": _int(where("self_attn"), "dim_head", sa["dim_head"], problems),
                        "dropout": _float(where("self_attn"), "dropout", sa["dropout"], problems),
                        "window_size": _int(where("self_attn"), "window_size", sa["window_size"], problems)}
    if out["cross_view_swap"]["rel_pos_emb"]:
        notes.append("model.args.fax.cross_view_swap.rel_pos_emb is true: the official add_rel_pos_emb adds nothing")
    return out, raw.get("backbone_output_shape")


def check_camera(cfg, saved_shapes, problems):
    """What the official ResNet and FAX need of their arguments to run at all, and that their
    output is the map the rest of the model takes."""
    enc, fax = cfg["encoder"], cfg["fax"]
    if enc["num_layers"] != 34:
        problems.append(f"model.args.encoder.num_layers {enc['num_layers']}: the engine runs ResNet34 only "
                        "(the released models'; the reference has ResNet18 too)")
    h, w = enc["image_height"], enc["image_width"]
    if not all(32 <= n <= 4096 and n % 32 == 0 for n in (h, w)):
        problems.append(f"model.args.encoder: images of {h} x {w} must be multiples of 32 (the ResNet's strides), "
                        "32 to 4096, as the engine requires")
        return
    if len(set(enc["id_pick"])) != len(enc["id_pick"]) or not all(0 <= i <= 3 for i in enc["id_pick"]):
        problems.append(f"model.args.encoder.id_pick {enc['id_pick']} must name distinct ResNet levels 0 to 3")
        return
    shapes = resnet_level_shapes(enc)
    if saved_shapes is not None:
        saved = [list(s)[-3:] if isinstance(s, (list, tuple)) else s for s in saved_shapes]
        if saved != [list(s) for s in shapes]:
            problems.append(f"model.args.fax.backbone_output_shape {saved} differs from the encoder's levels "
                            f"{[list(s) for s in shapes]} (channels, height, width)")
    dims, bev = fax["dim"], fax["bev_embedding"]
    scales = bev["upsample_scales"]
    if any(d < 4 or d % 4 for d in dims):
        problems.append(f"model.args.fax.dim {dims}: every level's width must be a multiple of 4 "
                        "(its Bottleneck blocks narrow it to a quarter and widen it back)")
    elif len(set(dims)) != 1:
        problems.append(f"model.args.fax.dim {dims}: the downsample block gives dim[i] // 4 * 4 channels, "
                        "so every level must have the same width")
    if dims[-1] != cfg["fax_fusion"]["input_dim"]:
        problems.append(f"model.args.fax.dim[-1] {dims[-1]} differs from fax_fusion.input_dim {cfg['fax_fusion']['input_dim']}")
    if any(m < 0 for m in fax["middle"]):
        problems.append(f"model.args.fax.middle {fax['middle']} must count blocks (0 or more)")
    if any(v < 1 for v in scales) or bev["h_meters"] == 0 or bev["w_meters"] == 0:
        problems.append(f"model.args.fax.bev_embedding: upsample_scales {scales} must be positive and h_meters, "
                        "w_meters non-zero")
        return
    h, w = bev["bev_height"] // scales[0], bev["bev_width"] // scales[0]
    cv, sw = fax["cross_view"], fax["cross_view_swap"]
    for i, (c, fh, fw) in enumerate(shapes):
        if i > 0:
            if h % 2 or w % 2:
                problems.append(f"model.args.fax: the BEV of level {i - 1} ({h} x {w}) must be even for the "
                                "downsample's PixelUnshuffle(2)")
                return
            h, w = h // 2, w // 2
        qh, qw = sw["q_win_size"][i]
        kh, kw = sw["feat_win_size"][i]
        if min(qh, qw, kh, kw) < 1 or h % qh or w % qw:
            problems.append(f"model.args.fax.cross_view_swap.q_win_size[{i}] {[qh, qw]} must divide level {i}'s "
                            f"BEV of {h} x {w} (feat_win_size[{i}] {[kh, kw]} positive)")
            continue
        q_windows, k_windows = (h // qh) * (w // qw), -(-fh // kh) * -(-fw // kw)
        if q_windows != k_windows:
            problems.append(f"model.args.fax.cross_view_swap at level {i}: {h // qh} x {w // qw} = {q_windows} "
                            f"BEV windows of {qh} x {qw} but {-(-fh // kh)} x {-(-fw // kw)} = {k_windows} image "
                            f"windows of {kh} x {kw} over the {fh} x {fw} ResNet level: the counts must be equal")
        if sw["bev_embedding_flag"][i]:
            if i >= len(scales):
                problems.append(f"model.args.fax: level {i} has a BEV embedding but upsample_scales has no grid {i}")
            elif (bev["bev_height"] // scales[i], bev["bev_width"] // scales[i]) != (h, w):
                problems.append(f"model.args.fax: level {i}'s BEV embedding grid (bev / upsample_scales[{i}] = "
                                f"{bev['bev_height'] // scales[i]} x {bev['bev_width'] // scales[i]}) differs from its "
                                f"BEV of {h} x {w}")
        if cv["heads"][i] < 1 or cv["dim_head"][i] < 1:
            problems.append(f"model.args.fax.cross_view: heads[{i}] and dim_head[{i}] must be positive")
    sa = fax["self_attn"]
    if sa["dim_head"] < 1 or dims[-1] % sa["dim_head"]:
        problems.append(f"model.args.fax.self_attn.dim_head {sa['dim_head']} must divide fax.dim[-1] {dims[-1]}")
    if h * w != sa["window_size"] ** 2:
        problems.append(f"model.args.fax.self_attn.window_size {sa['window_size']}: its relative position bias "
                        f"covers {sa['window_size']}^2 tokens, the final BEV has {h} x {w}")
    if [h, w] != cfg["bev_shape"]:
        problems.append(f"the camera encoder gives {h} x {w} maps, but bev_height / downsample_rate x bev_width / "
                        f"downsample_rate is {cfg['bev_shape'][0]} x {cfg['bev_shape'][1]}")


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
    head, head_dim = (("decoder.input_dim", cfg["decoder"]["input_dim"]) if "decoder" in cfg
                      else ("in_head", cfg["detection"]["in_head"]))
    if fm["out_channels"] != head_dim:
        problems.append(f"model.args.fusion_module.out_channels {fm['out_channels']} differs from "
                        f"{head} {head_dim}")
    r = fm["attention_reduction"]
    if r < 1 or (slots + 1) * fm["in_channels"] // r < 1:
        problems.append(f"model.args.fusion_module.attention_reduction {r} leaves no squeeze-excitation channel")


def config_from_yaml(hypes, with_comoe, notes=None, with_camera=False):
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
    ratio = compression_ratio(args, cfg["fax_fusion"].get("input_dim"), problems, notes)
    if ratio:
        cfg["compression"] = ratio
    if with_comoe:
        cfg["comoe"] = comoe_section(args["comoe"], problems, notes)
        cfg["fusion_module"] = fusion_module_section(args["fusion_module"], problems, notes)
        if not problems:
            check_comoe(cfg, problems)
    if with_camera:
        for section in ("encoder", "fax"):
            if section not in args:
                problems.append(f"the checkpoint holds the camera encoder's tensors but the config has no model.args.{section}")
        if problems:
            raise ConversionError(problems)
        cfg["encoder"] = encoder_section(args["encoder"], problems, notes)
        if problems:
            raise ConversionError(problems)
        levels = len(cfg["encoder"]["id_pick"])
        cfg["fax"], saved_shapes = fax_section(args["fax"], levels, problems, notes)
        if not problems:
            check_camera(cfg, saved_shapes, problems)
    if problems:
        raise ConversionError(problems)
    return cfg


def compression_ratio(args, channels, problems, notes):
    """The NaiveCompressor's ratio from model.args.compression (the official models build it when
    the value is > 0): an integer that divides the map's channels, else a problem; 0 when off."""
    raw = args.get("compression")
    if raw is None or raw == 0:
        return 0
    ratio = _int("", "compression", raw, problems)
    if not isinstance(ratio, int) or isinstance(raw, bool):
        return 0
    if ratio < 0:
        notes.append(f"model.args.compression is {ratio}: not above 0, so no compressor (as the official code)")
        return 0
    if isinstance(channels, int) and (ratio > channels or channels % ratio):
        problems.append(f"model.args.compression ({ratio}) must divide the map's channels "
                        f"(fax_fusion.input_dim {channels}): the NaiveCompressor sends channels / ratio")
        return 0
    return ratio


def is_lidar(hypes):
    args = hypes.get("model", {}).get("args", {}) if isinstance(hypes.get("model"), dict) else {}
    return isinstance(args, dict) and "m1" in args


def lidar_map_shape(lid):
    """(channels, rows, columns) of the shrinker's output for a `lidar` section."""
    r, v = lid["lidar_range"], lid["voxel_size"]
    h, w = round((r[4] - r[1]) / v[1]), round((r[3] - r[0]) / v[0])
    b = lid["backbone"]
    for s in b["layer_strides"][:1]:
        h, w = (h - 1) // s + 1, (w - 1) // s + 1
    h, w = h * b["upsample_strides"][0], w * b["upsample_strides"][0]
    sh = lid["shrink_header"]
    for k, s, p in zip(sh["kernal_size"], sh["stride"], sh["padding"]):
        h, w = (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1
    return sh["dim"][-1], h, w


def lidar_config_from_yaml(hypes, with_comoe, notes):
    """Our LiDAR config from HEAL's config.yaml; raises ConversionError."""
    args = hypes["model"]["args"]
    problems = []
    m1 = args.get("m1") or {}
    if m1.get("core_method", "point_pillar").replace("_", "").lower() != "pointpillar":
        problems.append(f"model.args.m1.core_method {m1.get('core_method')!r}: only HEAL's point_pillar encoder runs here")
    if args.get("fusion_method") != "cobevt":
        problems.append(f"model.args.fusion_method {args.get('fusion_method')!r}: only HEAL's cobevt fusion runs here")
    for key in ("encoder_args", "backbone_args", "shrink_header"):
        if key not in m1:
            problems.append(f"the config has no model.args.m1.{key}")
    for key in ("cobevt", "in_head", "anchor_number", "dir_args"):
        if key not in args:
            problems.append(f"the config has no model.args.{key}")
    if args.get("shrink_header"):
        problems.append("model.args.shrink_header (a model-level shrinker after the fusion) is not run here")
    post = hypes.get("postprocess") or {}
    for key in ("anchor_args", "target_args", "nms_thresh", "order", "gt_range"):
        if key not in post:
            problems.append(f"the config has no postprocess.{key}")
    pre = (((hypes.get("heter") or {}).get("modality_setting") or {}).get("m1") or {}).get("preprocess") or {}
    pre_args = pre.get("args") or {}
    for key in ("max_points_per_voxel", "max_voxel_test"):
        if key not in pre_args:
            problems.append(f"the config has no heter.modality_setting.m1.preprocess.args.{key}")
    if problems:
        raise ConversionError(problems)
    enc = m1["encoder_args"]
    lid = {"lidar_range": [float(x) for x in enc["lidar_range"]], "voxel_size": [float(x) for x in enc["voxel_size"]],
           "max_points_per_voxel": _int("preprocess", "max_points_per_voxel", pre_args["max_points_per_voxel"], problems),
           "max_voxel": _int("preprocess", "max_voxel_test", pre_args["max_voxel_test"], problems),
           "ego_points_box": list(HEAL_EGO_BOX),
           "pillar_vfe": dict(enc["pillar_vfe"]), "point_pillar_scatter": dict(enc["point_pillar_scatter"]),
           "backbone": {k: list(m1["backbone_args"][k]) for k in ("layer_nums", "layer_strides", "num_filters",
                                                                   "upsample_strides", "num_upsample_filter")},
           "shrink_header": {k: (list(v) if isinstance(v, (list, tuple)) else v)
                             for k, v in m1["shrink_header"].items()
                             if k in ("kernal_size", "stride", "padding", "dim", "input_dim")}}
    notes.append(f"lidar.ego_points_box {HEAL_EGO_BOX}: HEAL's loader removes the points in that box "
                 "(its own vehicle) for every agent")
    fusion = {k: args["cobevt"][k] for k in ("input_dim", "mlp_dim", "agent_size", "window_size", "dim_head", "depth")
              if k in args["cobevt"]}
    fusion.update({"mask": True, "drop_out": float(args["cobevt"].get("drop_out", 0.0))})
    aa = post["anchor_args"]
    det = detection_section(_int("", "in_head", args["in_head"], problems), list(post["gt_range"]),
                            _int("", "anchor_number", args["anchor_number"], problems),
                            float(post["target_args"]["score_threshold"]), float(post["nms_thresh"]))
    det["anchor_args"] = {"l": float(aa["l"]), "w": float(aa["w"]), "h": float(aa["h"]),
                          "r": [float(x) for x in aa["r"]], "feature_stride": _int("anchor_args", "feature_stride",
                                                                                   aa.get("feature_stride", 2), problems)}
    d = args["dir_args"]
    det["dir_args"] = {"dir_offset": float(d["dir_offset"]), "num_bins": _int("dir_args", "num_bins", d["num_bins"], problems),
                       "anchor_yaw": [float(x) for x in d.get("anchor_yaw", aa["r"])]}
    det["order"] = post["order"]
    det["gt_range"] = [float(x) for x in post["gt_range"]]
    max_cav = (hypes.get("train_params") or {}).get("max_cav", fusion.get("agent_size"))
    cfg = {"max_cav": _int("", "max_cav", max_cav, problems), "com_range": float(hypes.get("comm_range", 100.0)),
           "lidar": lid, "fax_fusion": fusion, "detection": det}
    if problems:
        raise ConversionError(problems)
    c, h, w = lidar_map_shape(lid)
    cfg["bev_shape"] = [h, w]
    if with_comoe:
        cfg["comoe"] = comoe_section(args["comoe"], problems, notes)
        cfg["fusion_module"] = fusion_module_section(args["fusion_module"], problems, notes)
        if not problems:
            check_comoe(cfg, problems)
    if problems:
        raise ConversionError(problems)
    return cfg


def convert(state, hypes, dtype=torch.float32, notes=None, bev_only=False):
    """Returns (tensors to write, config, dropped key names). Raises ConversionError. The camera
    encoder's tensors are kept when the checkpoint has them, unless bev_only."""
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
    if is_lidar(hypes) and not isinstance(compression, bool) and isinstance(compression, (int, float)) \
            and compression > 0:
        raise ConversionError(
            f"model.args.compression is {compression} on a LiDAR model: this runtime runs the "
            "NaiveCompressor on the camera track only, and dropping it would change the outputs")
    problems = []
    for section in ("comoe", "fusion_module"):
        has_tensors = any(k.startswith(section + ".") for k in state)
        has_config = bool(args.get(section))
        if has_tensors and not has_config:
            problems.append(f"the checkpoint holds {section}.* tensors but the config has no model.args.{section}")
        if has_config and not has_tensors:
            problems.append(f"the config has model.args.{section} but the checkpoint holds no {section}.* tensors")
    has_camera = {p: any(k.startswith(p) for k in state) for p in CAMERA_PREFIXES}
    with_camera = any(has_camera.values()) and not bev_only
    if with_camera and not all(has_camera.values()):
        have, lack = (p for p in CAMERA_PREFIXES if has_camera[p]), (p for p in CAMERA_PREFIXES if not has_camera[p])
        problems.append(f"the checkpoint holds {next(have)}* tensors but no {next(lack)}* ones: the camera encoder "
                        "needs both (--bev-only drops them)")
    if problems:
        raise ConversionError(problems)
    if is_lidar(hypes):
        cfg = lidar_config_from_yaml(hypes, bool(args.get("comoe")), notes)
        run_prefixes = LIDAR_PREFIXES
    else:
        cfg = config_from_yaml(hypes, bool(args.get("comoe")), notes, with_camera)
        run_prefixes = RUN_PREFIXES + (CAMERA_PREFIXES if with_camera else ())
    kept = lambda k: k.startswith(run_prefixes) and not k.startswith(UNUSED_CLASSIFIER)
    try:
        expected = state_for_export(model_for(cfg), torch.float32)
    except (ValueError, KeyError, TypeError) as e:
        raise ConversionError(f"the config builds no model: {e}")
    bn_counters = {k[:-len("running_mean")] + "num_batches_tracked" for k in expected if k.endswith(".running_mean")}
    index_keys = {k for k in expected if k.endswith(".relative_position_index")}
    missing = sorted(k for k in expected if k not in state and k not in index_keys)
    unexpected = sorted(k for k in state if kept(k) and k not in expected and k not in bn_counters)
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
    dropped = sorted(k for k in state if not kept(k) and k not in bn_counters)
    if with_camera and any(k.startswith(UNUSED_CLASSIFIER) for k in dropped):
        notes.append(f"dropped {UNUSED_CLASSIFIER}* (the ResNet's classifier, which the encoder never runs)")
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


def heal_hypes(cfg):
    """HEAL's config.yaml layout (lidar_cobevt.yaml) for one of our LiDAR configs: the inverse
    of lidar_config_from_yaml, for the shipped LiDAR model and the tests."""
    lid, det = cfg["lidar"], cfg["detection"]
    j = lambda v: json.loads(json.dumps(v))
    args = {"lidar_range": lid["lidar_range"],
            "m1": {"core_method": "point_pillar", "sensor_type": "lidar",
                   "encoder_args": {"voxel_size": lid["voxel_size"], "lidar_range": lid["lidar_range"],
                                    "pillar_vfe": j(lid["pillar_vfe"]),
                                    "point_pillar_scatter": j(lid["point_pillar_scatter"])},
                   "backbone_args": j(lid["backbone"]), "shrink_header": j(lid["shrink_header"])},
            "fusion_method": "cobevt",
            "cobevt": {k: cfg["fax_fusion"][k] for k in ("input_dim", "mlp_dim", "agent_size", "window_size",
                                                          "dim_head", "depth")},
            "in_head": det["in_head"], "anchor_number": det["anchor_number"], "dir_args": j(det["dir_args"])}
    args["cobevt"]["drop_out"] = cfg["fax_fusion"].get("drop_out", 0.1)
    for section in ("comoe", "fusion_module"):
        if cfg.get(section):
            args[section] = dict(cfg[section])
    return {"name": "HeterBaseline_DAIR_lidar_cobevt", "comm_range": cfg["com_range"],
            "train_params": {"max_cav": cfg["max_cav"]},
            "heter": {"modality_setting": {"m1": {"sensor_type": "lidar", "core_method": "point_pillar",
                                                  "preprocess": {"core_method": "SpVoxelPreprocessor",
                                                                 "args": {"voxel_size": lid["voxel_size"],
                                                                          "max_points_per_voxel": lid["max_points_per_voxel"],
                                                                          "max_voxel_train": 32000,
                                                                          "max_voxel_test": lid["max_voxel"]},
                                                                 "cav_lidar_range": lid["lidar_range"]}}}},
            "postprocess": {"core_method": "VoxelPostprocessor", "gt_range": det["gt_range"],
                            "anchor_args": dict(j(det["anchor_args"]), cav_lidar_range=lid["lidar_range"],
                                                num=det["anchor_number"]),
                            "target_args": {"pos_threshold": 0.6, "neg_threshold": 0.45,
                                            "score_threshold": det["score_threshold"]},
                            "order": det["order"], "max_num": 150, "nms_thresh": det["nms_thresh"],
                            "dir_args": j(det["dir_args"])},
            "model": {"core_method": "heter_model_baseline", "args": args}}


def official_hypes(cfg):
    """The config.yaml layout of the official trainer (model.args.*) for one of our configs: the
    inverse of config_from_yaml, for the shipped model and the tests."""
    if cfg.get("lidar"):
        return heal_hypes(cfg)
    args = {k: json.loads(json.dumps(cfg[k])) for k in ("max_cav", "fax_fusion", "sttf", "decoder",
                                                         "seg_head_dim", "target", "output_class")}
    if "output_class_static" in cfg:
        args["output_class_static"] = cfg["output_class_static"]
    args["compression"] = cfg.get("compression", 0)
    if cfg.get("encoder"):
        args["encoder"] = dict(cfg["encoder"], pretrained=False)
        args["fax"] = json.loads(json.dumps(cfg["fax"]))
    else:
        # what the official configs hold; read only for bev_height and bev_width
        args["encoder"] = {"num_layers": 34, "pretrained": True, "image_width": 512, "image_height": 512, "id_pick": [1, 2, 3]}
    rate = cfg["sttf"]["downsample_rate"]
    args.setdefault("fax", {"dim": [cfg["fax_fusion"]["input_dim"]] * 3, "middle": [2, 2, 2],
                   "bev_embedding": {"sigma": 1.0, "bev_height": cfg["bev_shape"][0] * rate,
                                     "bev_width": cfg["bev_shape"][1] * rate, "h_meters": 100,
                                     "w_meters": 100, "offset": 0.0, "upsample_scales": [2, 4, 8]}})
    for section in ("comoe", "fusion_module"):
        if cfg.get(section):
            args[section] = dict(cfg[section])
    hypes = {"name": "cobevmoe" if cfg.get("comoe") else "corpbevt",
             "model": {"core_method": "cobevmoe" if cfg.get("comoe") else "corpbevt", "args": args}}
    if cfg.get("com_range", 70.0) != 70.0:
        hypes["comm_range"] = cfg["com_range"]
    return hypes


class _TrainerYamlLoader(yaml.SafeLoader):
    """yaml.safe_load, plus the two Python tags the official trainer's config.yaml holds: it is
    written with yaml.dump after the model was built, and FAX's constructor had added
    `fax.backbone_output_shape`, a list of torch.Size. Both are read as plain lists."""


_TrainerYamlLoader.add_constructor("tag:yaml.org,2002:python/tuple",
                                   lambda loader, node: loader.construct_sequence(node, deep=True))
# torch.Size(sizes): the tag's one argument is the tuple of sizes
_TrainerYamlLoader.add_constructor("tag:yaml.org,2002:python/object/apply:torch.Size",
                                   lambda loader, node: list(loader.construct_sequence(node, deep=True)[0]))


def load_hypes(stream):
    """The trainer's config.yaml (or any YAML) without running anything it names."""
    hypes = yaml.load(stream, Loader=_TrainerYamlLoader)  # noqa: S506 (a SafeLoader subclass)
    return hypes


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("config")
    p.add_argument("out")
    p.add_argument("--f16", action="store_true", help="store floats as f16 (default f32)")
    p.add_argument("--bev-only", action="store_true",
                   help="drop the camera encoder (encoder.*, fax.*): a model that runs from BEV features")
    p.add_argument("--training", metavar="JSON",
                   help="a JSON object saying what the weights were trained on and for how long, "
                        "kept as the file's `training` metadata entry")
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
            hypes = load_hypes(f)
    except (OSError, yaml.YAMLError) as e:
        return fail(f"{a.config}: not a readable YAML config ({e})")
    metadata = {}
    if a.training is not None:
        try:
            training = json.loads(a.training)
        except ValueError as e:
            return fail(f"--training: not JSON ({e})")
        if not isinstance(training, dict):
            return fail("--training: give a JSON object")
        metadata["training"] = json.dumps(training, sort_keys=True)
    out_dir = os.path.dirname(os.path.abspath(a.out))
    if os.path.isdir(a.out) or not os.path.isdir(out_dir):
        return fail(f"{a.out}: the output must be a file in an existing folder")
    notes = []
    dtype = torch.float16 if a.f16 else torch.float32
    try:
        tensors, cfg, dropped = convert(state, hypes, dtype, notes, bev_only=a.bev_only)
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
        metadata["config"] = json.dumps(cfg, sort_keys=True, allow_nan=False)
        write_safetensors(partial, tensors, metadata)
        os.replace(partial, a.out)
    except OSError as e:
        if os.path.exists(partial):
            os.remove(partial)
        return fail(f"{a.out}: {e}")
    kind = "CoBEVMoE (CoMoE + FusionModule)" if cfg.get("comoe") else "CoBEVT"
    kind += (", from LiDAR points (PointPillars), 3-D boxes" if cfg.get("lidar") else
             ", from images (camera encoder)" if cfg.get("encoder") else ", from BEV features")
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
