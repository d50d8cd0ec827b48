"""Write scene files (docs/numerics.md section 9): a safetensors container with format metadata.

The writer lays the header out itself (sorted keys, tensors in name order) so that the same
inputs always give the same bytes; the safetensors library orders metadata by hash.
"""
import json
import struct

import torch

_DTYPES = {torch.float32: "F32", torch.float16: "F16", torch.float64: "F64",
           torch.uint8: "U8", torch.int64: "I64", torch.int32: "I32"}


def write_safetensors(path, tensors, metadata=None):
    header = {}
    if metadata:
        header["__metadata__"] = {k: str(v) for k, v in sorted(metadata.items())}
    blobs, offset = [], 0
    for name in sorted(tensors):
        t = tensors[name].contiguous()
        data = t.numpy().tobytes() if t.dtype != torch.float16 else t.view(torch.int16).numpy().tobytes()
        header[name] = {"dtype": _DTYPES[t.dtype], "shape": list(t.shape), "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    text = json.dumps(header, separators=(",", ":"), sort_keys=False).encode()
    text += b" " * (-len(text) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for b in blobs:
            f.write(b)


def save_scene(path, features=None, poses=None, transforms=None, gt_dynamic=None, gt_static=None,
               dtype=torch.float32, images=None, intrinsics=None, extrinsics=None, points=None,
               point_offsets=None, gt_boxes=None):
    """`dtype` is the features' storage type, f32 or f16 (docs/numerics.md section 9). Camera
    input instead of features: images [N, M, H, W, 3] u8 RGB, intrinsics [N, M, 3, 3] and
    extrinsics [N, M, 4, 4] (camera to vehicle), both stored f64. LiDAR input (section 10):
    points [P, 4] f32 (x, y, z, intensity; each agent in its own lidar frame, agents one after
    another), point_offsets [N + 1] i64, and optionally gt_boxes [K, 7] f32 (x, y, z, h, w, l,
    yaw in the ego frame)."""
    if dtype not in (torch.float32, torch.float16):
        raise ValueError(f"scene features are f32 or f16, not {dtype}")
    if sum(x is not None for x in (features, images, points)) != 1:
        raise ValueError("a scene holds features, camera images or points, one of them")
    if (points is None) != (point_offsets is None):
        raise ValueError("points and point_offsets go together")
    if features is not None:
        tensors = {"features": features.to(dtype)}
    elif points is not None:
        tensors = {"points": torch.as_tensor(points).to(torch.float32),
                   "point_offsets": torch.as_tensor(point_offsets).to(torch.int64)}
        if gt_boxes is not None:
            tensors["gt_boxes"] = torch.as_tensor(gt_boxes).to(torch.float32)
    else:
        tensors = {"images": images.to(torch.uint8), "intrinsics": intrinsics.to(torch.float64),
                   "extrinsics": extrinsics.to(torch.float64)}
    if poses is not None:
        tensors["poses"] = poses.to(torch.float32)
    if transforms is not None:
        tensors["transforms"] = transforms.to(torch.float32)
    if gt_dynamic is not None:
        tensors["gt_dynamic"] = gt_dynamic.to(torch.uint8)
    if gt_static is not None:
        tensors["gt_static"] = gt_static.to(torch.uint8)
    write_safetensors(path, tensors, {"format": "cobevmoe-scene", "version": "1"})
