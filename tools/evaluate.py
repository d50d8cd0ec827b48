"""The PyTorch reference's evaluation of a folder of scenes, beside `cobevmoe-infer --eval`.

  python tools/evaluate.py WEIGHTS.safetensors DIR [--agents K] [--pose-noise M,DEG] [--seed S]
                           [--json PATH] [--compare ENGINE.json]

Scores every scene file (*.bin) of DIR as the engine does (docs/numerics.md section 5: per-class
IoU per frame, a class absent from the prediction or the truth scoring 0, then the mean over
frames), with the same ablations drawn by the same generator (src/eval.rs, NoiseRng): the first
K agents, Gaussian noise on the collaborators' x, y (metres) and yaw (degrees). `--json` writes
the figures in the engine's layout; `--compare` checks the engine's JSON against them (every
mean within 1e-3, exit 1 otherwise).
"""
import argparse
import json
import math
import os
import sys

import torch
from safetensors import safe_open

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from reference.model import CoBEVMoE, iou_per_class  # noqa: E402

MASK = (1 << 64) - 1


def fnv1a64(data):
    h = 0xCBF29CE484222325
    for b in data:
        h = ((h ^ b) * 0x100000001B3) & MASK
    return h


class NoiseRng:
    """splitmix64 seeded with seed ^ fnv1a64(name); uniforms from the top 53 bits; Box-Muller
    pairs (cos first, then the sin of the same pair). The engine's generator, bit for bit."""

    def __init__(self, seed):
        self.state = seed & MASK
        self.spare = None

    @classmethod
    def for_scene(cls, seed, name):
        return cls(seed ^ fnv1a64(name.encode()))

    def next_u64(self):
        self.state = (self.state + 0x9E3779B97F4A7C15) & MASK
        z = self.state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
        return z ^ (z >> 31)

    def uniform(self):
        return (self.next_u64() >> 11) / float(1 << 53)

    def gaussian(self):
        if self.spare is not None:
            v, self.spare = self.spare, None
            return v
        u1, u2 = self.uniform(), self.uniform()
        r = math.sqrt(-2.0 * math.log(1.0 - u1))
        a = 2.0 * math.pi * u2
        self.spare = r * math.sin(a)
        return r * math.cos(a)


def load_model(path, dtype=torch.float32):
    with safe_open(path, "pt") as f:
        cfg = json.loads(f.metadata()["config"])
        state = {k: f.get_tensor(k).to(dtype) if f.get_tensor(k).is_floating_point() else f.get_tensor(k)
                 for k in f.keys()}
    model = CoBEVMoE(cfg).to(dtype)
    model.load_state_dict(state, strict=False)
    return model.eval(), cfg


