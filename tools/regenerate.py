"""Regenerate every generated artefact in one go, deterministically:

  weights/cobevmoe-opv2v.safetensors   the seeded model at the full OPV2V config (f16), made
                                       through tools/convert.py from a checkpoint and config.yaml
                                       (the trained default, cobevmoe-world, comes from train.py)
  tests/golden/tiny.safetensors        the tiny test model (f32)
  tests/golden/tiny_static.safetensors the tiny model's static-pool variant (f32)
  tests/golden/tiny_compress.safetensors the tiny model with the NaiveCompressor (f32), made
                                       through tools/convert.py from a checkpoint and config.yaml
  tests/golden/<case>.scene.bin        golden scenes
  tests/golden/<case>.expected.safetensors   the reference's tensors at every stage
  samples/three_cars.scene.bin         the seeded model's features sample
  fuzz/micro.safetensors, fuzz/corpus/*  the fuzz targets' model and seed inputs

Run from the repository root:  tools/.venv/bin/python tools/regenerate.py
"""
import json
import math
import struct
import os
import sys
import tempfile

import torch
import yaml
from safetensors.torch import load_file


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import camera_goldens  # noqa: E402
import convert  # noqa: E402
from reference.config import ENCODER_OPV2V, FAX_OPV2V, FULL, MICRO, TINY, TINY_COMPRESS, TINY_STATIC  # noqa: E402
from reference.weights import load_rounded, save_model, seeded_model, state_for_export  # noqa: E402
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


# The expected tensors per case. Tiny models: every stage. Full model: what the engine outputs
# (and F_c, F_res) but not the per-slot maps and logits, which would make the files large.
TINY_KEEP = ["warped", "roi_mask", "f_c", "gate", "experts", "f_res", "se_weights", "fused",
             "transforms", "dynamic_logits", "dynamic_prob", "static_logits", "static_prob"]
# Full-size cases are big: what every one is tested on, and the rest in full_agents_3 only.
FULL_KEEP = ["gate", "se_weights", "fused", "transforms", "dynamic_prob", "static_prob"]

# Files earlier versions wrote that no longer exist.
OBSOLETE = ["full_three_agents.scene.bin", "full_three_agents.expected.safetensors"]


def expected(model, scene, keep):
    with torch.no_grad():
        out = model(scene["features"].to(torch.float64),
                    poses=scene.get("poses"), transforms=scene.get("transforms"))
    t = {k: out[k].to(torch.float32).contiguous() for k in keep if k in out}
    for k in ["dynamic_map", "static_map"]:
        if k in out:
            t[k] = out[k].contiguous()
    for k in ["pcd", "deml"]:
        if k in out:
            t[k] = out[k].reshape(1).to(torch.float32)
    t["kept"] = torch.tensor(out["kept"], dtype=torch.int64)
    meta = {"dropped": json.dumps(out["dropped"])}
    return t, meta, out


def write_case(model, name, scene, keep=TINY_KEEP, dtype=torch.float32):
    """The scene file and the reference's tensors for it. With f16 storage the reference reads
    the features as the file holds them."""
    if dtype != torch.float32:
        scene = dict(scene, features=scene["features"].to(dtype).to(torch.float32))
    tensors, meta, out = expected(model, scene, keep)
    check_case(name, out)
    save_scene(os.path.join(GOLDEN, f"{name}.scene.bin"), dtype=dtype, **scene)
    write_safetensors(os.path.join(GOLDEN, f"{name}.expected.safetensors"), tensors, meta)
    gate = ", ".join(f"{v:.4f}" for v in out["gate"].tolist())
    print(f"{name}: kept {tensors['kept'].tolist()}, dropped {meta['dropped']}, gate [{gate}], "
          f"pcd {float(out['pcd']):.6f}, deml {float(out['deml']):.6f}")


