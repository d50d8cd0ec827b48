"""Camera scenes to BEV-feature scenes through the PyTorch reference's camera encoder: what
`cobevmoe-infer --weights W --encode --out OUT SCENES...` writes, from the same weights file
(f16 tensors widened to f32, as the engine computes), at PyTorch's speed on a CPU.

  python tools/encode.py WEIGHTS.safetensors OUT SCENE.bin... [--threads 2]

Each OUT/<name>.bin holds every agent's map (f32), the scene's poses or transforms and its ground
truth; a file already in OUT is kept (delete it to redo). tools/table1.py uses this for its 200
held-out scenes (about 2 s a scene of 3 cars on 2 EPYC cores, where the engine's encoder on
lavapipe takes about 7); the engine's own
`--encode` is checked against the reference on the same weights by the camera goldens.
"""
import argparse
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from evaluate import load_model, read_scene  # noqa: E402
from reference.encoder import encode_scene  # noqa: E402
from scene import save_scene  # noqa: E402


def encode_file(model, src, dst):
    s = read_scene(src)
    if "images" not in s:
        raise ValueError(f"{src}: not a camera scene (no images)")
    with torch.no_grad():
        maps = encode_scene(model.encoder, model.fax, s["images"], s["intrinsics"], s["extrinsics"])
    tmp = dst + ".tmp"
    save_scene(tmp, features=maps.float(), poses=s.get("poses"), transforms=s.get("transforms"),
               gt_dynamic=s.get("gt_dynamic"), gt_static=s.get("gt_static"))
    os.replace(tmp, dst)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("weights")
    p.add_argument("out")
    p.add_argument("scenes", nargs="+")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    model, _ = load_model(args.weights)
    if model.encoder is None:
        raise SystemExit(f"{args.weights}: this model has no camera encoder")
    os.makedirs(args.out, exist_ok=True)
    for i, src in enumerate(args.scenes):
        dst = os.path.join(args.out, os.path.basename(src))
        if not os.path.exists(dst):
            encode_file(model, src, dst)
        sys.stderr.write(f"\rencoded {i + 1}/{len(args.scenes)}  ")
    sys.stderr.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
