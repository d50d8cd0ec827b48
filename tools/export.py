"""Export seeded random weights for a config as a safetensors model file.

  tools/.venv/bin/python tools/export.py {tiny,tiny_static,full,camera} SEED OUT.safetensors [--f16]

`camera` is the shipped default model's architecture (128 x 128 cameras, ResNet34 and FAX, then
the full fusion path): tools/device/run.sh times it where the shipped file would not travel.

`tools/regenerate.py` uses the same functions for the shipped files; this is for making more.
"""
import argparse
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from reference.config import FULL, TINY, TINY_STATIC, TRAIN_CAMERA  # noqa: E402
from reference.weights import save_model, seeded_model  # noqa: E402

CONFIGS = {"tiny": TINY, "tiny_static": TINY_STATIC, "full": FULL, "camera": TRAIN_CAMERA}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", choices=list(CONFIGS))
    p.add_argument("seed", type=int)
    p.add_argument("out")
    p.add_argument("--f16", action="store_true", help="store floats as f16 (default f32)")
    a = p.parse_args(argv)
    cfg = CONFIGS[a.config]
    save_model(seeded_model(cfg, a.seed), cfg, a.out, torch.float16 if a.f16 else torch.float32)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
