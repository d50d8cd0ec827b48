"""Regenerate every generated artefact in one go, deterministically:

  weights/cobevmoe-opv2v.safetensors   the default model (full OPV2V config, f16)
  tests/golden/tiny.safetensors        the tiny test model (f32)
  tests/golden/<case>.scene.bin        golden scenes
  tests/golden/<case>.expected.safetensors   the reference's tensors at every stage
  samples/three_cars.scene.bin         the sample scene of the README's first command
  fuzz/micro.safetensors, fuzz/corpus/*  the fuzz targets' model and seed inputs

Run from the repository root:  tools/.venv/bin/python tools/regenerate.py
"""
import json
import math
import os
import sys

import torch


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from reference.config import FULL, MICRO, TINY  # noqa: E402
from reference.weights import load_rounded, save_model, seeded_model  # noqa: E402
from scene import save_scene, write_safetensors  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GOLDEN = os.path.join(ROOT, "tests", "golden")
WEIGHTS = os.path.join(ROOT, "weights")


def around(ego, offsets):
    """Poses of agents at (forward, left, yaw) offsets from the ego, in world coordinates."""
    ex, ey, ez, er, eyaw, ep = ego
    poses = [list(ego)]
    c, s = math.cos(math.radians(eyaw)), math.sin(math.radians(eyaw))
    for fwd, left, yaw in offsets:
        poses.append([ex + c * fwd - s * left, ey + s * fwd + c * left, ez, 0.0, eyaw + yaw, 0.0])
    return torch.tensor(poses, dtype=torch.float64)


def features(gen, n, c, h, w):
    """Agent maps in [-1, 1] plus a per-agent, per-channel offset: like real BEV features, each
    agent's pooled vector z_k differs, so its generated expert does too."""
    noise = torch.rand(n, c, h, w, generator=gen, dtype=torch.float64) * 2 - 1
    offset = torch.rand(n, c, 1, 1, generator=gen, dtype=torch.float64) * 2 - 1
    return (noise + offset).to(torch.float32)


def ground_truth(gen, size, classes):
    return torch.randint(0, classes, (size, size), generator=gen, dtype=torch.int64).to(torch.uint8)


