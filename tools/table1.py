"""The paper's Table 1 in miniature, computed by the Rust engine: vehicle / road / lane IoU of
CoBEVMoE and its CoBEVT-only twin on held-out scenes, for 1, 2 and 3 agents and for pose noise
0, 0.2, 0.4 and 0.6 (metres and degrees, on the collaborators), with a plot.

  python tools/table1.py --cobevmoe M1.safetensors --cobevt M2.safetensors --scenes EVAL --work W
                         [--encoder engine|torch] [--check [CoBEVMoE|CoBEVT]] [--out-md table.md] [--out-png table.png]
                         [--binary target/release/cobevmoe-infer]

EVAL is a folder of held-out camera scenes (`python -m tools.world --kind eval --agents 3
--format scene`). The two models share their camera encoder (tools/train.py trains it once), so
the scenes are encoded once (`cobevmoe-infer --encode`, into W/features) after checking that the
two files' encoder tensors are the same bytes (or that the CoBEVT file has none: `train.py
export --cobevt --features-only`, a model that takes BEV maps); every row is then one `cobevmoe-infer --eval` run
over those maps (W/<model>-<setting>.json). Runs already written are kept (delete W to redo).
`--encoder torch` encodes with the PyTorch reference from the same weights file instead
(tools/encode.py: minutes where the engine's encoder on lavapipe takes hours; the rows are still
the engine's fusion and decoder). `--check` scores every row with the PyTorch reference too
(tools/evaluate.py, W/<model>-<setting>.reference.json; `--check CoBEVMoE` only that model's
rows) and reports the largest difference of any mean IoU, which must stay within 1e-3.
"""
import argparse
import json
import os
import subprocess
import sys

from safetensors import safe_open

SETTINGS = [("agents1", ["--agents", "1"]), ("agents2", ["--agents", "2"]), ("agents3", ["--agents", "3"]),
            ("noise0.2", ["--agents", "3", "--pose-noise", "0.2,0.2"]),
            ("noise0.4", ["--agents", "3", "--pose-noise", "0.4,0.4"]),
            ("noise0.6", ["--agents", "3", "--pose-noise", "0.6,0.6"])]
CLASSES = ("vehicle", "road", "lane")
HERE = os.path.dirname(os.path.abspath(__file__))


def encoder_bytes(path):
    with safe_open(path, "np") as f:
        return {k: f.get_tensor(k).tobytes() for k in f.keys() if k.startswith(("encoder.", "fax."))}


