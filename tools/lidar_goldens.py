"""Goldens of the LiDAR track (docs/numerics.md section 10) from the PyTorch reference
(tools/reference/lidar.py, detection.py), into tests/golden/lidar/.

    tools/.venv/bin/python tools/lidar_goldens.py

tiny_lidar.safetensors: the tiny LiDAR model (reference.config.TINY_LIDAR), seeded; and per case
<case>.scene.bin with <case>.expected.safetensors: the reference's stages on it (f64), the
pillars' canvas, each agent's map, the warped slots, F_c, CoMoE and FusionModule, the heads'
maps and the boxes after post-processing.

full_lidar.expected.safetensors: the shipped LiDAR model (weights/cobevmoe-dair-lidar.safetensors:
the published DAIR-V2X sizes with our CoMoE, seeded, made through tools/convert.py from a
checkpoint and config.yaml in HEAL's layout, f16) on the LiDAR sample (samples/
junction_lidar.scene.bin, a vehicle and a roadside unit of a held-out world seed): every 61st
value of the pillars' canvas, the maps, the warped slots, F_c and the fused map, the heads'
maps whole, and the boxes.

  tools/.venv/bin/python tools/lidar_goldens.py --full   (also rewrites the model and the sample)

postprocess.safetensors: seeded head maps (f16 values) of a 32 x 64 anchor grid (102.4 x 51.2 m at 0.4 m,
stride 4) and the boxes and scores the reference's post-processing gives them, frame by frame
(one with nothing above the threshold, one with more than NMS_TOP boxes into NMS), with truth
boxes near and far from them and the AP over the frames. The metadata carries the detection
parameters the engine reads from a model config.
"""
import argparse
import copy
import json
import os
import sys
import tempfile

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from reference import detection  # noqa: E402
import convert  # noqa: E402
import yaml  # noqa: E402
from reference.config import LIDAR_DAIR, TINY_LIDAR  # noqa: E402
from reference.weights import load_rounded, save_model, seeded_model  # noqa: E402
from world import EVAL_SEED_BASE  # noqa: E402
from world.lidar import lidar_scene  # noqa: E402
from scene import save_scene, write_safetensors  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GOLDEN = os.path.join(ROOT, "tests", "golden", "lidar")
LIDAR_MODEL = os.path.join(ROOT, "weights", "cobevmoe-dair-lidar.safetensors")
LIDAR_SAMPLE = os.path.join(ROOT, "samples", "junction_lidar.scene.bin")
SAMPLE_SEED = EVAL_SEED_BASE + 7
STRIDE = 61  # the full case keeps every 61st value of its large tensors
MID_RANGE = [-51.2, -25.6, -3.5, 51.2, 25.6, 1.5]


def detection_params(cfg):
    """What the engine's DetectionParams holds, from a model config (the same mapping as
    src/model/config.rs)."""
    lid, det = cfg["lidar"], cfg["detection"]
    a = det["anchor_args"]
    return {"lidar_range": lid["lidar_range"], "voxel_size": lid["voxel_size"],
            "anchor_hwl": [a["h"], a["w"], a["l"]], "anchor_yaws_deg": [float(r) for r in a["r"]],
            "feature_stride": a["feature_stride"], "dir_offset": det["dir_args"]["dir_offset"],
            "num_bins": det["dir_args"]["num_bins"], "score_threshold": det["score_threshold"],
            "nms_thresh": det["nms_thresh"], "gt_range": det["gt_range"]}


def postprocess_golden():
    cfg = copy.deepcopy(TINY_LIDAR)
    cfg["lidar"]["lidar_range"] = list(MID_RANGE)
    cfg["detection"]["gt_range"] = list(MID_RANGE)
    g = torch.Generator().manual_seed(22)
    h, w = 32, 64
    tensors, frames = {}, []
    acc = detection.APAccumulator()
    for f, (shift, spread) in enumerate([(-2.5, 1.5), (-0.5, 1.5), (-9.0, 0.1), (-3.0, 2.0)]):
        # maps of f16 values (stored as f16: half the file), computed on as f32
        out = {"cls": (torch.randn(2, h, w, generator=g) * spread + shift).half().float(),
               "reg": (torch.randn(14, h, w, generator=g) * 0.3).half().float(),
               "dir": torch.randn(4, h, w, generator=g).half().float()}
        boxes, scores = detection.postprocess(cfg, out)
        above = int((torch.sigmoid(out["cls"]) > cfg["detection"]["score_threshold"]).sum())
        # truth: some detections moved a little (hits at some thresholds), some boxes nowhere
        k = min(len(boxes), 12)
        near = boxes[:k].clone()
        if k:
            near[:, :2] += torch.randn(k, 2, generator=g) * 0.4
            near[:, 6] += torch.randn(k, generator=g) * 0.2
        far = torch.tensor([[x, y, -1.0, 1.6, 1.8, 4.3, 0.4] for x, y in ((20.5, -10.0), (-49.0, 24.0), (60.0, 0.0))])
        truth = torch.cat([near, far]).float()
        counted = detection.ground_truth(cfg, truth)
        acc.add(boxes, scores, counted)
        for name, v in out.items():
            tensors[f"frame{f}.{name}"] = v.half().contiguous()
        for name, v in {"boxes": boxes, "scores": scores, "truth": truth, "counted_truth": counted}.items():
            tensors[f"frame{f}.{name}"] = v.contiguous()
        frames.append({"above_threshold": above, "detections": len(boxes)})
    aps = [acc.ap(t) for t in detection.AP_THRESHOLDS]
    tensors["ap"] = torch.tensor(aps, dtype=torch.float64)
    meta = {"params": json.dumps(detection_params(cfg), sort_keys=True), "frames": str(len(frames)),
            "map": json.dumps([h, w])}
    os.makedirs(GOLDEN, exist_ok=True)
    write_safetensors(os.path.join(GOLDEN, "postprocess.safetensors"), tensors, meta)
    print("postprocess:", frames, "AP", [round(a, 4) for a in aps])
    return frames


