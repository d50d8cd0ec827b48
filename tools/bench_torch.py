"""PyTorch side of the benchmarks: the same model, weights and scenes as the engine, through the
reference (float32, eager, 2 threads), timed per stage and end to end; with --engine JSON it also
prints engine/PyTorch ratios from the engine bench's output.

  cargo bench --bench engine -- --json target/bench-engine.json
  tools/.venv/bin/python tools/bench_torch.py --engine target/bench-engine.json

(`tools/bench.sh` runs both.) The LiDAR track:

  cargo bench --bench engine -- --lidar --json target/bench-lidar.json
  tools/.venv/bin/python tools/bench_torch.py --lidar --engine target/bench-lidar.json
"""
import argparse
import json
import os
import statistics
import sys
import time

import torch
from safetensors.torch import load_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from reference import geometry  # noqa: E402
from reference.comoe import comoe_fusion  # noqa: E402
from reference.model import CoBEVMoE  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_model(path):
    with open(path, "rb") as f:
        header_len = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(header_len))
    cfg = json.loads(header["__metadata__"]["config"])
    model = CoBEVMoE(cfg)
    state = {k: v.to(torch.float32) if v.is_floating_point() else v for k, v in load_file(path).items()}
    model.load_state_dict(state, strict=False)
    return model.eval(), cfg


def load_scene(path):
    t = load_file(path)
    return t["features"].to(torch.float32), t.get("poses"), t.get("transforms")