def read_scene(path):
    with safe_open(path, "pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}


def apply_options(scene, name, agents, noise, seed):
    """The engine's EvalOptions::apply: the first K agents, then the collaborators' noise."""
    s = dict(scene)
    n = (s["features"] if "features" in s else s["images"]).shape[0]
    if agents is not None and agents < n:
        for k in ("features", "images", "intrinsics", "extrinsics", "poses", "transforms"):
            if k in s:
                s[k] = s[k][:agents]
        n = agents
    drawn = [[0.0, 0.0, 0.0] for _ in range(n)]
    if noise is not None:
        metres, degrees = noise
        rng = NoiseRng.for_scene(seed, name)
        for d in drawn[1:]:
            d[0] = metres * rng.gaussian()
            d[1] = metres * rng.gaussian()
            d[2] = degrees * rng.gaussian()
        if "poses" in s:
            p = s["poses"].to(torch.float64).clone()
            for i, d in enumerate(drawn):
                p[i, 0] += d[0]
                p[i, 1] += d[1]
                p[i, 4] += d[2]
            s["poses"] = p
        else:
            t = s["transforms"].to(torch.float64).clone()
            for i, d in enumerate(drawn):
                if d == [0.0, 0.0, 0.0]:
                    continue
                c, sn = math.cos(math.radians(d[2])), math.sin(math.radians(d[2]))
                rz = torch.eye(4, dtype=torch.float64)
                rz[0, 0], rz[0, 1], rz[1, 0], rz[1, 1] = c, -sn, sn, c
                t[i] = t[i] @ rz
                t[i, 0, 3] += d[0]
                t[i, 1, 3] += d[1]
            s["transforms"] = t
    return s, drawn


def score(model, scene):
    kw = {}
    if "features" in scene:
        kw["features"] = scene["features"].to(model.decoder.decoder[0].weight.dtype)
    else:
        kw.update(images=scene["images"], intrinsics=scene["intrinsics"], extrinsics=scene["extrinsics"])
    if "poses" in scene:
        kw["poses"] = scene["poses"].to(torch.float64)
    else:
        kw["transforms"] = scene["transforms"].to(torch.float64)
    with torch.no_grad():
        out = model(**kw)
    iou = {"vehicle": None, "road": None, "lane": None}
    if "gt_dynamic" in scene and "dynamic_map" in out:
        iou["vehicle"] = iou_per_class(out["dynamic_map"], scene["gt_dynamic"], [1])[0]
    if "gt_static" in scene and "static_map" in out:
        iou["road"], iou["lane"] = iou_per_class(out["static_map"], scene["gt_static"], [1, 2])
    return len(out["kept"]), iou


def mean(scores, key):
    v = [s["iou"][key] for s in scores if s["iou"][key] is not None]
    return sum(v) / len(v) if v else None


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("weights")
    p.add_argument("dir")
    p.add_argument("--agents", type=int)
    p.add_argument("--pose-noise")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json")
    p.add_argument("--compare")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    noise = tuple(float(v) for v in args.pose_noise.split(",")) if args.pose_noise else None
    files = sorted(f for f in os.listdir(args.dir) if f.endswith(".bin"))
    if not files:
        raise SystemExit(f"{args.dir} holds no scene files (*.bin)")
    model, _ = load_model(args.weights)
    scored, skipped = [], []
    for i, name in enumerate(files):
        try:
            scene = read_scene(os.path.join(args.dir, name))
            if "gt_dynamic" not in scene and "gt_static" not in scene:
                raise ValueError("no ground truth to score against (gt_dynamic, gt_static)")
            scene, drawn = apply_options(scene, name, args.agents, noise, args.seed)
            agents, iou = score(model, scene)
        except Exception as e:  # a bad scene is reported and skipped, as the engine does
            skipped.append({"name": name, "reason": str(e)})
            continue
        entry = {"agents": agents, "iou": iou, "name": name}
        if noise is not None:
            entry["pose_noise"] = drawn
        scored.append(entry)
        m = {k: mean(scored, k) for k in ("vehicle", "road", "lane")}
        sys.stderr.write(f"\r{i + 1}/{len(files)} mean " + " ".join(
            f"{k} {v:.3f}" for k, v in m.items() if v is not None) + "  ")
    sys.stderr.write("\n")
    result = {"agents": args.agents, "iou": {k: mean(scored, k) for k in ("lane", "road", "vehicle")},
              "pose_noise": {"degrees": noise[1], "metres": noise[0]} if noise else None,
              "scenes": scored, "scored": len(scored), "seed": args.seed, "skipped": skipped}
    m = result["iou"]
    print(f"reference: {len(scored)} scenes, vehicle {m['vehicle']}, road {m['road']}, lane {m['lane']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2, sort_keys=True)
            f.write("\n")
    if args.compare:
        with open(args.compare) as f:
            engine = json.load(f)
        worst = 0.0
        for k in ("vehicle", "road", "lane"):
            a, b = engine["iou"][k], m[k]
            if (a is None) != (b is None):
                print(f"{k}: engine {a}, reference {b}")
                return 1
            if a is not None:
                worst = max(worst, abs(a - b))
                print(f"{k}: engine {a:.6f}, reference {b:.6f}, difference {abs(a - b):.2e}")
        names = [s["name"] for s in engine["scenes"]], [s["name"] for s in scored]
        if names[0] != names[1]:
            print("the engine and the reference scored different scenes")
            return 1
        if worst > 1e-3:
            print(f"differ by {worst:.2e} > 1e-3")
            return 1
        print(f"engine and reference agree: largest difference {worst:.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
