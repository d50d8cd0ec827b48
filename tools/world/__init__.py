"""A procedural multi-vehicle world for training and evaluating camera BEV segmentation.

Any integer seed gives a town and a scene (numpy only, deterministic). Training scenes use the
seeds of TRAIN_SEEDS; held-out evaluation scene i uses seed EVAL_SEED_BASE + i, disjoint from
them.

    from world import make_scene            # with tools/ on sys.path (or tools.world)
    s = make_scene(0, image_size=128)       # dict of numpy arrays, see scenes.make_scene

Command line (from the repository root):
    tools/.venv/bin/python -m tools.world --kind train --first 0 --count 100 --out DIR
    tools/.venv/bin/python -m tools.world opv2v OUT --seed 1000000   # OPV2V's folder layout
"""
TRAIN_SEEDS = range(0, 1_000_000)
EVAL_SEED_BASE = 1_000_000


def eval_seed(i):
    """The seed of held-out evaluation scene i."""
    return EVAL_SEED_BASE + int(i)


def seed_for(kind, i):
    """The seed of scene i of `kind` ("train" or "eval")."""
    if kind == "train":
        if not 0 <= int(i) < len(TRAIN_SEEDS):
            raise ValueError(f"training scene {i} is outside TRAIN_SEEDS")
        return TRAIN_SEEDS[int(i)]
    if kind == "eval":
        if int(i) < 0:
            raise ValueError(f"evaluation scene {i} must be >= 0")
        return eval_seed(i)
    raise ValueError(f"kind is train or eval, not {kind!r}")


from .opv2v import write_opv2v  # noqa: E402
from .scenes import Scene, make_scene, write_npz, write_scene_file  # noqa: E402
from .town import Town  # noqa: E402

__all__ = ["TRAIN_SEEDS", "EVAL_SEED_BASE", "eval_seed", "seed_for", "Scene", "make_scene", "Town",
           "write_npz", "write_scene_file", "write_opv2v"]