def clock(device):
    """Wall time after the device has finished what it was given (CUDA runs asynchronously)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


def stages(model, features, poses, transforms, device=torch.device("cpu")):
    """One frame, stage by stage (the reference's forward, split so each stage can be timed).
    The warp stage (geometry and the warp itself) runs on the CPU and hands its maps to
    `device`; on a GPU that stage is small next to the rest (on the CPU it is all there is)."""
    cfg = model.cfg
    times = {}
    t0 = clock(device)
    slots = cfg["max_cav"]
    _, c, h, w = features.shape
    tr = geometry.agent_transforms(poses.double()) if transforms is None else transforms.double()
    kept, _ = geometry.select_agents(tr, cfg["com_range"], slots)
    x = torch.zeros(slots, c, h, w)
    x[:len(kept)] = features[kept]
    t = torch.eye(4, dtype=torch.float64).repeat(slots, 1, 1)
    t[:len(kept)] = tr[kept]
    cav = torch.zeros(slots)
    cav[:len(kept)] = 1
    cell = cfg["sttf"]["resolution"] * cfg["sttf"]["downsample_rate"]
    aff = torch.stack([geometry.sttf_affine(t[i], h, w, cell) for i in range(slots)]).float()
    faff = torch.stack([geometry.sttf_affine(t[i], w, h, cell) for i in range(slots)]).float()
    warped = geometry.sttf_warp(x, faff).to(device)
    mask = geometry.roi_mask(aff, cav, h, w, torch.float32).to(device)
    cav = cav.to(device)
    t1 = clock(device)
    f_c = model.fusion_net(warped, mask)
    t2 = clock(device)
    if model.comoe is not None:  # CoMoE and FusionModule together: the "comoe" stage
        fused = comoe_fusion(model.comoe, model.fusion_module, warped, cav, f_c, diagnostics=False)["fused"]
    else:
        fused = f_c
    t3 = clock(device)
    y = model.decoder(fused[None])
    for name, logits in model.seg_head(y).items():
        logits[0].softmax(dim=0)
        logits[0].argmax(dim=0)
    t4 = clock(device)
    times.update(warp=t1 - t0, swap_fusion=t2 - t1, comoe=t3 - t2, decoder=t4 - t3, total=t4 - t0)
    return times


def bench(model, scene, reps, device):
    with torch.no_grad():
        stages(model, *scene, device)  # warm-up
        runs = [stages(model, *scene, device) for _ in range(reps)]
    return {k: statistics.median(r[k] for r in runs) * 1e3 for k in runs[0]}


def scene_with_agents(path, agents):
    features, poses, transforms = load_scene(path)
    n = features.shape[0]
    idx = [i % n for i in range(agents)]
    f = features[idx].clone()
    p = poses[idx].clone() if poses is not None else None
    if p is not None:
        for i in range(n, agents):  # extra agents: copies shifted a few metres, within range
            p[i, 0] += 4.0 * i
    return f, p, None if p is not None else transforms[idx]


LIDAR_KEYS = ["voxels", "pillars", "backbone", "shrinker", "warp", "swap_fusion", "comoe", "heads", "postprocess"]


def lidar_frame(model, points, offsets, poses):
    """One LiDAR frame through the reference, stage by stage (float32 eager): host voxels, the
    PFN and scatter, backbone, shrinker (every agent), the warp, SwapFusion, CoMoE with the
    FusionModule, the heads, the post-processing."""
    import numpy as np
    from reference import detection
    from reference import lidar as ld
    cfg = model.cfg
    lid = cfg["lidar"]
    t = {k: 0.0 for k in LIDAR_KEYS}

    def tick(key, start):
        t[key] += time.perf_counter() - start
        return time.perf_counter()

    tr = geometry.agent_transforms(poses)
    kept, _ = geometry.select_agents(tr, cfg["com_range"], cfg["max_cav"], geometry.pose_distances(poses))
    maps = []
    for i in kept:
        s = time.perf_counter()
        pts = ld.remove_ego_points(points[offsets[i]:offsets[i + 1]], lid["ego_points_box"])
        f, c, n = ld.voxelize(pts, lid)
        s = tick("voxels", s)
        pf = model.encoder_m1.pillar_vfe(torch.from_numpy(f), torch.from_numpy(c), torch.from_numpy(n))
        canvas = ld.scatter(pf, torch.from_numpy(c), model.nx, model.ny)
        s = tick("pillars", s)
        up = model.backbone_m1(canvas[None])
        s = tick("backbone", s)
        maps.append(model.shrinker_m1(up)[0])
        tick("shrinker", s)
    s = time.perf_counter()
    slots = cfg["max_cav"]
    c, h, w = maps[0].shape
    x = torch.zeros(slots, c, h, w)
    x[:len(kept)] = torch.stack(maps)
    cav = torch.zeros(slots)
    cav[:len(kept)] = 1
    r = lid["lidar_range"]
    thetas = torch.zeros(slots, 2, 3, dtype=torch.float64)
    thetas[:, 0, 0] = thetas[:, 1, 1] = 1.0
    for k, i in enumerate(kept):
        thetas[k] = ld.pairwise_affine(torch.linalg.inv(tr[i]), r[4] - r[1], r[3] - r[0])
    warped = ld.warp(x, thetas)
    s = tick("warp", s)
    f_c = model.fusion_net(warped, cav[:, None, None].expand(slots, h, w).clone())
    s = tick("swap_fusion", s)
    fused = f_c
    if model.comoe is not None:
        fused = comoe_fusion(model.comoe, model.fusion_module, warped, cav, f_c, diagnostics=False)["fused"]
    s = tick("comoe", s)
    out = {"cls": model.cls_head(fused[None])[0], "reg": model.reg_head(fused[None])[0],
           "dir": model.dir_head(fused[None])[0]}
    s = tick("heads", s)
    detection.postprocess(cfg, out)
    tick("postprocess", s)
    t["total"] = sum(t.values())
    return t


def lidar_bench(reps, engine_json):
    from reference.lidar import LidarCoBEVMoE
    path = os.path.join(ROOT, "weights", "cobevmoe-dair-lidar.safetensors")
    with open(path, "rb") as f:
        cfg = json.loads(json.loads(f.read(int.from_bytes(f.read(8), "little")))["__metadata__"]["config"])
    model = LidarCoBEVMoE(cfg)
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in load_file(path).items()},
                          strict=False)
    model.eval()
    t = load_file(os.path.join(ROOT, "samples", "junction_lidar.scene.bin"))
    points, offsets, poses = t["points"].numpy(), [int(o) for o in t["point_offsets"]], t["poses"].double()
    with torch.no_grad():
        lidar_frame(model, points, offsets, poses)  # warm-up
        runs = [lidar_frame(model, points, offsets, poses) for _ in range(reps)]
    med = {k: statistics.median(r[k] for r in runs) * 1e3 for k in runs[0]}
    print(f"PyTorch {torch.__version__} eager, float32, {torch.get_num_threads()} threads; the LiDAR sample, "
          f"median of {reps} after a warm-up (ms):")
    for k, v in med.items():
        print(f"  {k:<12} {v:>10.1f}")
    if engine_json:
        e = json.load(open(engine_json))
        el = e["lidar"]
        torch_encoder = med["pillars"] + med["backbone"] + med["shrinker"]
        pairs = [("encoder (pillars, backbone, shrinker)", el.get("lidar_encoder"), torch_encoder),
                 ("warp", el.get("warp"), med["warp"]), ("swap_fusion", el.get("swap_fusion"), med["swap_fusion"]),
                 ("comoe", el.get("comoe"), med["comoe"]), ("heads", el.get("detection_head"), med["heads"]),
                 ("frame (wall)", el.get("frame"), med["total"])]
        print(f"\nengine ({e['adapter']}) against PyTorch, ms and ratio (below 1: the engine is faster):")
        for name, a, b in pairs:
            print(f"  {name:<40} {a:>10.1f} {b:>10.1f} {a / b:>8.2f}")
        print(f"  the encoder's convs: {e['encoder_gflop']:.1f} GFLOP: engine {e['encoder_gflop'] / el['lidar_encoder'] * 1e3:.1f} "
              f"GFLOP/s, PyTorch {e['encoder_gflop'] / torch_encoder * 1e3:.1f} GFLOP/s")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default=os.path.join(ROOT, "weights", "cobevmoe-opv2v.safetensors"))
    ap.add_argument("--scene", default=os.path.join(ROOT, "samples", "three_cars.scene.bin"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--device", default="cpu", help="cpu, or cuda for PyTorch CUDA eager beside a GPU run")
    ap.add_argument("--engine", help="the engine bench's JSON, for the ratio table")
    ap.add_argument("--json", help="also write this run's medians here")
    ap.add_argument("--encoder", action="store_true",
                    help="the camera encoder alone, per stage, one agent of 4 cameras at the model's size "
                         "(beside `cargo bench --bench engine -- --encoder`)")
    ap.add_argument("--compare", nargs=2, metavar=("ENGINE_GLOB", "TORCH_GLOB"),
                    help="no run: the table of interleaved rounds already written (see tools/bench.sh)")
    ap.add_argument("--lidar", action="store_true",
                    help="the LiDAR model on the LiDAR sample, per stage (beside `cargo bench --bench engine -- "
                         "--lidar --json J`; with --engine J the ratios)")
    a = ap.parse_args()
    if a.lidar:
        torch.set_num_threads(a.threads)
        lidar_bench(a.reps, a.engine)
        return
    if a.compare:
        compare(*a.compare)
        return
    torch.set_num_threads(a.threads)
    device = torch.device(a.device)
    model, _ = load_model(a.weights)
    if a.encoder:
        encoder_stages(model, a.reps)
        return
    model = model.to(device)
    results = {}
    for agents in (1, 3, 5):
        results[agents] = bench(model, scene_with_agents(a.scene, agents), a.reps, device)
    where = f"{a.threads} threads" if device.type == "cpu" else torch.cuda.get_device_name(device)
    print(f"PyTorch {torch.__version__} eager, float32, {where}, median of {a.reps} (ms):")
    keys = KEYS
    print("agents " + " ".join(f"{k:>12}" for k in keys))
    for agents, r in results.items():
        print(f"{agents:>6} " + " ".join(f"{r[k]:>12.1f}" for k in keys))
    if a.engine:
        with open(a.engine) as f:
            engine = json.load(f)
        print("\nengine / PyTorch time ratio (below 1: the engine is faster):")
        print("agents " + " ".join(f"{k:>12}" for k in keys))
        for agents, r in results.items():
            e = engine["frames"][str(agents)]
            print(f"{agents:>6} " + " ".join(f"{e[k] / r[k]:>12.2f}" for k in keys))
        print(f"(engine on: {engine['adapter']})")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"torch": torch.__version__, "threads": a.threads, "where": where,
                       "frames": {str(k): v for k, v in results.items()}}, f, indent=1)


def encoder_stages(model, reps):
    """The reference encoder (ResNet34 and FAX, float32 eager) on one agent's 4 random cameras,
    each stage timed alone on its own input (fastest of `reps`), named as the engine's bench
    names them."""
    enc, fax = model.encoder, model.fax
    cfg = enc.cfg
    h, w = cfg["image_height"], cfg["image_width"]
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(4, 3, h, w, generator=gen)
    eye = torch.eye(4).expand(1, 4, 4, 4).clone()
    k = torch.tensor([[300.0, 0, w / 2], [0, 300.0, h / 2], [0, 0, 1]]).expand(1, 4, 3, 3)
    times = {}

    def timed(name, fn, *args):
        best = float("inf")
        with torch.no_grad():
            for _ in range(reps):
                t = time.perf_counter()
                out = fn(*args)
                best = min(best, time.perf_counter() - t)
        times[name] = times.get(name, 0.0) + best * 1e3
        return out

    r = enc.encoder
    y = timed("resnet.conv1", lambda t: torch.relu(r.bn1(r.conv1(t))), x)
    y = timed("resnet.maxpool", lambda t: torch.nn.functional.max_pool2d(t, 3, 2, 1), y)
    levels = []
    for i in range(1, 5):
        y = timed(f"resnet.layer{i}", getattr(r, f"layer{i}"), y)
        levels.append(y)
    feats = [levels[i] for i in cfg["id_pick"]]
    i_inv = torch.linalg.inv(k)
    bev = fax.bev_embedding.learned_features[None]
    for i, cv in enumerate(fax.cross_views):
        world = getattr(fax.bev_embedding, f"grid{i}").to(torch.float32)
        f = feats[i][None]
        bev = timed(f"fax.{i}.cross_view", lambda b: cv(b, world, f, i_inv, eye), bev)
        bev = timed(f"fax.{i}.bottlenecks", fax.layers[i], bev)
        if i < len(fax.downsample_layers):
            bev = timed(f"fax.{i}.downsample", fax.downsample_layers[i], bev)
    timed("fax.self_attn", fax.self_attn, bev)
    print(f"PyTorch {torch.__version__} eager, float32, {torch.get_num_threads()} threads; "
          f"one agent's 4 cameras at {h} x {w}, ms per stage (fastest of {reps}):")
    for name, ms in times.items():
        print(f"{name:<32} {ms:>10.1f}")
    print(f"{'total':<32} {sum(times.values()):>10.1f}")
    # End to end: one agent of the sample camera scene through encode_scene (u8 images in, the
    # map out), fastest of `reps`.
    from reference.encoder import encode_scene
    t = load_file(os.path.join(ROOT, "samples", "three_cars_cameras.scene.bin"))
    imgs, intr, extr = t["images"][:1], t["intrinsics"][:1].float(), t["extrinsics"][:1].float()
    best = float("inf")
    with torch.no_grad():
        for _ in range(reps):
            start = time.perf_counter()
            encode_scene(enc, fax, imgs, intr, extr)
            best = min(best, time.perf_counter() - start)
    print(f"end to end, encode_scene of one agent: {best * 1e3:.1f} ms (fastest of {reps})")


# "comoe" is CoMoE and FusionModule together (every expert of the L slots is computed, as the
# released model does; no diagnostics).
KEYS = ["warp", "swap_fusion", "comoe", "decoder", "total"]


def compare(engine_glob, torch_glob):
    """Median over rounds of each side's per-round medians, and their ratio: rounds alternate
    between the two programs, so both see the same slow and quiet spells of a shared machine."""
    import glob
    sides = {}
    for name, pattern in (("engine", engine_glob), ("torch", torch_glob)):
        docs = [json.load(open(p)) for p in sorted(glob.glob(pattern))]
        if not docs:
            sys.exit(f"no files match {pattern}")
        sides[name] = docs
    rounds = min(len(sides["engine"]), len(sides["torch"]))
    med = {name: {agents: {k: statistics.median(d["frames"][agents][k] for d in docs)
                           for k in KEYS}
                  for agents in ("1", "3", "5")}
           for name, docs in sides.items()}
    t = sides["torch"][0]
    print(f"{rounds} interleaved rounds; per round the median of the frames; here the median of the rounds (ms)")
    print(f"engine on: {sides['engine'][0]['adapter']}; PyTorch {t['torch']} eager, float32, {t['where']}")
    print("agents side    " + " ".join(f"{k:>12}" for k in KEYS))
    for agents in ("1", "3", "5"):
        for name in ("engine", "torch"):
            print(f"{agents:>6} {name:<7}" + " ".join(f"{med[name][agents][k]:>12.1f}" for k in KEYS))
        print(f"{agents:>6} {'ratio':<7}" + " ".join(
            f"{med['engine'][agents][k] / med['torch'][agents][k]:>12.2f}" for k in KEYS))


if __name__ == "__main__":
    main()
