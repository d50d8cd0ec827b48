"""The camera goldens (docs/numerics.md section 7), written into tests/golden/:

  tiny_camera.safetensors                 the tiny model with a camera encoder (f32), less its
                                          ResNet34: that is the seeded OPV2V-size model's (ResNet's
                                          weights do not depend on the image size, and 87 MB of
                                          f32 would not be a small golden); the tests take it
                                          from weights/cobevmoe-opv2v.safetensors
  tiny_camera_agents_<n>.scene.bin        camera scenes of 1 to 3 agents, 4 cameras each
  tiny_camera_agents_<n>.expected.safetensors   the reference's BEV maps, every stage of the
                                          encoder for the first agent, and the frame's outputs
  tiny_camera_resized.scene.bin / .expected      images not at the model's size
  full_camera_agents_<n>.expected.safetensors    the seeded model at its full configuration
                                          (four 512 x 512 images per agent) on the first n
                                          agents (1 to 3) of the sample camera scene
  samples/three_cars_cameras.scene.bin    the full-size goldens' input (one 9 MB file, not three)
  world_camera.expected.safetensors       the trained default model (weights/cobevmoe-world)
                                          on the README's camera sample (samples/
                                          world_cameras.scene.bin, a held-out town of tools/world)

Run from the repository root:  tools/.venv/bin/python tools/camera_goldens.py [--trained]
(`--trained`: only world_camera, after a new default model is shipped)
(tools/regenerate.py runs it too.)
"""
import json
import math
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from reference.config import ENCODER_OPV2V, FAX_OPV2V, FULL, TINY_CAMERA  # noqa: E402
from reference.model import CoBEVMoE  # noqa: E402
from reference.weights import save_model, seeded_model  # noqa: E402
from safetensors import safe_open  # noqa: E402
from safetensors.torch import load_file  # noqa: E402
from scene import save_scene, write_safetensors  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GOLDEN = os.path.join(ROOT, "tests", "golden")
SEEDED_MODEL = os.path.join(ROOT, "weights", "cobevmoe-opv2v.safetensors")  # seeded, full size
WORLD_MODEL = os.path.join(ROOT, "weights", "cobevmoe-world.safetensors")  # trained, the default
WORLD_SAMPLE = os.path.join(ROOT, "samples", "world_cameras.scene.bin")
RESNET = "encoder.encoder."


