"""A PNG of a scene for people to look at. Top row: the ego's front, left, right and back
images. Bottom row: the ego's ground truth (static: road grey, lane markings white; vehicles
orange, the agents' own footprints cyan for the ego, magenta for collaborators), the static and
dynamic classes alone, and a near-orthographic view from above of the same 100 m x 100 m
(front at the top, the ego's left on the left, as the ground truth is laid out).

    tools/.venv/bin/python -m tools.world.preview --seed 0 --size 256 --out /tmp/world_preview_0.png
"""
import argparse
import math
import os
import sys

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    __package__ = "world"

from .png import write_png  # noqa: E402
from .render import World  # noqa: E402
from .scenes import GT_RES, GT_SIZE, Scene, gt_dynamic, vehicle_to_world  # noqa: E402


def resize_nearest(img, size):
    h, w = img.shape[:2]
    ri = (np.arange(size) * h // size)
    ci = (np.arange(size) * w // size)
    return img[ri][:, ci]


def gt_colours(static, dynamic, agents_mask=None):
    out = np.full(static.shape + (3,), 35, dtype=np.uint8)
    out[static == 1] = (115, 115, 120)
    out[static == 2] = (250, 250, 250)
    out[dynamic == 1] = (255, 140, 0)
    if agents_mask is not None:
        out[agents_mask == 1] = (0, 220, 255)
        out[agents_mask == 2] = (230, 0, 230)
    return out


def top_view(scene, a, size):
    """The 100 m square around agent a from 300 m above, front at the top."""
    v = scene.vehicles[a]
    m = vehicle_to_world(v)
    fwd, left = m[:3, 0], m[:3, 1]
    cam = np.eye(4)
    cam[:3, 0] = -left
    cam[:3, 1] = -fwd
    cam[:3, 2] = (0.0, 0.0, -1.0)
    height = 300.0
    cam[:3, 3] = (v["x"], v["y"], height)
    f = (size / 2) / ((GT_SIZE / 2 * GT_RES) / height)
    k = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    light = dict(scene.light, fog=1e9)
    world = World(scene.town, light)
    return world.render(k, cam, size)


def preview(seed, size=256, agents=None):
    scene = Scene(seed, size, agents)
    imgs = [scene.render(0, c) for c in range(4)]
    dyn, sta = scene.gt()
    # the agents' own footprints in the ego's frame
    marks = np.zeros((GT_SIZE, GT_SIZE), dtype=np.uint8)
    for j, idx in enumerate(scene.agents):
        one = _only(scene.town, idx)
        marks[gt_dynamic(one, scene.vehicles[0]) == 1] = 1 if j == 0 else 2
    panels = [gt_colours(sta[0], dyn[0], marks), gt_colours(sta[0], np.zeros_like(dyn[0])),
              gt_colours(np.zeros_like(sta[0]), dyn[0]), top_view(scene, 0, size)]
    panels = [resize_nearest(p, size) for p in panels]
    gap = np.full((size, 4, 3), 255, dtype=np.uint8)
    row1 = np.concatenate(sum([[im, gap] for im in imgs], [])[:-1], axis=1)
    row2 = np.concatenate(sum([[p, gap] for p in panels], [])[:-1], axis=1)
    return np.concatenate([row1, np.full((4, row1.shape[1], 3), 255, np.uint8), row2], axis=0), scene


class _only:
    """A view of a town with one vehicle, for gt_dynamic."""

    def __init__(self, town, idx):
        cs, hs, ys = town.footprints()
        self._fp = (cs[idx:idx + 1], hs[idx:idx + 1], ys[idx:idx + 1])

    def footprints(self):
        return self._fp


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--agents", type=int, default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    out = args.out or f"/tmp/world_preview_{args.seed}.png"
    img, scene = preview(args.seed, args.size, args.agents)
    write_png(out, img)
    e = scene.vehicles[0]
    print(f"{out}: seed {args.seed}, layout {scene.town.layout}, {len(scene.agents)} agents, "
          f"{len(scene.town.vehicles)} vehicles, ego at ({e['x']:.1f}, {e['y']:.1f}) heading "
          f"{math.degrees(e['yaw']):.1f} deg")


if __name__ == "__main__":
    main()