def check_case(name, out):
    """What makes a golden case worth having: the class maps vary over the map, the gate does not
    weigh the real slots alike, and the experts differ."""
    for k in ("dynamic_map", "static_map"):
        if k in out and int(out[k].unique().numel()) < 2:
            raise SystemExit(f"{name}: {k} is constant; change the seeds")
    real = int(out["cav_mask"].sum())
    gate = out["gate"][:real]
    if real > 1 and float(gate.max() - gate.min()) < 1e-3:
        raise SystemExit(f"{name}: the gate weighs the real slots alike; change the seeds")
    e = out["experts_all"]
    if any(torch.allclose(e[i], e[j]) for i in range(len(e)) for j in range(i + 1, len(e))):
        raise SystemExit(f"{name}: two experts are equal; change the seeds")


def tiny_cases():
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
        write_case(tiny, name, scene)


def tiny_static_cases():
    """The tiny model's other CoMoE branches (static pooling, zero padding, no residual, padded
    slots with a non-zero gate weight, an SE width of 42)."""
    model = seeded_model(TINY_STATIC, 12)
    save_model(model, TINY_STATIC, os.path.join(GOLDEN, "tiny_static.safetensors"), torch.float32)
    model = model.double()
    c, (h, w) = TINY_STATIC["fax_fusion"]["input_dim"], TINY_STATIC["bev_shape"]
    out_size = h * 2 ** TINY_STATIC["decoder"]["num_layer"]
    gen = torch.Generator().manual_seed(10)
    ego = [120.0, -40.0, 1.7, 0.0, 20.0, 0.0]
    write_case(model, "tiny_static_rot30", dict(
        features=features(gen, 2, c, h, w), poses=around(ego, [(10.0, -6.0, 30.0)]),
        gt_dynamic=ground_truth(gen, out_size, 2), gt_static=ground_truth(gen, out_size, 3)))
    write_case(model, "tiny_static_five_agents", dict(
        features=features(gen, 5, c, h, w),
        poses=around(ego, [(80.0, 0.0, 0.0), (20.0, 3.0, 30.0), (6.25, -3.125, 90.0), (-30.0, 10.0, 135.0)])))


# What the compression goldens keep: the common stages, the compressor's two maps, and the
# class probabilities (not the logits: the files stay under 1 MB).
COMPRESS_KEEP = ["compressed", "restored", "warped", "roi_mask", "f_c", "gate", "experts", "f_res",
                 "se_weights", "fused", "transforms", "dynamic_prob", "static_prob"]


def converted(model, cfg, path):
    """`model` saved as the official trainer saves a checkpoint, with its config.yaml, and made
    into `path` by tools/convert.py (f32): the converter's own path to the file."""
    with tempfile.TemporaryDirectory() as d:
        ckpt, hyp = os.path.join(d, "net_epoch_bestval.pth"), os.path.join(d, "config.yaml")
        torch.save(model.state_dict(), ckpt)
        with open(hyp, "w") as f:
            yaml.safe_dump(convert.official_hypes(cfg), f, sort_keys=False)
        if convert.main([ckpt, hyp, path]) != 0:
            raise SystemExit(f"convert refused {os.path.basename(path)}")
    with open(path, "rb") as f:
        header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
    if json.loads(header["__metadata__"]["config"]) != cfg:
        raise SystemExit(f"the converted config of {os.path.basename(path)} differs from the model's")


def compression_cases():
    """The tiny model with the NaiveCompressor (ratio 4), converted from a checkpoint: a padded
    slot (two agents in three) and five agents for three slots (one beyond range)."""
    model = seeded_model(TINY_COMPRESS, 21)
    converted(model, TINY_COMPRESS, os.path.join(GOLDEN, "tiny_compress.safetensors"))
    model = model.double()
    c, (h, w) = TINY_COMPRESS["fax_fusion"]["input_dim"], TINY_COMPRESS["bev_shape"]
    out_size = h * 2 ** TINY_COMPRESS["decoder"]["num_layer"]
    gen = torch.Generator().manual_seed(22)
    ego = [120.0, -40.0, 1.7, 0.0, 20.0, 0.0]
    write_case(model, "tiny_compress_rot30", dict(
        features=features(gen, 2, c, h, w), poses=around(ego, [(10.0, -6.0, 30.0)]),
        gt_dynamic=ground_truth(gen, out_size, 2), gt_static=ground_truth(gen, out_size, 3)), COMPRESS_KEEP)
    write_case(model, "tiny_compress_five_agents", dict(
        features=features(gen, 5, c, h, w),
        poses=around(ego, [(80.0, 0.0, 0.0), (20.0, 3.0, 30.0), (6.25, -3.125, 90.0), (-30.0, 10.0, 135.0)])),
        COMPRESS_KEEP)