def run(cmd):
    print("$ " + " ".join(cmd), flush=True)
    code = subprocess.call(cmd)
    if code not in (0,):
        raise SystemExit(f"{cmd[0]} exited {code}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cobevmoe", required=True)
    p.add_argument("--cobevt", required=True)
    p.add_argument("--scenes", required=True)
    p.add_argument("--work", required=True)
    p.add_argument("--binary", default=os.path.join("target", "release", "cobevmoe-infer"))
    p.add_argument("--encoder", choices=("engine", "torch"), default="engine")
    p.add_argument("--check", nargs="?", const="all", choices=("all", "CoBEVMoE", "CoBEVT"),
                   help="score the rows with the reference too: every row, or one model's")
    p.add_argument("--check-settings", help="with --check: only these settings (comma-separated, e.g. agents1,agents3)")
    p.add_argument("--out-md")
    p.add_argument("--out-png")
    args = p.parse_args(argv)
    models = {"CoBEVMoE": args.cobevmoe, "CoBEVT": args.cobevt}
    twin = encoder_bytes(args.cobevt)
    if not twin:
        print(f"{args.cobevt} holds no camera encoder: it runs on the maps of {args.cobevmoe}'s")
    elif encoder_bytes(args.cobevmoe) != twin:
        raise SystemExit("the two models' camera encoders differ: encode each model's scenes on their own")
    features = os.path.join(args.work, "features")
    scenes = sorted(f for f in os.listdir(args.scenes) if f.endswith(".bin"))
    todo = [os.path.join(args.scenes, f) for f in scenes if not os.path.exists(os.path.join(features, f))]
    if todo and args.encoder == "engine":
        run([args.binary, "--weights", args.cobevmoe, "--encode", "--out", features] + todo)
    elif todo:
        run([sys.executable, os.path.join(HERE, "encode.py"), args.cobevmoe, features] + todo)
    rows, worst = {}, 0.0
    for name, path in models.items():
        for setting, flags in SETTINGS:
            out = os.path.join(args.work, f"{name.lower()}-{setting}.json")
            if not os.path.exists(out):
                run([args.binary, "--weights", path, "--eval", features, "--json", out] + flags)
            with open(out) as f:
                rows[(name, setting)] = json.load(f)
            if args.check in ("all", name) and (not args.check_settings or setting in args.check_settings.split(",")):
                ref = out.replace(".json", ".reference.json")
                if not os.path.exists(ref):
                    run([sys.executable, os.path.join(HERE, "evaluate.py"), path, features, "--json", ref] + flags)
                with open(ref) as f:
                    r = json.load(f)
                if r["scored"] != rows[(name, setting)]["scored"]:
                    raise SystemExit(f"{name} {setting}: the engine scored {rows[(name, setting)]['scored']} "
                                     f"scenes, the reference {r['scored']}")
                for c in CLASSES:
                    worst = max(worst, abs(r["iou"][c] - rows[(name, setting)]["iou"][c]))
    n = rows[("CoBEVMoE", "agents3")]["scored"]
    lines = [f"| model | agents | pose noise (m, deg) | vehicle | road | lane |", "|---|---|---|---|---|---|"]
    for name in models:
        for setting, flags in SETTINGS:
            r = rows[(name, setting)]
            agents = flags[1]
            noise = setting[5:] if setting.startswith("noise") else "0"
            iou = r["iou"]
            lines.append(f"| {name} | {agents} | {noise} | " + " | ".join(f"{iou[c]:.3f}" for c in CLASSES) + " |")
    table = "\n".join(lines) + f"\n\n{n} held-out scenes, IoU per frame then the mean over frames.\n"
    if args.check:
        which = "every row" if args.check == "all" else f"the {args.check} rows"
        if args.check_settings:
            which += f" ({args.check_settings})"
        table += f"Largest difference from the PyTorch reference over the means of {which}: {worst:.2e}.\n"
    print(table)
    if args.out_md:
        with open(args.out_md, "w") as f:
            f.write(table)
    if args.out_png:
        plot(rows, models, args.out_png)
    if worst > 1e-3:
        print(f"the engine's IoU differs from the reference's by {worst:.2e}, more than 1e-3")
        return 1
    return 0


def plot(rows, models, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    styles = {"vehicle": "o-", "road": "s-", "lane": "^-"}
    for name, colour in zip(models, ("tab:red", "tab:blue")):
        for c in CLASSES:
            agents = [rows[(name, f"agents{k}")]["iou"][c] for k in (1, 2, 3)]
            axes[0].plot([1, 2, 3], agents, styles[c], color=colour, label=f"{name} {c}",
                         alpha=1.0 if c == "vehicle" else 0.6)
            noise = [rows[(name, "agents3")]["iou"][c]] + [rows[(name, f"noise{s}")]["iou"][c] for s in ("0.2", "0.4", "0.6")]
            axes[1].plot([0, 0.2, 0.4, 0.6], noise, styles[c], color=colour, label=f"{name} {c}",
                         alpha=1.0 if c == "vehicle" else 0.6)
    axes[0].set_xlabel("connected agents (ego first)")
    axes[0].set_xticks([1, 2, 3])
    axes[1].set_xlabel("pose noise on collaborators (m and degrees, std)")
    for ax in axes:
        ax.set_ylabel("IoU")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0].set_title("IoU against agents (no noise)")
    axes[1].set_title("IoU against pose noise (3 agents)")
    axes[1].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
