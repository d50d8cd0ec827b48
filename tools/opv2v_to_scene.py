"""OPV2V scenario folders -> camera scene files (docs/scene-format.md), read the way the official
CoBEVT camera loader reads them (DerrickXuNu/CoBEVT, opv2v/opencood/data_utils/datasets/:
basedataset.py, camera_only/intermediate_fusion_dataset.py; utils/transformation_utils.py,
utils/camera_utils.py, data_utils/pre_processor/rgb_preprocessor.py,
data_utils/post_processor/camera_bev_postprocessor.py), quirks included.

    tools/.venv/bin/python tools/opv2v_to_scene.py DIR OUT [--frames N] [--ego ID] [--size H W]
        [--convention world|official] [--dynamic-gt visibility_corp|dynamic] [--max-cav 5] [--no-gt]

DIR is one scenario: a folder per CAV (named by its integer id), each with <timestamp>.yaml
(`lidar_pose`, `true_ego_pos`, `camera0`..`camera3` with `cords`, `extrinsic`, `intrinsic`),
<timestamp>_camera0.png .. _camera3.png and, for the ground truth, <timestamp>_bev_*.png.
Every frame becomes OUT/<scenario>_<timestamp>.scene.bin. Any fault in the input is named with
its file, the exit status is 2 and nothing is written: the scenes go to temporary names and are
renamed only once every frame has been read. tools/README.md ("OPV2V folders in") lists the
conventions, where each comes from, and what the converter does not do.
"""
import argparse
import math
import os
import re
import sys

import numpy as np
import yaml

TOOLS = os.path.dirname(os.path.abspath(__file__))
if TOOLS not in sys.path:
    sys.path.insert(0, TOOLS)

from world.opv2v import carla_matrix  # noqa: E402
from world.png import PngError, read_png  # noqa: E402

CAMERAS = 4
MAX_CAV = 5            # the published configs' train_params.max_cav
GT_SIZE = 256
# OPV2V's maps are centred on the vehicle; the world's (and the shipped model's) put it at the
# STTF pivot, 4 cells forward and 4 right of the centre (tools/world/scenes.py)
PIVOT_SHIFT = 4
MAX_POSITION = 1e6     # metres, as the engine bounds poses
MAX_SIDE = 8192        # the scene format's image sides
DYNAMIC_GT = {"visibility_corp": "bev_visibility_corp.png", "dynamic": "bev_dynamic.png"}