# The shipped model: the full OPV2V fusion path and the published camera encoder.
FULL_CAMERA = {**FULL, "encoder": ENCODER_OPV2V, "fax": FAX_OPV2V}


def full_model(path):
    """The seeded OPV2V-size model, made the way a user makes theirs: a checkpoint as the official
    trainer saves it and its config.yaml, through tools/convert.py with --f16. The fusion path
    is seeded as it always was (the full goldens' weights); the camera encoder has its own seed.
    Returns the reference model with exactly the file's (f16) weights, in f64."""
    fusion = seeded_model(FULL, 6)
    model = camera_goldens.sharpen(seeded_model(FULL_CAMERA, 16))
    state = dict(model.state_dict())
    state.update({k: v for k, v in fusion.state_dict().items()})
    model.load_state_dict(state)
    with tempfile.TemporaryDirectory() as d:
        ckpt, hyp = os.path.join(d, "net_epoch_bestval.pth"), os.path.join(d, "config.yaml")
        torch.save(model.state_dict(), ckpt)
        with open(hyp, "w") as f:
            yaml.safe_dump(convert.official_hypes(FULL_CAMERA), f, sort_keys=False)
        if convert.main([ckpt, hyp, path, "--f16"]) != 0:
            raise SystemExit("convert refused the full model")
    # The golden sees exactly the weights the f16 file holds.
    model = load_rounded(model, torch.float16)
    written = load_file(path)
    with open(path, "rb") as f:
        header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
    if json.loads(header["__metadata__"]["config"]) != FULL_CAMERA:
        raise SystemExit("the converted config differs from FULL_CAMERA")
    want = state_for_export(model, torch.float16)
    if set(written) != set(want) or any(not torch.equal(written[k], want[k]) for k in want):
        raise SystemExit("the converted tensors differ from the seeded model's")
    return model.double().eval()


def full_cases():
    full = full_model(os.path.join(WEIGHTS, "cobevmoe-opv2v.safetensors"))
    c, (h, w) = FULL["fax_fusion"]["input_dim"], FULL["bev_shape"]
    out_size = h * 2 ** FULL["decoder"]["num_layer"]
    gen = torch.Generator().manual_seed(13)
    ego = [-35.0, 210.0, 1.9, 0.0, -110.0, 0.0]
    # 1 to 5 agents in the 5 slots, all within com_range; rotations and offsets vary.
    offsets = {
        1: [],
        2: [(15.0, -4.0, 30.0)],
        3: [(15.0, -4.0, 30.0), (-25.0, 35.0, 135.0)],
        4: [(22.0, 6.5, -45.0), (-18.0, -20.0, 90.0), (41.0, 12.0, 180.0)],
        5: [(12.0, -3.0, 15.0), (-30.0, 8.0, -60.0), (5.0, 28.0, 120.0), (-45.0, -35.0, 200.0)],
    }
    for n, offs in offsets.items():
        scene = dict(features=features(gen, n, c, h, w), poses=around(ego, offs))
        keep = FULL_KEEP
        if n == 3:  # the fusion test feeds these to the engine, and it scores IoU
            keep = FULL_KEEP + ["warped", "roi_mask", "f_c", "f_res", "dynamic_logits", "static_logits"]
            scene.update(gt_dynamic=ground_truth(gen, out_size, 2), gt_static=ground_truth(gen, out_size, 3))
        write_case(full, f"full_agents_{n}", scene, keep, torch.float16)
    return out_size


