"""The LiDAR track's post-processing and AP (docs/numerics.md section 10), written from the
specification of HEAL's VoxelPostprocessor (inference), box_utils and eval_utils: anchors, box
decoding, the direction bins, the large-box and abnormal-z filters, rotated NMS over the 1000
best, the range mask; BEV polygon IoU, greedy matching by score, VOC all-point AP. Polygons and
their areas come from shapely, as in HEAL (the engine has its own convex clipping).

Boxes are [x, y, z, h, w, l, yaw] (HEAL's `hwl` order), metres and radians, in the ego frame.
"""
import math

import numpy as np
import torch
from shapely.geometry import Polygon

NMS_TOP = 1000          # only the best 1000 boxes enter NMS; the rest are dropped
MAX_EXTENT = 6.0        # remove_large_pred_bbx: x and y extents of the corners, metres
Z_RANGE = (-3.0, 1.0)   # remove_bbx_abnormal_z: corners' lowest and highest z
AP_THRESHOLDS = (0.3, 0.5, 0.7)


def anchors(cfg):
    """[H/s, W/s, A, 7] f32: centres on linspace(min + voxel, max - voxel, n) (HEAL's, not the
    cells' centres), z -1, the configured h, w, l and one yaw per anchor."""
    lid, det = cfg["lidar"], cfg["detection"]
    r, v = lid["lidar_range"], lid["voxel_size"]
    a = det["anchor_args"]
    s = a["feature_stride"]
    width = math.ceil((r[3] - r[0]) / v[0])
    height = math.ceil((r[4] - r[1]) / v[1])
    x = np.linspace(r[0] + v[0], r[3] - v[0], width // s)
    y = np.linspace(r[1] + v[1], r[4] - v[1], height // s)
    cx, cy = np.meshgrid(x, y)
    n = det["anchor_number"]
    out = np.zeros(cx.shape + (n, 7))
    out[..., 0] = cx[..., None]
    out[..., 1] = cy[..., None]
    out[..., 2] = -1.0
    out[..., 3], out[..., 4], out[..., 5] = a["h"], a["w"], a["l"]
    for k, yaw in enumerate(a["r"]):
        out[..., k, 6] = math.radians(yaw)
    return torch.from_numpy(out).float()


def limit_period(val, offset, period):
    return val - torch.floor(val / period + offset) * period


def decode(reg, anchor):
    """reg [7A, H, W] -> boxes [H*W*A, 7] (HEAL's delta_to_boxes3d), f32."""
    a = anchor.reshape(-1, 7)
    d = reg.permute(1, 2, 0).reshape(-1, 7)
    diag = torch.sqrt(a[:, 4] ** 2 + a[:, 5] ** 2)
    boxes = torch.empty_like(d)
    boxes[:, 0] = d[:, 0] * diag + a[:, 0]
    boxes[:, 1] = d[:, 1] * diag + a[:, 1]
    boxes[:, 2] = d[:, 2] * a[:, 3] + a[:, 2]
    boxes[:, 3:6] = torch.exp(d[:, 3:6]) * a[:, 3:6]
    boxes[:, 6] = d[:, 6] + a[:, 6]
    return boxes


def corners(boxes):
    """[K, 7] (x, y, z, h, w, l, yaw) -> [K, 8, 3]: (+-l/2, +-w/2, +-h/2) in HEAL's corner
    order, turned by yaw about z, plus the centre."""
    signs = torch.tensor([[1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, -1],
                          [1, -1, 1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1]], dtype=boxes.dtype) / 2
    size = torch.stack([boxes[:, 5], boxes[:, 4], boxes[:, 3]], dim=1)   # l, w, h
    local = signs[None] * size[:, None, :]
    c, s = torch.cos(boxes[:, 6])[:, None], torch.sin(boxes[:, 6])[:, None]
    x = local[..., 0] * c - local[..., 1] * s
    y = local[..., 0] * s + local[..., 1] * c
    return torch.stack([x, y, local[..., 2]], dim=-1) + boxes[:, None, :3]


def polygon(corner):
    return Polygon([(float(corner[i, 0]), float(corner[i, 1])) for i in range(4)])


def iou(p, q):
    return p.intersection(q).area / p.union(q).area


def nms(corner, scores, threshold):
    """Indices kept, best first: greedy over the best NMS_TOP, suppressing IoU > threshold.
    Ties in score keep the lower index first (a stable descending sort)."""
    order = [int(i) for i in torch.argsort(-scores, stable=True)[:NMS_TOP]]
    polys = [polygon(c) for c in corner]
    pick = []
    while order:
        i = order.pop(0)
        pick.append(i)
        # HEAL compares f32 IoUs with the threshold as an f32 array would
        order = [j for j in order if not np.float32(iou(polys[i], polys[j])) > np.float32(threshold)]
    return pick


def postprocess(cfg, out):
    """The heads' maps (out["cls"], ["reg"], ["dir"]) -> boxes [D, 7] and scores [D], by
    descending score (HEAL's VoxelPostprocessor.post_process at batch 1, one agent: the ego)."""
    det = cfg["detection"]
    anchor = anchors(cfg)
    prob = torch.sigmoid(out["cls"].permute(1, 2, 0).reshape(-1))
    boxes = decode(out["reg"], anchor)
    keep = prob > det["score_threshold"]
    boxes, scores = boxes[keep], prob[keep]
    empty = (torch.zeros(0, 7), torch.zeros(0))
    if len(boxes) == 0:
        return empty
    dargs = det["dir_args"]
    bins = dargs["num_bins"]
    dir_cls = out["dir"].permute(1, 2, 0).reshape(-1, bins)[keep]
    label = torch.argmax(dir_cls, dim=-1)          # the first maximum on ties
    period = 2 * np.pi / bins
    rot = limit_period(boxes[:, 6] - dargs["dir_offset"], 0, period)
    boxes[:, 6] = rot + dargs["dir_offset"] + period * label.to(boxes.dtype)
    boxes[:, 6] = limit_period(boxes[:, 6], 0.5, 2 * np.pi)
    c = corners(boxes)
    ext_x = c[:, :, 0].max(1).values - c[:, :, 0].min(1).values
    ext_y = c[:, :, 1].max(1).values - c[:, :, 1].min(1).values
    ok = (ext_x <= MAX_EXTENT) & (ext_y <= MAX_EXTENT) & (ext_y != 0)
    ok &= (c[:, :, 2].min(1).values >= Z_RANGE[0]) & (c[:, :, 2].max(1).values <= Z_RANGE[1])
    boxes, scores, c = boxes[ok], scores[ok], c[ok]
    if len(boxes) == 0:
        return empty
    pick = nms(c, scores, det["nms_thresh"])
    boxes, scores, c = boxes[pick], scores[pick], c[pick]
    # HEAL compares the f32 corners with the range as f64 (numpy promotes its list)
    g = det["gt_range"]
    cd = c.double()
    lo, hi = torch.tensor(g[:3], dtype=torch.float64), torch.tensor(g[3:], dtype=torch.float64)
    inside = ((cd >= lo) & (cd <= hi)).all(dim=2).all(dim=1)
    return boxes[inside], scores[inside]


def ground_truth(cfg, gt_boxes):
    """The truth boxes the evaluation counts: all 8 corners inside gt_range in x and y (no z
    test, unlike the predictions)."""
    if len(gt_boxes) == 0:
        return gt_boxes
    g = cfg["detection"]["gt_range"]
    c = corners(gt_boxes)
    inside = ((c[..., 0] >= g[0]) & (c[..., 0] <= g[3]) & (c[..., 1] >= g[1]) & (c[..., 1] <= g[4])).all(dim=1)
    return gt_boxes[inside]


class APAccumulator:
    """OpenCOOD's caluclate_tp_fp per frame and calculate_ap over the frames, per threshold."""

    def __init__(self, thresholds=AP_THRESHOLDS):
        self.stat = {t: {"score": [], "tp": [], "fp": [], "gt": 0} for t in thresholds}

    def add(self, boxes, scores, gt_boxes):
        det = [polygon(c) for c in corners(boxes)] if len(boxes) else []
        truth = [polygon(c) for c in corners(gt_boxes)] if len(gt_boxes) else []
        order = np.argsort(-scores.numpy(), kind="stable") if len(boxes) else []
        for t, st in self.stat.items():
            st["gt"] += len(truth)
            remaining = list(truth)
            for i in order:
                ious = np.array([iou(det[i], g) for g in remaining], dtype=np.float32)
                if not remaining or ious.max() < t:
                    st["tp"].append(0)
                    st["fp"].append(1)
                else:
                    st["tp"].append(1)
                    st["fp"].append(0)
                    remaining.pop(int(np.argmax(ious)))
                st["score"].append(float(scores[i]))

    def ap(self, t):
        st = self.stat[t]
        if st["gt"] == 0:
            return None
        order = np.argsort(-np.array(st["score"]), kind="stable")
        tp = np.cumsum(np.array(st["tp"], dtype=np.int64)[order]).tolist()
        fp = np.cumsum(np.array(st["fp"], dtype=np.int64)[order]).tolist()
        rec = [k / st["gt"] for k in tp]
        prec = [k / (k + f) for k, f in zip(tp, fp)]
        return voc_ap(rec, prec)


def voc_ap(rec, prec):
    """VOC all-point AP: precision made monotone from the right, summed over recall steps."""
    mrec = [0.0] + list(rec) + [1.0]
    mpre = [0.0] + list(prec) + [0.0]
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    return sum((mrec[i] - mrec[i - 1]) * mpre[i] for i in range(1, len(mrec)) if mrec[i] != mrec[i - 1])