def cameras(n, m, height, width, gen):
    """Plausible calibrations: pinhole intrinsics for the image size (varied a little per
    camera), and camera-to-vehicle extrinsics of m cameras around the roof, the first facing
    forward (camera axes x right, y down, z forward; vehicle x forward, y left, z up)."""
    k = torch.zeros(n, m, 3, 3, dtype=torch.float64)
    e = torch.zeros(n, m, 4, 4, dtype=torch.float64)
    forward = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    for a in range(n):
        for c in range(m):
            jitter = lambda: float(torch.rand((), generator=gen, dtype=torch.float64)) * 0.1 - 0.05
            f = 0.6 * width * (1.0 + jitter())
            k[a, c] = torch.tensor([[f, 0.0, width / 2 * (1 + jitter())], [0.0, f, height / 2 * (1 + jitter())],
                                    [0.0, 0.0, 1.0]], dtype=torch.float64)
            yaw = 2 * math.pi * c / m + jitter()
            cy, sy = math.cos(yaw), math.sin(yaw)
            rz = torch.tensor([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
            e[a, c, :3, :3] = rz @ forward
            e[a, c, :3, 3] = rz @ torch.tensor([1.2 + jitter(), 0.1 * a, 1.7], dtype=torch.float64)
            e[a, c, 3, 3] = 1.0
    return k, e


def images(n, m, height, width, gen):
    """Smooth colour fields with noise: every channel and region of the image differs."""
    y = torch.linspace(0, 1, height, dtype=torch.float64)[:, None]
    x = torch.linspace(0, 1, width, dtype=torch.float64)[None, :]
    out = torch.zeros(n, m, height, width, 3, dtype=torch.float64)
    for a in range(n):
        for c in range(m):
            for ch in range(3):
                ph = torch.rand(2, generator=gen, dtype=torch.float64) * 6.28
                out[a, c, :, :, ch] = 127 + 80 * torch.sin(5 * x + ph[0] + ch) * torch.cos(4 * y + ph[1] + a)
    out += torch.rand(out.shape, generator=gen, dtype=torch.float64) * 40 - 20
    return out.clamp(0, 255).round().to(torch.uint8)


def poses(n):
    ego = [10.0, -20.0, 1.9, 0.0, 30.0, 0.0]
    out = [ego]
    for a in range(1, n):
        out.append([ego[0] + 9.0 * a, ego[1] - 4.0 * a, 1.9, 0.0, ego[4] + 25.0 * a, 0.0])
    return torch.tensor(out, dtype=torch.float64)


def write_case(model, name, n, size, gen, stages, inputs=None, scene_path=None):
    """The scene (unless `scene_path` is None with `inputs` given: the scene is written
    elsewhere) and the reference's tensors for it. `inputs`: (images, intrinsics, extrinsics,
    poses) to take the first n agents of, instead of drawing new ones."""
    m = 4
    if inputs is None:
        imgs, (k, e), p = images(n, m, *size, gen), cameras(n, m, *size, gen), poses(n)
    else:
        imgs, k, e, p = (t[:n] for t in inputs)
    trace = {}
    with torch.no_grad():
        out = model(images=imgs, intrinsics=k, extrinsics=e, poses=p, trace=trace)
    t = {"bev": out["bev"].to(torch.float32).contiguous()}
    for key in ["fused", "gate", "dynamic_prob", "static_prob"]:
        t[key] = out[key].to(torch.float32).contiguous()
    for key in ["dynamic_map", "static_map"]:
        t[key] = out[key].contiguous()
    if stages:
        # The first agent's stages, for finding which one a difference starts in.
        # (the per-level outputs only: the stages inside a level would triple the file)
        keep = lambda key: key in ("input", "fax.self_attn") or key.startswith("resnet.") or \
            key.split(".")[-1] in ("key", "value", "cross_view", "downsample")
        for key, v in trace.items():
            if not keep(key):
                continue
            first = v[:m] if key in ("input",) or key.startswith("resnet.") or v.shape[0] == n * m else v[:1]
            t[f"trace.{key}"] = first.to(torch.float32).contiguous()
    t["kept"] = torch.tensor(out["kept"], dtype=torch.int64)
    if inputs is None:
        save_scene(os.path.join(GOLDEN, f"{name}.scene.bin"), images=imgs, intrinsics=k, extrinsics=e, poses=p)
    write_safetensors(os.path.join(GOLDEN, f"{name}.expected.safetensors"), t,
                      {"dropped": json.dumps(out["dropped"])})
    bev = out["bev"]
    print(f"{name}: bev {tuple(bev.shape)} |max| {float(bev.abs().max()):.3f} std {float(bev.std()):.3f}, "
          f"gate {[round(v, 4) for v in out['gate'].tolist()]}")


def sharpen(model):
    """Seeded weights whose attention is not near-uniform: with plain He-uniform weights every
    FAX softmax is almost flat and the outputs hardly depend on the keys (so on the cameras'
    geometry), which no golden could then check. Queries and keys x3 (scores x9), and the BEV
    prior at 0.2 of its seeded scale so that each camera's positional embedding (unit length)
    weighs in its queries. Deterministic; applied before the weights are saved."""
    with torch.no_grad():
        for name, mod in model.named_modules():
            if name.startswith("fax.") and (name.endswith("to_q.1") or name.endswith("to_k.1")):
                mod.weight.mul_(3.0)
        qkv = model.fax.self_attn.to_qkv.weight
        d = qkv.shape[1]
        qkv[:2 * d].mul_(3.0)
        model.fax.bev_embedding.learned_features.mul_(0.2)
    return model


def seeded_full_model():
    """The reference model holding exactly the seeded model file's weights, in f64."""
    cfg = {**FULL, "encoder": ENCODER_OPV2V, "fax": FAX_OPV2V}
    with open(SEEDED_MODEL, "rb") as f:
        header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
    if json.loads(header["__metadata__"]["config"]) != cfg:
        raise SystemExit("the seeded model's config is not the full camera configuration")
    model = CoBEVMoE(cfg).double().eval()
    state = {k: v.to(torch.float64) for k, v in load_file(SEEDED_MODEL).items()}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if unexpected or any(not k.endswith("num_batches_tracked") for k in missing):
        raise SystemExit(f"the seeded model's tensors do not fit: missing {missing}, unexpected {unexpected}")
    return model


def trained_case():
    """The trained default model, in f64, on the README's camera sample: the reference's BEV
    maps and outputs for the engine to match (tests/camera_golden.rs)."""
    with open(WORLD_MODEL, "rb") as f:
        header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
    cfg = json.loads(header["__metadata__"]["config"])
    model = CoBEVMoE(cfg).double().eval()
    state = {k: v.to(torch.float64) for k, v in load_file(WORLD_MODEL).items()}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if unexpected or any(not k.endswith("num_batches_tracked") for k in missing):
        raise SystemExit(f"{WORLD_MODEL}: tensors do not fit: missing {missing}, unexpected {unexpected}")
    with safe_open(WORLD_SAMPLE, "pt") as f:
        s = {k: f.get_tensor(k) for k in f.keys()}
    n = s["images"].shape[0]
    inputs = (s["images"], s["intrinsics"], s["extrinsics"], s["poses"])
    write_case(model, "world_camera", n, None, None, stages=False, inputs=inputs)


def main():
    torch.set_num_threads(1)  # one reduction order, so two runs give identical bytes
    os.makedirs(GOLDEN, exist_ok=True)
    model = sharpen(seeded_model(TINY_CAMERA, 31))
    # The seeded model's ResNet34, as its file holds it (f16 values).
    resnet = {k: v.to(torch.float32) for k, v in load_file(SEEDED_MODEL).items() if k.startswith(RESNET)}
    state = model.state_dict()
    if set(resnet) != {k for k in state if k.startswith(RESNET) and not k.endswith("num_batches_tracked")}:
        raise SystemExit("the seeded model's ResNet tensors differ from the tiny camera model's")
    state.update(resnet)
    model.load_state_dict(state)
    path = os.path.join(GOLDEN, "tiny_camera.safetensors")
    save_model(model, TINY_CAMERA, path, torch.float32)
    # Written without the borrowed ResNet (the tests put the seeded model's back).
    kept = {k: v for k, v in load_file(path).items() if not k.startswith(RESNET)}
    with open(path, "rb") as f:
        header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
    write_safetensors(path, kept, header["__metadata__"])
    model = model.double().eval()
    gen = torch.Generator().manual_seed(32)
    size = (TINY_CAMERA["encoder"]["image_height"], TINY_CAMERA["encoder"]["image_width"])
    for n in (1, 2, 3):
        write_case(model, f"tiny_camera_agents_{n}", n, size, gen, stages=(n == 1))
    write_case(model, "tiny_camera_resized", 2, (48, 80), gen, stages=False)
    full = seeded_full_model()
    size = (ENCODER_OPV2V["image_height"], ENCODER_OPV2V["image_width"])
    gen = torch.Generator().manual_seed(33)
    inputs = (images(3, 4, *size, gen), *cameras(3, 4, *size, gen), poses(3))
    os.makedirs(os.path.join(ROOT, "samples"), exist_ok=True)
    save_scene(os.path.join(ROOT, "samples", "three_cars_cameras.scene.bin"), images=inputs[0],
               intrinsics=inputs[1], extrinsics=inputs[2], poses=inputs[3])
    for n in (1, 2, 3):
        write_case(full, f"full_camera_agents_{n}", n, size, gen, stages=False, inputs=inputs)
    trained_case()


if __name__ == "__main__":
    if sys.argv[1:] == ["--trained"]:  # only the trained model's case (after shipping a model)
        torch.set_num_threads(1)
        trained_case()
    else:
        main()