def main():
    torch.set_num_threads(1)  # one reduction order, so two runs give identical bytes
    os.makedirs(GOLDEN, exist_ok=True)
    os.makedirs(WEIGHTS, exist_ok=True)
    for name in OBSOLETE:
        if os.path.exists(os.path.join(GOLDEN, name)):
            os.remove(os.path.join(GOLDEN, name))
    fuzz_seeds()
    tiny_cases()
    tiny_static_cases()
    compression_cases()
    out_size = full_cases()
    camera_goldens.main()  # after full_cases: it borrows the seeded model's ResNet

    # The sample: three cars at a crossroads, one more beyond range (it is dropped and reported).
    c, (h, w) = FULL["fax_fusion"]["input_dim"], FULL["bev_shape"]
    gen = torch.Generator().manual_seed(8)
    # The draws of the earlier full_three_agents case came first from this generator; making them
    # again keeps the sample's bytes as they were.
    features(gen, 3, c, h, w), ground_truth(gen, out_size, 2), ground_truth(gen, out_size, 3)
    ego = [-35.0, 210.0, 1.9, 0.0, -110.0, 0.0]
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
    hostile_seeds(micro, gen, scene_dir, os.path.join(fuzz, "corpus", "weights"))


def hostile_seeds(micro, gen, scene_dir, weights_dir):
    """Files a hostile user made (issue 13): each must be refused with its own message, or run
    with the fault reported; none may panic. The fuzz targets start from them too."""
    c, (h, w) = MICRO["fax_fusion"]["input_dim"], MICRO["bev_shape"]
    out = h * 2 ** MICRO["decoder"]["num_layer"]
    name = lambda n: os.path.join(scene_dir, f"hostile_{n}.bin")
    two = lambda: features(gen, 2, c, h, w)
    poses = around([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [(5.0, 1.0, 30.0)])
    huge = two()
    huge[1, 2, 3, 4] = 3e38
    save_scene(name("huge_feature"), huge, poses=poses)
    tilted = poses.clone()
    tilted[1, 5] = 90.0  # pitch
    save_scene(name("tilted"), two(), poses=tilted)
    save_scene(name("at_70_001m"), two(), poses=torch.tensor([[0.0] * 6, [70.001, 0, 0, 0, 0, 0]], dtype=torch.float64))
    gt = ground_truth(gen, out, 2)
    gt[3, 3] = 7
    save_scene(name("gt_class_7"), two(), poses=poses, gt_dynamic=gt)
    save_scene(name("trailing"), two(), poses=poses)
    with open(name("trailing"), "ab") as f:
        f.write(bytes(12))
    # A header that names `features` twice (the second entry points at the same bytes).
    save_scene(name("duplicate_features"), two(), poses=poses)
    with open(name("duplicate_features"), "rb") as f:
        data = f.read()
    n = struct.unpack("<Q", data[:8])[0]
    header = data[8:8 + n].decode().rstrip(" ")
    start = header.index('"features":')
    end = header.index("}", start) + 1
    doubled = (header[:end] + "," + header[start:]).encode()
    doubled += b" " * (-len(doubled) % 8)
    with open(name("duplicate_features"), "wb") as f:
        f.write(struct.pack("<Q", len(doubled)) + doubled + data[8 + n:])
    # Weights: a negative BatchNorm variance, com_range as a string, a tensor of the old dmoe.
    state = state_for_export(micro, torch.float32)
    bad_var = dict(state)
    bad_var["decoder.decoder.1.running_var"] = -torch.ones_like(state["decoder.decoder.1.running_var"])
    cfg = json.dumps(MICRO, sort_keys=True)
    write_safetensors(os.path.join(weights_dir, "hostile_negative_variance.safetensors"), bad_var, {"config": cfg})
    as_text = dict(MICRO, com_range="70")
    write_safetensors(os.path.join(weights_dir, "hostile_com_range_text.safetensors"), state,
                      {"config": json.dumps(as_text, sort_keys=True)})
    old = dict(state)
    old["dmoe.gate.weight"] = torch.zeros(MICRO["max_cav"], c)
    write_safetensors(os.path.join(weights_dir, "hostile_dmoe_tensor.safetensors"), old, {"config": cfg})


if __name__ == "__main__":
    main()
