"""Goldens of the LiDAR track (docs/numerics.md section 10) from the PyTorch reference
(tools/reference/lidar.py, detection.py), into tests/golden/lidar/.

    tools/.venv/bin/python tools/lidar_goldens.py

tiny_lidar.safetensors: the tiny LiDAR model (reference.config.TINY_LIDAR), seeded; and per case
<case>.scene.bin with <case>.expected.safetensors: the reference's stages on it (f64), the
pillars' canvas, each agent's map, the warped slots, F_c, CoMoE and FusionModule, the heads'
maps and the boxes after post-processing.

postprocess.safetensors: seeded head maps (f16 values) of a 32 x 64 anchor grid (102.4 x 51.2 m at 0.4 m,
stride 4) and the boxes and scores the reference's post-processing gives them, frame by frame
(one with nothing above the threshold, one with more than NMS_TOP boxes into NMS), with truth
boxes near and far from them and the AP over the frames. The metadata carries the detection
parameters the engine reads from a model config.
"""
import copy
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from reference import detection  # noqa: E402
from reference.config import TINY_LIDAR  # noqa: E402
from reference.weights import save_model, seeded_model  # noqa: E402
from scene import save_scene, write_safetensors  # noqa: E402

GOLDEN = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests", "golden", "lidar")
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


def lidar_case(model, name, points, offsets, poses):
    with torch.no_grad():
        trace = {}
        out = model(points.numpy(), offsets, poses=poses, trace=trace)
    t = {k: out[k].float().contiguous() for k in LIDAR_KEEP if k in out}
    boxes, scores = detection.postprocess(model.cfg, {k: out[k].float() for k in ("cls", "reg", "dir")})
    t["boxes"], t["scores"] = boxes.contiguous(), scores.contiguous()
    t["kept"] = torch.tensor(out["kept"], dtype=torch.int64)
    t["pillar_counts"] = torch.tensor([len(v[2]) for v in trace["voxels"]], dtype=torch.int64)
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


def main():
    lidar_cases()
    frames = postprocess_golden()
    if not any(f["above_threshold"] > detection.NMS_TOP for f in frames):
        raise SystemExit("no frame sends more than NMS_TOP boxes into NMS")
    if not any(f["detections"] == 0 for f in frames):
        raise SystemExit("no frame without detections")


if __name__ == "__main__":
    main()