# y mirrored: CARLA's left-handed frames <-> right-handed ones
MIRROR = np.diag([1.0, -1.0, 1.0, 1.0])
# OpenCV camera axes (x right, y down, z forward) -> UE4 camera axes (x forward, y right, z up)
CV_TO_UE4 = np.array([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


class Fault(Exception):
    """A fault in the input: the file and what is wrong with it."""

    def __init__(self, path, what):
        super().__init__(f"{path}: {what}")


# --- yaml, as opencood.hypes_yaml.yaml_utils.load_yaml reads it ---------------------------------

# load_yaml adds a float resolver to PyYAML's: exponents without a dot or a sign (1e5, 2E-3)
# are floats there, not strings. The same language here, on a safe loader (the official one
# uses yaml.Loader, which also builds arbitrary Python objects; OPV2V's files need none).
_FLOAT = re.compile(r"""^(?:
      [-+]?[0-9][0-9_]*\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    | [-+]?[0-9][0-9_]*[eE][-+]?[0-9]+
    | \.[0-9_]+(?:[eE][-+][0-9]+)?
    | [-+]?[0-9][0-9_]*(?::[0-5]?[0-9])+\.[0-9_]*
    | [-+]?\.(?:inf|Inf|INF)
    | \.(?:nan|NaN|NAN))$""", re.X)


class _Loader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
    pass


_Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT, list("-+0123456789."))


def load_yaml(path):
    try:
        with open(path) as f:
            doc = yaml.load(f, Loader=_Loader)
    except OSError as e:
        raise Fault(path, f"cannot be read ({e.strerror})") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        what = getattr(e, "problem", None) or (str(e).strip().splitlines() or [type(e).__name__])[0]
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise Fault(path, f"not a YAML file this converter reads ({what}{where})") from None
    if not isinstance(doc, dict):
        raise Fault(path, f"not a YAML mapping of a frame's parameters (it holds a {type(doc).__name__})")
    return doc


def _short(v, n=70):
    s = repr(v)
    return s if len(s) <= n else s[:n - 3] + "..."


def _is_number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def read_pose(doc, key, path, where=""):
    """A [x, y, z, roll, yaw, pitch] entry (metres, degrees) as f64 [6]."""
    name = f"{where}{key}"
    if key not in doc:
        raise Fault(path, f"no `{name}` entry")
    v = doc[key]
    if not isinstance(v, list) or len(v) != 6 or not all(_is_number(x) for x in v):
        raise Fault(path, f"`{name}` is not a list of 6 numbers [x, y, z, roll, yaw, pitch]: {_short(v)}")
    a = np.array(v, dtype=np.float64)
    if not np.isfinite(a).all():
        raise Fault(path, f"`{name}` holds a NaN or infinite value: {_short(v)}")
    if np.abs(a[:3]).max() > MAX_POSITION:
        raise Fault(path, f"`{name}` places it beyond {MAX_POSITION:g} m: {_short(v)}")
    return a


def read_matrix(entry, key, n, path, where):
    name = f"{where}.{key}"
    if key not in entry:
        raise Fault(path, f"`{where}` has no `{key}`")
    v = entry[key]
    if not (isinstance(v, list) and len(v) == n
            and all(isinstance(r, list) and len(r) == n and all(_is_number(x) for x in r) for r in v)):
        raise Fault(path, f"`{name}` is not a {n} x {n} matrix of numbers: {_short(v)}")
    m = np.array(v, dtype=np.float64)
    if not np.isfinite(m).all():
        raise Fault(path, f"`{name}` holds a NaN or infinite value")
    return m


# --- poses: opencood/utils/transformation_utils.py ---------------------------------------------

def x_to_world(pose):
    """4x4 of a CARLA pose [x, y, z, roll, yaw, pitch] (degrees): the frame -> CARLA's world
    (`transformation_utils.x_to_world`, the formula of docs/numerics.md section 2)."""
    return carla_matrix(pose)


def x1_to_x2(a, b):
    """The transform from the frame of pose a to the frame of pose b."""
    return np.linalg.inv(x_to_world(b)) @ x_to_world(a)


# --- images: cv2.imread, cv2.cvtColor, cv2.resize as the official loader calls them ------------

def bgr2gray_label(rgb):
    """generate_label of camera_bev_postprocessor.py: cvtColor(BGR2GRAY) on the 8-bit map, then
    every grey value above 0 is 1. OpenCV's 8-bit grey is (4899 R + 9617 G + 1868 B + 2^13) >> 14,
    so a faint pure blue pixel (B <= 4) counts as background."""
    x = rgb.astype(np.int32)
    gray = (x[..., 0] * 4899 + x[..., 1] * 9617 + x[..., 2] * 1868 + (1 << 13)) >> 14
    return gray > 0


def _taps(src, dst):
    """Source indices [dst, 2] and 11-bit weights [dst, 2] of OpenCV's INTER_LINEAR."""
    scale = 1.0 / (dst / src)
    f = ((np.arange(dst) + 0.5) * scale - 0.5).astype(np.float32)
    s = np.floor(f)
    f = (f - s).astype(np.float32)
    s = s.astype(np.int64)
    idx = np.clip(np.stack([s, s + 1], axis=1), 0, src - 1)
    w = np.stack([np.float32(1.0) - f, f], axis=1).astype(np.float32)
    return idx, np.rint(w * np.float32(2048)).astype(np.int64)


def resize_like_opencv(img, height, width):
    """u8 [H, W, 3] -> [height, width, 3] as cv2.resize(img, (width, height)) with its default
    INTER_LINEAR computes 8-bit images (imgproc/src/resize.cpp): half-pixel centres, edge pixels
    repeated, 11-bit fixed-point weights, the vertical pass rounded as its VResizeLinear does;
    an exact halving of both sides is INTER_AREA there (a rounded 2 x 2 mean)."""
    sh, sw = img.shape[:2]
    if (sh, sw) == (height, width):
        return img.copy()
    x = img.astype(np.int64)
    if sh == 2 * height and sw == 2 * width:
        return ((x[0::2, 0::2] + x[0::2, 1::2] + x[1::2, 0::2] + x[1::2, 1::2] + 2) >> 2).astype(np.uint8)
    xi, xw = _taps(sw, width)
    yi, yw = _taps(sh, height)
    rows = x[:, xi[:, 0]] * xw[None, :, 0, None] + x[:, xi[:, 1]] * xw[None, :, 1, None]  # scale 2048
    r0, r1 = rows[yi[:, 0]] >> 4, rows[yi[:, 1]] >> 4
    out = (((yw[:, 0, None, None] * r0) >> 16) + ((yw[:, 1, None, None] * r1) >> 16) + 2) >> 2
    return np.clip(out, 0, 255).astype(np.uint8)


def read_image(path, what):
    if not os.path.isfile(path):
        raise Fault(path, f"missing ({what})")
    try:
        return read_png(path)
    except PngError as e:
        raise Fault(path, f"{e} ({what})") from None
    except OSError as e:
        raise Fault(path, f"cannot be read ({e.strerror})") from None


def to_pivot(m):
    """A centred OPV2V map moved to the world's placement (the vehicle at the STTF pivot):
    out[r, c] = m[r + 4, c - 4]; the 4 rows at the back and 4 columns on the left that no OPV2V
    cell covers are background."""
    s = PIVOT_SHIFT
    out = np.zeros_like(m)
    out[:-s, s:] = m[s:, :-s]
    return out


# --- the scenario --------------------------------------------------------------------------------

def cav_order(names, ego=None):
    """basedataset.reinitialize for validation and test: CAV folders sorted as strings (so
    '1045' before '641'), and if the first is a negative id (a roadside unit, never the ego)
    it goes to the end; only the first is checked. The first is the ego; `ego` puts another
    first, the rest in that order."""
    order = sorted(names)
    if order and int(order[0]) < 0:
        order = order[1:] + order[:1]
    if ego is not None:
        order.remove(ego)
        order.insert(0, ego)
    return order


def scan(folder, ego=None, max_cav=MAX_CAV, log=print):
    """(CAV ids in slot order, the ego's timestamps)."""
    if not os.path.exists(folder):
        raise Fault(folder, "does not exist")
    if not os.path.isdir(folder):
        raise Fault(folder, "not a folder (give a scenario folder: one folder per CAV)")
    subs = sorted(x for x in os.listdir(folder) if os.path.isdir(os.path.join(folder, x)))
    if not subs:
        raise Fault(folder, "no CAV folders: a scenario folder holds one folder per CAV, named by its id, "
                            "with <timestamp>.yaml, <timestamp>_camera0..3.png and BEV maps")
    for s in subs:
        if not re.fullmatch(r"-?[0-9]+", s):
            raise Fault(os.path.join(folder, s), "not a CAV folder: CAV folders are named by their integer id "
                                                 "(is the path a scenario folder, one folder per CAV?)")
    if ego is not None and ego not in subs:
        raise Fault(folder, f"no CAV folder {ego!r} (--ego); its CAVs: {', '.join(subs)}")
    order = cav_order(subs, ego)
    if len(order) > max_cav:
        log(f"note: {folder}: {len(order)} CAVs; the official loader keeps the first {max_cav} "
            f"({', '.join(order[:max_cav])}), dropped: {', '.join(order[max_cav:])}")
        order = order[:max_cav]
    ego_dir = os.path.join(folder, order[0])
    stamps = sorted(x[:-len(".yaml")] for x in os.listdir(ego_dir)
                    if x.endswith(".yaml") and "additional" not in x and os.path.isfile(os.path.join(ego_dir, x)))
    if not stamps:
        raise Fault(ego_dir, "no <timestamp>.yaml files (the ego's frames)")
    return order, stamps


def read_frame(folder, cavs, stamp, size=None, convention="world", dynamic="visibility_corp", gt=True):
    """One frame as the arrays write_scene_file takes; raises Fault. `gt` False: no ground
    truth read. Returns (arrays, note or None)."""
    yamls = [os.path.join(folder, c, stamp + ".yaml") for c in cavs]
    docs = []
    for cav, path in zip(cavs, yamls):
        if not os.path.isfile(path):
            raise Fault(path, f"missing: CAV {cav} has no frame {stamp}, which the ego ({cavs[0]}) has "
                              f"(the agents' timestamps differ)")
        docs.append(load_yaml(path))
    poses = np.stack([read_pose(d, "lidar_pose", p) for d, p in zip(docs, yamls)])
    if convention == "official":
        # reform_camera_param: every agent's cameras relative to the EGO's true_ego_pos
        refs = [read_pose(docs[0], "true_ego_pos", yamls[0])] * len(cavs)
    else:
        refs = [read_pose(d, "true_ego_pos", p) for d, p in zip(docs, yamls)]
    intrinsics = np.zeros((len(cavs), CAMERAS, 3, 3))
    extrinsics = np.zeros((len(cavs), CAMERAS, 4, 4))
    for a, (doc, path) in enumerate(zip(docs, yamls)):
        for i in range(CAMERAS):
            key = f"camera{i}"
            entry = doc.get(key)
            if entry is None:
                raise Fault(path, f"no `{key}` entry (OPV2V frames have camera0 .. camera3)")
            if not isinstance(entry, dict):
                raise Fault(path, f"`{key}` is not a mapping of cords, extrinsic and intrinsic: {_short(entry)}")
            cords = read_pose(entry, "cords", path, where=f"{key}.")
            read_matrix(entry, "extrinsic", 4, path, key)   # read by the official loader, not used
            k = read_matrix(entry, "intrinsic", 3, path, key)
            if not np.abs(k).max() or abs(np.linalg.det(k)) < 1e-9 * np.abs(k).max() ** 3:
                raise Fault(path, f"`{key}.intrinsic` is singular: {_short(k.tolist())}")
            intrinsics[a, i] = k
            # camera (UE4 axes) -> the reference vehicle, from cords (not from `extrinsic`)
            e = x1_to_x2(cords, refs[a])
            if convention == "world":
                # to the world's convention: OpenCV camera axes, right-handed vehicle frame
                e = MIRROR @ e @ CV_TO_UE4
            extrinsics[a, i] = e
    images, first = [], None
    for a, cav in enumerate(cavs):
        row = []
        for i in range(CAMERAS):
            path = os.path.join(folder, cav, f"{stamp}_camera{i}.png")
            img = read_image(path, f"camera {i} of CAV {cav}")
            if size is not None:
                img = resize_like_opencv(img, *size)
            elif max(img.shape[:2]) > MAX_SIDE:
                raise Fault(path, f"{img.shape[1]} x {img.shape[0]} pixels: the scene format takes sides up to "
                                  f"{MAX_SIDE} (give --size H W)")
            elif first is None:
                first = (path, img.shape)
            elif img.shape != first[1]:
                raise Fault(path, f"{img.shape[1]} x {img.shape[0]} pixels (width x height) where "
                                  f"{os.path.relpath(first[0], folder)} has {first[1][1]} x {first[1][0]}: "
                                  f"a frame's images share one size (or give --size H W)")
            row.append(img)
        images.append(np.stack(row))
    arrays = {"images": np.stack(images), "intrinsics": intrinsics, "extrinsics": extrinsics, "poses": poses}
    if not gt:
        return arrays, None
    stem = os.path.join(folder, cavs[0], stamp + "_")
    names = {"dynamic": DYNAMIC_GT[dynamic], "road": "bev_static.png", "lane": "bev_lane.png"}
    paths = {k: stem + v for k, v in names.items()}
    there = {k: os.path.isfile(p) for k, p in paths.items()}
    if not any(there.values()):
        return arrays, (f"{os.path.join(folder, cavs[0])}: no ground truth for frame {stamp} "
                        f"({', '.join(names.values())}); written without")
    for k, p in paths.items():
        if not there[k]:
            have = ", ".join(os.path.basename(paths[j]) for j in paths if there[j])
            raise Fault(p, f"missing, while the ego's {have} is there (the ground truth is the dynamic map, "
                           f"bev_static.png and bev_lane.png together)")
    labels = {}
    for k, p in paths.items():
        img = read_image(p, f"the ego's {k} ground truth")
        if img.shape[:2] != (GT_SIZE, GT_SIZE):
            raise Fault(p, f"{img.shape[1]} x {img.shape[0]} pixels: BEV ground truth is {GT_SIZE} x {GT_SIZE}")
        labels[k] = bgr2gray_label(img)
    dyn = labels["dynamic"].astype(np.uint8)
    sta = np.zeros((GT_SIZE, GT_SIZE), dtype=np.uint8)
    sta[labels["road"]] = 1   # merge_label: road 1, then lane 2 over it
    sta[labels["lane"]] = 2
    if convention == "world":
        dyn, sta = to_pivot(dyn), to_pivot(sta)
    arrays["gt_dynamic"], arrays["gt_static"] = dyn[None], sta[None]
    return arrays, None


def convert(folder, out, frames=None, ego=None, size=None, convention="world", dynamic="visibility_corp",
            max_cav=MAX_CAV, gt=True, log=print):
    """Convert a scenario folder; returns the written paths. Raises Fault (nothing written)."""
    from world.scenes import write_scene_file
    cavs, stamps = scan(folder, ego, max_cav, log)
    if frames is not None:
        stamps = stamps[:frames]
    if os.path.exists(out) and not os.path.isdir(out):
        raise Fault(out, "exists and is not a folder")
    scenario = os.path.basename(os.path.normpath(os.path.abspath(folder)))
    made_out = not os.path.exists(out)
    pending = []
    try:
        for stamp in stamps:
            arrays, note = read_frame(folder, cavs, stamp, size, convention, dynamic, gt)
            if note:
                log(f"note: {note}")
            os.makedirs(out, exist_ok=True)
            name = f"{scenario}_{stamp}.scene.bin"
            tmp = os.path.join(out, f".{name}.partial{os.getpid()}")
            pending.append((tmp, os.path.join(out, name)))
            write_scene_file(tmp, arrays)
            n, m, h, w, _ = arrays["images"].shape
            log(f"{stamp}: {n} agents ({', '.join(cavs)}), {m} cameras of {w} x {h}, "
                f"{'ground truth' if 'gt_dynamic' in arrays else 'no ground truth'}")
        for tmp, final in pending:
            os.replace(tmp, final)
    except BaseException:
        for tmp, _ in pending:
            for p in (tmp, f"{tmp}.tmp{os.getpid()}"):
                if os.path.exists(p):
                    os.remove(p)
        if made_out and os.path.isdir(out) and not os.listdir(out):
            os.rmdir(out)
        raise
    return [final for _, final in pending]


def main(argv=None):
    ap = argparse.ArgumentParser(prog="opv2v_to_scene.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", metavar="DIR", help="an OPV2V scenario folder (one folder per CAV)")
    ap.add_argument("out", metavar="OUT", help="output folder for <scenario>_<timestamp>.scene.bin")
    ap.add_argument("--frames", type=int, help="convert only the first N frames")
    ap.add_argument("--ego", help="the CAV id to take as the ego (default: the official loader's, the first "
                                  "folder in string order)")
    ap.add_argument("--size", type=int, nargs=2, metavar=("H", "W"),
                    help="resize every image as the official loader does (OpenCV bilinear); intrinsics are "
                         "kept, as there")
    ap.add_argument("--convention", choices=("world", "official"), default="world",
                    help="world (default): extrinsics camera -> its own vehicle in OpenCV camera axes and "
                         "ground truth at the STTF pivot, as tools/world and the shipped model; official: "
                         "the matrices and maps the official loader gives the model (cameras relative to "
                         "the ego, UE4 camera axes; maps centred)")
    ap.add_argument("--dynamic-gt", choices=sorted(DYNAMIC_GT), default="visibility_corp",
                    help="the vehicle map: bev_visibility_corp.png (default, train_params.visible true in the "
                         "published intermediate-fusion configs) or bev_dynamic.png")
    ap.add_argument("--max-cav", type=int, default=MAX_CAV, help="CAVs kept, in the loader's order (default 5)")
    ap.add_argument("--no-gt", action="store_true", help="write no ground truth")
    args = ap.parse_args(argv)
    if args.frames is not None and args.frames < 1:
        ap.error("--frames must be at least 1")
    if args.size is not None and not all(1 <= s <= MAX_SIDE for s in args.size):
        ap.error(f"--size sides must be 1 .. {MAX_SIDE}")
    if args.max_cav < 1:
        ap.error("--max-cav must be at least 1")
    try:
        paths = convert(args.dir, args.out, args.frames, args.ego, tuple(args.size) if args.size else None,
                        args.convention, args.dynamic_gt, args.max_cav, not args.no_gt)
    except Fault as e:
        print(f"opv2v_to_scene: {e}", file=sys.stderr)
        return 2
    print(f"wrote {len(paths)} scene{'s' if len(paths) != 1 else ''} to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
