"""Write procedural scenes to disk.

    tools/.venv/bin/python -m tools.world --kind train --first 0 --count 1000 --size 128 \\
        --out /data/world/train --jobs 2
    tools/.venv/bin/python -m tools.world --kind eval --first 0 --count 50 --format scene --out DIR
    tools/.venv/bin/python -m tools.world opv2v OUT --seed 1000000 --agents 3 --size 128

Training scene i uses seed TRAIN_SEEDS[i] (= i), evaluation scene i seed EVAL_SEED_BASE + i.
Files: DIR/<kind>_<i:07d>.npz (every agent's arrays and ground truth, for the training cache) or
DIR/<kind>_<i:07d>.scene.bin (the project's scene format: the ego's ground truth only), or
DIR/<kind>_<i:07d>.lidar.scene.bin (--format lidar: a vehicle and a roadside unit, points and
truth boxes, world/lidar.py). The
same seed gives the same bytes, whatever --jobs. `opv2v` writes one seed's scene as an OPV2V
scenario folder instead (world/opv2v.py), the input of tools/opv2v_to_scene.py.
"""
import argparse
import multiprocessing
import os
import sys
import time

if __package__ in (None, ""):
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    __package__ = "world"

from . import EVAL_SEED_BASE, seed_for  # noqa: E402
from .scenes import generate  # noqa: E402


def opv2v_main(argv):
    from .opv2v import write_opv2v
    from .scenes import Scene
    ap = argparse.ArgumentParser(prog="python -m tools.world opv2v",
                                 description="One seed's scene as an OPV2V scenario folder OUT/SCENARIO/<cav id>/... "
                                             "(tools/world/opv2v.py)")
    ap.add_argument("out", metavar="OUT", help="output directory (the scenario folder goes inside)")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--agents", type=int, default=None, help="connected vehicles (default: 2-5 from the seed)")
    ap.add_argument("--size", type=int, default=128, help="image side in pixels")
    ap.add_argument("--scenario", default=None, help="scenario folder name (default world_<seed>)")
    ap.add_argument("--timestamp", default="000000", help="the frame's timestamp (file name stem)")
    ap.add_argument("--cav-ids", default=None, help="comma-separated CAV folder names, ego first "
                                                   "(default 1000, 1001, ...)")
    args = ap.parse_args(argv)
    if args.size < 8:
        ap.error("need --size >= 8")
    scene = Scene(args.seed, args.size, args.agents)
    ids = args.cav_ids.split(",") if args.cav_ids else None
    if ids is not None and len(ids) != len(scene.agents):
        ap.error(f"--cav-ids names {len(ids)} CAVs; seed {args.seed} has {len(scene.agents)} agents")
    folder = write_opv2v(scene, args.out, args.scenario, args.timestamp, ids)
    print(f"seed {args.seed}: {scene.town.layout}, {len(scene.agents)} agents -> {folder}", flush=True)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["opv2v"]:
        return opv2v_main(argv[1:])
    ap = argparse.ArgumentParser(prog="python -m tools.world", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kind", choices=("train", "eval"), required=True)
    ap.add_argument("--first", type=int, default=0, help="index of the first scene of that kind")
    ap.add_argument("--count", type=int, default=1)
    ap.add_argument("--size", type=int, default=128, help="image side in pixels")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--format", choices=("npz", "scene", "lidar"), default="npz",
                    help="npz (training), scene (camera scene.bin) or lidar (a vehicle and a roadside unit's "
                         "points with truth boxes, world/lidar.py)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes")
    ap.add_argument("--agents", type=int, default=None, help="connected vehicles per scene (default: 2-5)")
    ap.add_argument("--skip-existing", action="store_true", help="keep files already written")
    ap.add_argument("--labels", action="store_true", help="npz only: also each pixel's class and distance "
                                                          "(pixel_labels, pixel_depth) for the backbone pretraining")
    args = ap.parse_args(argv)
    if args.labels and args.format != "npz":
        ap.error("--labels needs --format npz")
    if args.count < 0 or args.size < 8 or args.jobs < 1:
        ap.error("need --count >= 0, --size >= 8, --jobs >= 1")
    os.makedirs(args.out, exist_ok=True)
    ext = {"npz": ".npz", "scene": ".scene.bin", "lidar": ".lidar.scene.bin"}[args.format]
    tasks = []
    for i in range(args.first, args.first + args.count):
        seed = seed_for(args.kind, i)
        path = os.path.join(args.out, f"{args.kind}_{i:07d}{ext}")
        tasks.append((seed, args.size, args.agents, args.format, path, args.skip_existing, args.labels))
    print(f"{args.kind}: {len(tasks)} scenes, seeds {tasks[0][0] if tasks else '-'}..."
          f"{tasks[-1][0] if tasks else '-'} (eval seeds start at {EVAL_SEED_BASE}), {args.size}px, "
          f"{args.format} -> {args.out}", flush=True)
    start = time.time()
    if args.jobs == 1:
        results = map(generate, tasks)
    else:
        pool = multiprocessing.get_context("fork" if sys.platform != "win32" else "spawn").Pool(args.jobs)
        results = pool.imap(generate, tasks)
    for k, info in enumerate(results, 1):
        print(f"[{k}/{len(tasks)}] {info} ({time.time() - start:.1f} s)", flush=True)
    if args.jobs != 1:
        pool.close()
        pool.join()


if __name__ == "__main__":
    main()