def cloud(gen, n, centre, spread, clusters):
    """Points [n, 4] f32: uniform over the tiny range and beyond, plus dense clusters (pillars
    over the 8-point cap) and points on the sensor's own vehicle (removed)."""
    u = torch.rand(n, 4, generator=gen, dtype=torch.float64)
    pts = torch.empty(n, 4, dtype=torch.float64)
    pts[:, 0] = (u[:, 0] * 2 - 1) * spread[0] + centre[0]
    pts[:, 1] = (u[:, 1] * 2 - 1) * spread[1] + centre[1]
    pts[:, 2] = u[:, 2] * 4.5 - 3.6
    pts[:, 3] = u[:, 3]
    k = n // 4
    for j, (x, y) in enumerate(clusters):
        sl = slice(j * k // len(clusters), (j + 1) * k // len(clusters))
        pts[sl, 0] = x + torch.randn(pts[sl].shape[0], generator=gen, dtype=torch.float64) * 0.15
        pts[sl, 1] = y + torch.randn(pts[sl].shape[0], generator=gen, dtype=torch.float64) * 0.15
    pts[-10:, :2] = torch.tensor([0.5, 0.2], dtype=torch.float64)  # on the vehicle itself
    return pts.float()


LIDAR_KEEP = ["pillars", "bev", "warped", "f_c", "latents", "gate", "experts", "f_res", "se_weights", "fused",
              "cls", "reg", "dir"]


def pillar_layout(trace, stride=1):
    """Per agent, the voxeliser's exact result: each pillar's (row, column) in order of first
    appearance, its point count, and its points in the order kept, grouped by pillar (every
    `stride`-th row of them; the engine's must equal them)."""
    out = {}
    for i, (features, coords, counts) in enumerate(trace["voxels"]):
        out[f"agent{i}.pillar_coords"] = torch.from_numpy(coords.astype(np.int64))
        out[f"agent{i}.pillar_counts"] = torch.from_numpy(counts.astype(np.int64))
        kept = np.concatenate([features[m, :n] for m, n in enumerate(counts)]) if len(counts) else \
            np.zeros((0, 4), np.float32)
        out[f"agent{i}.pillar_points"] = torch.from_numpy(np.ascontiguousarray(kept[::stride], dtype=np.float32))
    return out


def lidar_case(model, name, points, offsets, poses):
    with torch.no_grad():
        trace = {}
        out = model(points.numpy(), offsets, poses=poses, trace=trace)
    t = {k: out[k].float().contiguous() for k in LIDAR_KEEP if k in out}
    boxes, scores = detection.postprocess(model.cfg, {k: out[k].float() for k in ("cls", "reg", "dir")})
    t["boxes"], t["scores"] = boxes.contiguous(), scores.contiguous()
    t["kept"] = torch.tensor(out["kept"], dtype=torch.int64)
    t["pillar_counts"] = torch.tensor([len(v[2]) for v in trace["voxels"]], dtype=torch.int64)
    t.update(pillar_layout(trace))
    meta = {"dropped": json.dumps(out["dropped"])}
    save_scene(os.path.join(GOLDEN, f"{name}.scene.bin"), points=points, point_offsets=torch.tensor(offsets),
               poses=poses.float())
    write_safetensors(os.path.join(GOLDEN, f"{name}.expected.safetensors"), t, meta)
    print(f"{name}: kept {out['kept']}, dropped {out['dropped']}, pillars {t['pillar_counts'].tolist()}, "
          f"{len(boxes)} boxes, gate {[round(v, 4) for v in out['gate'].tolist()]}")


def lidar_cases():
    os.makedirs(GOLDEN, exist_ok=True)
    model = seeded_model(TINY_LIDAR, 31)
    save_model(model, TINY_LIDAR, os.path.join(GOLDEN, "tiny_lidar.safetensors"))
    model = model.double()
    g = torch.Generator().manual_seed(32)
    ego = cloud(g, 3000, (0, 0), (14, 7.5), [(3.1, 1.3), (-6.0, -2.2), (8.3, 4.1)])
    other = cloud(g, 2000, (0, 0), (14, 7.5), [(-2.0, 0.7), (5.5, -3.3)])
    two = torch.tensor([[0, 0, 1.9, 0, 0, 0], [6.0, 2.5, 1.9, 0, 30.0, 0]], dtype=torch.float64)
    lidar_case(model, "tiny_lidar_two_agents", torch.cat([ego, other]), [0, 3000, 5000], two)
    lidar_case(model, "tiny_lidar_ego_only", ego, [0, 3000], two[:1])
    far = torch.tensor([[0, 0, 1.9, 0, 0, 0], [150.0, 2.5, 1.9, 0, 30.0, 0], [-4.0, -3.0, 1.9, 0, 200.0, 0]],
                       dtype=torch.float64)
    empty = torch.zeros(0, 4)
    lidar_case(model, "tiny_lidar_far_and_empty", torch.cat([ego, other, empty]), [0, 3000, 5000, 5000], far)


def full_model(path):
    """The shipped LiDAR model as a user makes theirs: a state_dict as HEAL saves it and its
    config.yaml, through tools/convert.py --f16. Returns the reference with exactly the file's
    weights, in f64."""
    model = seeded_model(LIDAR_DAIR, 41)
    with tempfile.TemporaryDirectory() as d:
        ckpt, hyp = os.path.join(d, "net_epoch_bestval.pth"), os.path.join(d, "config.yaml")
        torch.save(model.state_dict(), ckpt)
        with open(hyp, "w") as f:
            yaml.safe_dump(convert.official_hypes(LIDAR_DAIR), f, sort_keys=False)
        training = {"trained": False, "weights": "seeded (tools/lidar_goldens.py, seed 41): no trained LiDAR "
                    "checkpoint can be had here; the engine matches the reference on it"}
        if convert.main([ckpt, hyp, path, "--f16", "--training", json.dumps(training)]) != 0:
            raise SystemExit("convert refused the LiDAR model")
    return load_rounded(model, torch.float16).double().eval()


def full_case():
    model = full_model(LIDAR_MODEL)
    arrays = lidar_scene(SAMPLE_SEED)
    points, offsets = torch.from_numpy(arrays["points"]), [int(o) for o in arrays["point_offsets"]]
    poses = torch.from_numpy(arrays["poses"])
    save_scene(LIDAR_SAMPLE, points=points, point_offsets=torch.tensor(offsets), poses=poses.float(),
               gt_boxes=torch.from_numpy(arrays["gt_boxes"]))
    # the reference reads the poses as the file holds them (f32)
    poses = poses.float().double()
    with torch.no_grad():
        trace = {}
        out = model(points.numpy(), offsets, poses=poses, trace=trace)
    t = {f"{k}_strided": out[k].float().flatten()[::STRIDE].contiguous()
         for k in ("pillars", "bev", "warped", "f_c", "fused")}
    for k in ("cls", "reg", "dir", "gate", "se_weights"):
        t[k] = out[k].float().contiguous()
    boxes, scores = detection.postprocess(model.cfg, {k: out[k].float() for k in ("cls", "reg", "dir")})
    t["boxes"], t["scores"] = boxes.contiguous(), scores.contiguous()
    t["kept"] = torch.tensor(out["kept"], dtype=torch.int64)
    t["pillar_counts"] = torch.tensor([len(v[2]) for v in trace["voxels"]], dtype=torch.int64)
    t.update(pillar_layout(trace, STRIDE))
    acc = detection.APAccumulator()
    acc.add(boxes, scores, detection.ground_truth(model.cfg, torch.from_numpy(arrays["gt_boxes"])))
    t["ap"] = torch.tensor([acc.ap(x) if acc.ap(x) is not None else -1.0 for x in detection.AP_THRESHOLDS],
                           dtype=torch.float64)
    write_safetensors(os.path.join(GOLDEN, "full_lidar.expected.safetensors"), t,
                      {"dropped": json.dumps(out["dropped"]), "stride": str(STRIDE)})
    print(f"full_lidar: {offsets[1]} + {offsets[2] - offsets[1]} points, pillars {t['pillar_counts'].tolist()}, "
          f"kept {out['kept']}, {len(boxes)} boxes (scores {scores[:3].tolist()}), gate {out['gate'].tolist()}, "
          f"AP {t['ap'].tolist()}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true", help="also the shipped LiDAR model, the sample and the full case")
    a = ap.parse_args()
    if a.full:
        full_case()
    lidar_cases()
    frames = postprocess_golden()
    if not any(f["above_threshold"] > detection.NMS_TOP for f in frames):
        raise SystemExit("no frame sends more than NMS_TOP boxes into NMS")
    if not any(f["detections"] == 0 for f in frames):
        raise SystemExit("no frame without detections")


if __name__ == "__main__":
    main()