def drawn_ground_truth(size):
    """A readable BEV layout for the sample: a crossroads with lane markings and a few cars."""
    static = torch.zeros(size, size, dtype=torch.uint8)
    dynamic = torch.zeros(size, size, dtype=torch.uint8)
    mid, half = size // 2, size // 10
    static[mid - half:mid + half, :] = 1
    static[:, mid - half:mid + half] = 1
    for k in range(0, size, 12):
        static[mid, k:k + 6] = 2
        static[k:k + 6, mid] = 2
    for r, c in [(mid - half // 2, size // 5), (mid + half // 2, 3 * size // 4), (size // 6, mid + half // 2)]:
        dynamic[r - 3:r + 3, c - 6:c + 6] = 1
    return dynamic, static


def expected(model, scene):
    with torch.no_grad():
        out = model(scene["features"].to(torch.float64),
                    poses=scene.get("poses"), transforms=scene.get("transforms"))
    keep = ["warped", "roi_mask", "f_c", "gate", "experts", "f_res", "fused", "transforms",
            "dynamic_logits", "dynamic_prob", "static_logits", "static_prob"]
    t = {k: out[k].to(torch.float32).contiguous() for k in keep if k in out}
    for k in ["dynamic_map", "static_map"]:
        if k in out:
            t[k] = out[k].contiguous()
    for k in ["pcd", "deml"]:
        if k in out:
            t[k] = out[k].reshape(1).to(torch.float32)
    t["kept"] = torch.tensor(out["kept"], dtype=torch.int64)
    meta = {"dropped": json.dumps(out["dropped"])}
    return t, meta


def write_case(model, cfg, name, scene):
    scene_path = os.path.join(GOLDEN, f"{name}.scene.bin")
    save_scene(scene_path, **scene)
    tensors, meta = expected(model, scene)
    write_safetensors(os.path.join(GOLDEN, f"{name}.expected.safetensors"), tensors, meta)
    print(f"{name}: kept {tensors['kept'].tolist()}, dropped {meta['dropped']}")


def main():
    torch.set_num_threads(1)  # one reduction order, so two runs give identical bytes
    fuzz_seeds()
    os.makedirs(GOLDEN, exist_ok=True)
    os.makedirs(WEIGHTS, exist_ok=True)

    tiny = seeded_model(TINY, 1)
    save_model(tiny, TINY, os.path.join(GOLDEN, "tiny.safetensors"), torch.float32)
    tiny = tiny.double()
    c, (h, w) = TINY["fax_fusion"]["input_dim"], TINY["bev_shape"]
    out_size = h * 2 ** TINY["decoder"]["num_layer"]
    gen = torch.Generator().manual_seed(7)
    ego = [120.0, -40.0, 1.7, 0.0, 20.0, 0.0]
    cases = {
        "tiny_ego_only": dict(features=features(gen, 1, c, h, w), poses=around(ego, [])),
        "tiny_rot30": dict(features=features(gen, 2, c, h, w), poses=around(ego, [(10.0, -6.0, 30.0)]),
                           gt_dynamic=ground_truth(gen, out_size, 2), gt_static=ground_truth(gen, out_size, 3)),
        "tiny_rot90_135_edge": dict(features=features(gen, 3, c, h, w),
                                    poses=around(ego, [(40.0, 5.0, 90.0), (-12.5, 30.0, 135.0)])),
        # Five agents for three slots: one beyond com_range, then the nearest two of the rest.
        "tiny_five_agents": dict(features=features(gen, 5, c, h, w),
                                 poses=around(ego, [(80.0, 0.0, 0.0), (20.0, 3.0, 30.0),
                                                    (6.25, -3.125, 90.0), (-30.0, 10.0, 135.0)])),
        # Transforms given directly; two agents in three slots (one padded).
        "tiny_transforms_padded": dict(features=features(gen, 2, c, h, w),
                                       transforms=torch.stack([torch.eye(4, dtype=torch.float64),
                                                               torch.tensor([[math.cos(math.radians(135)), -math.sin(math.radians(135)), 0, -9.375],
                                                                             [math.sin(math.radians(135)), math.cos(math.radians(135)), 0, 15.625],
                                                                             [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)])),
    }
    for name, scene in cases.items():
        write_case(tiny, TINY, name, scene)

    full = seeded_model(FULL, 2)
    save_model(full, FULL, os.path.join(WEIGHTS, "cobevmoe-opv2v.safetensors"), torch.float16)
    # The golden sees exactly the weights the f16 file holds.
    full = load_rounded(full, torch.float16).double()
    c, (h, w) = FULL["fax_fusion"]["input_dim"], FULL["bev_shape"]
    out_size = h * 2 ** FULL["decoder"]["num_layer"]
    gen = torch.Generator().manual_seed(8)
    ego = [-35.0, 210.0, 1.9, 0.0, -110.0, 0.0]
    write_case(full, FULL, "full_three_agents", dict(
        features=features(gen, 3, c, h, w), poses=around(ego, [(15.0, -4.0, 30.0), (-25.0, 35.0, 135.0)]),
        gt_dynamic=ground_truth(gen, out_size, 2), gt_static=ground_truth(gen, out_size, 3)))

    # The sample: three cars at a crossroads, one more beyond range (it is dropped and reported).
    os.makedirs(os.path.join(ROOT, "samples"), exist_ok=True)
    gt_dynamic, gt_static = drawn_ground_truth(out_size)
    save_scene(os.path.join(ROOT, "samples", "three_cars.scene.bin"), features(gen, 4, c, h, w),
               poses=around(ego, [(12.0, 3.5, 0.0), (-20.0, -3.5, 180.0), (95.0, 0.0, 90.0)]),
               gt_dynamic=gt_dynamic, gt_static=gt_static)


def fuzz_seeds():
    """Small valid inputs for the fuzz targets to mutate, and the micro model they check against."""
    fuzz = os.path.join(ROOT, "fuzz")
    for d in ("corpus/scene", "corpus/weights"):
        os.makedirs(os.path.join(fuzz, d), exist_ok=True)
    micro = seeded_model(MICRO, 3)
    save_model(micro, MICRO, os.path.join(fuzz, "micro.safetensors"), torch.float32)
    save_model(micro, MICRO, os.path.join(fuzz, "corpus", "weights", "micro_f16.safetensors"), torch.float16)
    gen = torch.Generator().manual_seed(9)
    c, (h, w) = MICRO["fax_fusion"]["input_dim"], MICRO["bev_shape"]
    scene_dir = os.path.join(fuzz, "corpus", "scene")
    save_scene(os.path.join(scene_dir, "poses.bin"), features(gen, 2, c, h, w),
               poses=around([10.0, 5.0, 0.0, 0.0, 45.0, 0.0], [(5.0, 1.0, 30.0)]))
    save_scene(os.path.join(scene_dir, "three_agents_one_far.bin"), features(gen, 3, c, h, w),
               poses=around([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [(3.0, 0.0, 90.0), (300.0, 0.0, 0.0)]))
    out = h * 2 ** MICRO["decoder"]["num_layer"]
    save_scene(os.path.join(scene_dir, "transforms_gt.bin"), features(gen, 2, c, h, w),
               transforms=torch.stack([torch.eye(4, dtype=torch.float64), torch.eye(4, dtype=torch.float64)]),
               gt_dynamic=ground_truth(gen, out, 2), gt_static=ground_truth(gen, out, 3))


if __name__ == "__main__":
    main()
