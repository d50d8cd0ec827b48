"""Tests of tools/opv2v_to_scene.py (OPV2V scenario folders -> camera scene files) and of the
world's OPV2V-layout writer (tools/world/opv2v.py): a world scene written in OPV2V's layout and
converted back equals the scene file the world writes directly; the official convention against
matrices built from the world's own frames; the loader's ordering quirks; hostile inputs (exit 2,
the file named, nothing written); the PNG reader, the grey-value labels and the resize.
Run: tools/.venv/bin/python -m unittest tools/test_opv2v.py
"""
import io
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import unittest
import zlib
from contextlib import redirect_stderr, redirect_stdout

import numpy as np
import yaml

TOOLS = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, TOOLS)
import opv2v_to_scene as conv  # noqa: E402
from world.opv2v import CV_TO_UE4, MIRROR, carla_matrix, carla_pose_of, opv2v_ground_truth, write_opv2v  # noqa: E402
from world.png import SIGNATURE, PngError, _chunk, read_png, write_png  # noqa: E402
from world.scenes import Scene, vehicle_to_world, write_scene_file  # noqa: E402

try:
    import torch  # noqa: F401  (write_scene_file needs it)
    from safetensors import safe_open
except ImportError:
    torch = None

try:
    from PIL import Image
except ImportError:
    Image = None

SEED = 1_000_000   # a crossroads with three connected cars
SIZE = 32
CAV_IDS = ["1045", "641", "650"]   # string order puts 1045 first: the official ego is agent 0
STAMP = "000068"
SCENARIO = "town_a"
S = 4   # cells from OPV2V's centred maps to the world's STTF pivot (tools/world/scenes.py)


def load(path):
    with safe_open(path, "np") as f:
        return f.metadata(), {k: f.get_tensor(k) for k in f.keys()}


def run(argv):
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = conv.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def write_bytes(path, data):
    with open(path, "wb") as f:
        f.write(data)


def edit_yaml(path, change):
    with open(path) as f:
        doc = yaml.safe_load(f)
    change(doc)
    with open(path, "w") as f:
        yaml.safe_dump(doc, f)


@unittest.skipIf(torch is None, "torch / safetensors are not installed")
class TestRoundTrip(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.mkdtemp()
        cls.scene = Scene(SEED, SIZE, 3)
        cls.arrays = cls.scene.arrays()
        cls.direct = os.path.join(cls.tmp, "direct.scene.bin")
        write_scene_file(cls.direct, cls.arrays)
        cls.meta, cls.want = load(cls.direct)
        cls.src = write_opv2v(cls.scene, os.path.join(cls.tmp, "opv2v"), SCENARIO, STAMP, CAV_IDS,
                              images=cls.arrays["images"])

    @classmethod
    def tearDownClass(cls):
        shutil.rmtree(cls.tmp)

    def convert(self, *extra, src=None):
        out = tempfile.mkdtemp(dir=self.tmp)
        rc, stdout, err = run([src or self.src, out, *extra])
        self.assertEqual(rc, 0, err)
        return out, sorted(os.listdir(out)), stdout

    def assert_interior_equal(self, got, want):
        """The whole map but the strip the pivot shift leaves without an OPV2V cell: equal there,
        background in the strip."""
        np.testing.assert_array_equal(got[:-S, S:], want[:-S, S:])
        self.assertFalse(got[-S:].any() or got[:, :S].any())

    def test_round_trip(self):
        out, files, _ = self.convert()
        self.assertEqual(files, [f"{SCENARIO}_{STAMP}.scene.bin"])
        meta, got = load(os.path.join(out, files[0]))
        self.assertEqual(meta, self.meta)
        self.assertEqual(set(got), set(self.want))
        for k in got:
            self.assertEqual((got[k].dtype, got[k].shape), (self.want[k].dtype, self.want[k].shape), k)
        np.testing.assert_array_equal(got["images"], self.want["images"])
        for k in ("intrinsics", "extrinsics", "poses"):
            np.testing.assert_allclose(got[k], self.want[k], rtol=0, atol=1e-6, err_msg=k)
        for k in ("gt_dynamic", "gt_static"):
            self.assert_interior_equal(got[k], self.want[k])
        # not an empty test: vehicles, road and lanes, and the ego's own footprint at the pivot
        self.assertTrue(got["gt_dynamic"].any())
        self.assertEqual(set(np.unique(got["gt_static"])), {0, 1, 2})
        self.assertEqual(got["gt_dynamic"][123, 131], 1)
        # and the files are OPV2V's, not the world's arrays: cords-based, lidar -> camera, centred maps
        with open(os.path.join(self.src, "1045", f"{STAMP}.yaml")) as f:
            doc = yaml.safe_load(f)
        self.assertFalse(np.allclose(doc["camera0"]["extrinsic"], self.arrays["extrinsics"][0, 0], atol=1e-3))
        self.assertNotEqual(doc["lidar_pose"][2], doc["true_ego_pos"][2])
        dyn = read_png(os.path.join(self.src, "1045", f"{STAMP}_bev_dynamic.png"))
        self.assertEqual(dyn[127, 127].tolist(), [255, 255, 255])
        self.assertFalse(np.array_equal(dyn[..., 0] > 0, self.arrays["gt_dynamic"][0] > 0))

    def test_official_convention(self):
        out, files, _ = self.convert("--convention", "official")
        _, got = load(os.path.join(out, files[0]))
        np.testing.assert_array_equal(got["images"], self.want["images"])
        np.testing.assert_allclose(got["poses"], self.want["poses"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(got["intrinsics"], self.want["intrinsics"], rtol=0, atol=1e-6)
        # reform_camera_param: camera (UE4 axes) -> the EGO vehicle (UE4, left-handed), for every
        # agent; built here from the world's right-handed frames alone
        ego = vehicle_to_world(self.scene.vehicles[0])
        for a in range(3):
            for c in range(4):
                cam_world = vehicle_to_world(self.scene.vehicles[a]) @ self.arrays["extrinsics"][a, c]
                want = MIRROR @ np.linalg.inv(ego) @ cam_world @ CV_TO_UE4.T
                np.testing.assert_allclose(got["extrinsics"][a, c], want, rtol=0, atol=1e-6, err_msg=(a, c))
        dyn, sta = opv2v_ground_truth(self.scene, 0)
        np.testing.assert_array_equal(got["gt_dynamic"], dyn)
        np.testing.assert_array_equal(got["gt_static"], sta)

    def test_ego_option(self):
        out, files, _ = self.convert("--ego", "641")
        _, got = load(os.path.join(out, files[0]))
        order = [1, 0, 2]    # 641 first, then 1045 and 650 in string order
        np.testing.assert_array_equal(got["images"], self.want["images"][order])
        for k in ("extrinsics", "poses"):
            np.testing.assert_allclose(got[k], self.want[k][order], rtol=0, atol=1e-6, err_msg=k)
        self.assert_interior_equal(got["gt_dynamic"], self.arrays["gt_dynamic"][1])
        self.assert_interior_equal(got["gt_static"], self.arrays["gt_static"][1])

    def test_frames_and_dynamic_map(self):
        src = shutil.copytree(self.src, os.path.join(tempfile.mkdtemp(dir=self.tmp), SCENARIO))
        for cav in CAV_IDS:
            d = os.path.join(src, cav)
            for name in os.listdir(d):
                shutil.copy(os.path.join(d, name), os.path.join(d, name.replace(STAMP, "000070")))
        # the second frame's vehicle map differs between bev_dynamic and bev_visibility_corp
        write_png(os.path.join(src, "1045", "000070_bev_dynamic.png"), np.zeros((256, 256, 3), np.uint8))
        _, files, _ = self.convert("--frames", "1", src=src)
        self.assertEqual(files, [f"{SCENARIO}_{STAMP}.scene.bin"])
        out, files, _ = self.convert(src=src)
        self.assertEqual(files, [f"{SCENARIO}_{STAMP}.scene.bin", f"{SCENARIO}_000070.scene.bin"])
        self.assertTrue(load(os.path.join(out, files[1]))[1]["gt_dynamic"].any())
        out, files, _ = self.convert("--dynamic-gt", "dynamic", src=src)
        self.assertFalse(load(os.path.join(out, files[1]))[1]["gt_dynamic"].any())
        self.assertTrue(load(os.path.join(out, files[0]))[1]["gt_dynamic"].any())

    def test_max_cav_and_missing_ground_truth(self):
        src = shutil.copytree(self.src, os.path.join(tempfile.mkdtemp(dir=self.tmp), SCENARIO))
        for extra in ("700", "710", "720"):
            shutil.copytree(os.path.join(src, "650"), os.path.join(src, extra))
        for name in os.listdir(os.path.join(src, "1045")):
            if "_bev_" in name:
                os.remove(os.path.join(src, "1045", name))
        out, files, stdout = self.convert(src=src)
        _, got = load(os.path.join(out, files[0]))
        self.assertEqual(got["poses"].shape, (5, 6))
        self.assertIn("dropped: 720", stdout)
        self.assertIn("no ground truth", stdout)
        self.assertNotIn("gt_dynamic", got)
        _, files, _ = self.convert("--max-cav", "2", src=src)

    def test_resize(self):
        out, files, _ = self.convert("--size", "24", "40")
        _, got = load(os.path.join(out, files[0]))
        self.assertEqual(got["images"].shape, (3, 4, 24, 40, 3))
        np.testing.assert_array_equal(got["images"][1, 2], conv.resize_like_opencv(self.want["images"][1, 2], 24, 40))
        np.testing.assert_allclose(got["intrinsics"], self.want["intrinsics"], rtol=0, atol=1e-6)  # kept, as there

    def test_world_command_line(self):
        from world.__main__ import main
        d = tempfile.mkdtemp(dir=self.tmp)
        with redirect_stdout(io.StringIO()):
            main(["opv2v", d, "--seed", "5", "--agents", "2", "--size", "16", "--cav-ids", "7,3"])
        folder = os.path.join(d, "world_5")
        self.assertEqual(sorted(os.listdir(folder)), ["3", "7"])
        self.assertEqual(len(os.listdir(os.path.join(folder, "7"))), 10)
        _, files, _ = self.convert("--ego", "7", src=folder)
        self.assertEqual(files, ["world_5_000000.scene.bin"])


@unittest.skipIf(torch is None, "torch / safetensors are not installed")
class TestHostile(unittest.TestCase):
    """Every fault: exit status 2, a message naming the file and what is wrong, nothing written."""

    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.mkdtemp()
        scene = Scene(SEED, 16, 3)
        cls.src = write_opv2v(scene, os.path.join(cls.tmp, "opv2v"), SCENARIO, STAMP, CAV_IDS)

    @classmethod
    def tearDownClass(cls):
        shutil.rmtree(cls.tmp)

    def broken(self, change):
        src = shutil.copytree(self.src, os.path.join(tempfile.mkdtemp(dir=self.tmp), SCENARIO))
        change(src)
        return src

    def refused(self, src, *expect, extra=(), out=None):
        out = out or os.path.join(tempfile.mkdtemp(dir=self.tmp), "out")
        existed = os.path.isdir(out)
        rc, _, err = run([src, out, *extra])
        self.assertEqual(rc, 2, err)
        for e in expect:
            self.assertIn(e, err)
        if existed:
            self.assertEqual(os.listdir(out), [])
        else:
            self.assertFalse(os.path.exists(out))
        return err

    def test_missing_camera_png(self):
        path = os.path.join("641", f"{STAMP}_camera2.png")
        src = self.broken(lambda s: os.remove(os.path.join(s, path)))
        self.refused(src, os.path.join(src, path), "missing", "camera 2 of CAV 641")

    def test_yaml_without_lidar_pose(self):
        path = os.path.join("650", f"{STAMP}.yaml")
        src = self.broken(lambda s: edit_yaml(os.path.join(s, path), lambda d: d.pop("lidar_pose")))
        self.refused(src, os.path.join(src, path), "no `lidar_pose` entry")

    def test_camera_without_intrinsic(self):
        path = os.path.join("1045", f"{STAMP}.yaml")
        src = self.broken(lambda s: edit_yaml(os.path.join(s, path), lambda d: d["camera1"].pop("intrinsic")))
        self.refused(src, os.path.join(src, path), "`camera1` has no `intrinsic`")

    def test_image_of_the_wrong_size(self):
        path = os.path.join("650", f"{STAMP}_camera3.png")
        src = self.broken(lambda s: write_png(os.path.join(s, path), np.zeros((16, 20, 3), np.uint8)))
        self.refused(src, os.path.join(src, path), "20 x 16 pixels", "16 x 16")

    def test_empty_folder(self):
        src = tempfile.mkdtemp(dir=self.tmp)
        self.refused(src, src, "no CAV folders")
        self.refused(os.path.join(src, "absent"), "does not exist")

    def test_timestamps_differ(self):
        path = os.path.join("641", f"{STAMP}.yaml")
        src = self.broken(lambda s: os.rename(os.path.join(s, path), os.path.join(s, "641", "000069.yaml")))
        self.refused(src, os.path.join(src, path), "timestamps differ")

    def test_more_faults(self):
        ego = os.path.join("1045", f"{STAMP}")
        cases = [
            (lambda s: write_bytes(os.path.join(s, ego + "_camera0.png"), b"not a png"),
             ego + "_camera0.png", "not a PNG file"),
            (lambda s: write_bytes(os.path.join(s, ego + ".yaml"), b"lidar_pose: [1, 2\n"),
             ego + ".yaml", "not a YAML file"),
            (lambda s: edit_yaml(os.path.join(s, ego + ".yaml"), lambda d: d.update(lidar_pose=[1, 2, 3])),
             ego + ".yaml", "not a list of 6 numbers"),
            (lambda s: edit_yaml(os.path.join(s, ego + ".yaml"), lambda d: d.pop("true_ego_pos")),
             ego + ".yaml", "no `true_ego_pos` entry"),
            (lambda s: edit_yaml(os.path.join(s, ego + ".yaml"), lambda d: d.pop("camera3")),
             ego + ".yaml", "no `camera3` entry"),
            (lambda s: edit_yaml(os.path.join(s, ego + ".yaml"),
                                 lambda d: d["camera0"].update(intrinsic=[[1, 0, 0], [0, 1, 0], [0, 0, 0]])),
             ego + ".yaml", "singular"),
            (lambda s: edit_yaml(os.path.join(s, ego + ".yaml"), lambda d: d["camera2"].update(extrinsic=[[1]])),
             ego + ".yaml", "`camera2.extrinsic` is not a 4 x 4 matrix"),
            (lambda s: os.remove(os.path.join(s, ego + "_bev_lane.png")), ego + "_bev_lane.png", "missing, while"),
            (lambda s: write_png(os.path.join(s, ego + "_bev_static.png"), np.zeros((128, 256, 3), np.uint8)),
             ego + "_bev_static.png", "256 x 128 pixels"),
            (lambda s: os.makedirs(os.path.join(s, "notes")), "notes", "not a CAV folder"),
        ]
        for change, path, what in cases:
            with self.subTest(what):
                src = self.broken(change)
                self.refused(src, os.path.join(src, path), what)
        src = self.broken(lambda s: None)
        self.refused(src, "no CAV folder '999' (--ego)", extra=["--ego", "999"])

    def test_a_later_frame_leaves_nothing_behind(self):
        def change(s):
            for cav in CAV_IDS:
                d = os.path.join(s, cav)
                for name in os.listdir(d):
                    shutil.copy(os.path.join(d, name), os.path.join(d, name.replace(STAMP, "000070")))
            os.remove(os.path.join(s, "650", "000070_camera1.png"))
        src = self.broken(change)
        out = tempfile.mkdtemp(dir=self.tmp)   # exists beforehand: stays, empty
        self.refused(src, os.path.join(src, "650", "000070_camera1.png"), out=out)

    def test_command_line_exit_status(self):
        src = tempfile.mkdtemp(dir=self.tmp)
        out = os.path.join(self.tmp, "cli_out")
        p = subprocess.run([sys.executable, os.path.join(TOOLS, "opv2v_to_scene.py"), src, out],
                           capture_output=True, text=True, timeout=60)
        self.assertEqual(p.returncode, 2)
        self.assertIn(f"{src}: no CAV folders", p.stderr)
        self.assertFalse(os.path.exists(out))


class TestLoaderRules(unittest.TestCase):
    def test_cav_order(self):
        # sorted as strings; a first negative id (a roadside unit) goes last, only the first
        self.assertEqual(conv.cav_order(["641", "1045", "650"]), ["1045", "641", "650"])
        self.assertEqual(conv.cav_order(["650", "-1", "641"]), ["641", "650", "-1"])
        self.assertEqual(conv.cav_order(["-2", "-1", "7"]), ["-2", "7", "-1"])
        self.assertEqual(conv.cav_order(["641", "1045", "650"], ego="650"), ["650", "1045", "641"])

    def test_poses(self):
        rng = np.random.default_rng(3)
        for _ in range(20):
            a = [*rng.normal(0, 50, 3), *rng.uniform(-80, 80, 3)]
            b = [*rng.normal(0, 50, 3), *rng.uniform(-80, 80, 3)]
            # docs/numerics.md section 2, as the world writes it
            np.testing.assert_allclose(conv.x_to_world(a), carla_matrix(a), atol=1e-12)
            np.testing.assert_allclose(conv.x1_to_x2(a, b), np.linalg.inv(carla_matrix(b)) @ carla_matrix(a),
                                       atol=1e-9)
            np.testing.assert_allclose(carla_pose_of(carla_matrix(a)), a, atol=1e-9)

    def test_yaml_floats(self):
        # load_yaml's extra resolver: exponents without a dot are floats
        path = os.path.join(tempfile.mkdtemp(), "f.yaml")
        with open(path, "w") as f:
            f.write("a: 1e5\nb: 2E-3\nc: 1.5\nd: 7\ne: .5\nf: '1e5'\n")
        self.assertEqual(conv.load_yaml(path), {"a": 1e5, "b": 2e-3, "c": 1.5, "d": 7, "e": 0.5, "f": "1e5"})
        shutil.rmtree(os.path.dirname(path))

    def test_grey_labels(self):
        # cvtColor(BGR2GRAY) > 0, in OpenCV's fixed point: faint blue or red is background
        px = np.array([[[0, 0, 1], [0, 0, 4], [0, 0, 5], [1, 0, 0], [2, 0, 0], [0, 1, 0], [255, 255, 255],
                        [0, 0, 0]]], dtype=np.uint8)
        self.assertEqual(conv.bgr2gray_label(px)[0].tolist(), [False, False, True, False, True, True, True, False])

    def test_pivot_shift(self):
        m = np.zeros((256, 256), np.uint8)
        m[127, 127] = 1
        out = conv.to_pivot(m)
        self.assertEqual(list(zip(*np.nonzero(out))), [(123, 131)])

    def test_resize(self):
        img = (np.arange(7 * 9 * 3) * 5 % 256).astype(np.uint8).reshape(7, 9, 3)
        np.testing.assert_array_equal(conv.resize_like_opencv(img, 7, 9), img)
        flat = np.full((5, 6, 3), 77, np.uint8)
        np.testing.assert_array_equal(conv.resize_like_opencv(flat, 13, 4), np.full((13, 4, 3), 77))
        even = img[:6, :8]
        x = even.astype(int)
        half = (x[0::2, 0::2] + x[0::2, 1::2] + x[1::2, 0::2] + x[1::2, 1::2] + 2) >> 2
        np.testing.assert_array_equal(conv.resize_like_opencv(even, 3, 4), half)
        ramp = np.array([[[0] * 3, [255] * 3]], np.uint8)
        self.assertEqual(conv.resize_like_opencv(ramp, 1, 4)[0, :, 0].tolist(), [0, 64, 191, 255])


def _png(width, height, colour, depth, rows, palette=None, interlace=0):
    """A PNG of already filtered rows (bytes, each with its filter type first)."""
    data = SIGNATURE + _chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, interlace))
    if palette is not None:
        data += _chunk(b"PLTE", bytes(np.asarray(palette, np.uint8).ravel()))
    return data + _chunk(b"IDAT", zlib.compress(b"".join(rows))) + _chunk(b"IEND", b"")


def _filter_rows(img, types):
    """PNG filters of every row of a u8 [H, W, C] image, row r with types[r % len(types)]."""
    h, w, ch = img.shape
    rows, prev = [], np.zeros(w * ch, np.int32)
    for r in range(h):
        t, cur = types[r % len(types)], img[r].reshape(-1).astype(np.int32)
        left = np.concatenate([np.zeros(ch, np.int32), cur[:-ch]])
        upleft = np.concatenate([np.zeros(ch, np.int32), prev[:-ch]])
        p = left + prev - upleft
        pa, pb, pc = abs(p - left), abs(p - prev), abs(p - upleft)
        paeth = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, prev, upleft))
        pred = [np.zeros_like(cur), left, prev, (left + prev) // 2, paeth][t]
        rows.append(bytes([t]) + ((cur - pred) & 255).astype(np.uint8).tobytes())
        prev = cur
    return rows


class TestPngReader(unittest.TestCase):
    def setUp(self):
        self.dir = tempfile.mkdtemp()

    def tearDown(self):
        shutil.rmtree(self.dir)

    def read(self, data):
        path = os.path.join(self.dir, "x.png")
        with open(path, "wb") as f:
            f.write(data)
        return read_png(path)

    def test_filters(self):
        rng = np.random.default_rng(0)
        img = rng.integers(0, 256, (11, 13, 3), dtype=np.uint8)
        for types in ([0], [1], [2], [3], [4], [0, 1, 2, 3, 4, 4, 3], [2, 1]):
            np.testing.assert_array_equal(self.read(_png(13, 11, 2, 8, _filter_rows(img, types))), img, str(types))
        rgba = rng.integers(0, 256, (6, 5, 4), dtype=np.uint8)
        np.testing.assert_array_equal(self.read(_png(5, 6, 6, 8, _filter_rows(rgba, [4, 3]))), rgba[..., :3])

    def test_formats(self):
        rng = np.random.default_rng(1)
        grey = rng.integers(0, 256, (4, 6, 1), dtype=np.uint8)
        np.testing.assert_array_equal(self.read(_png(6, 4, 0, 8, _filter_rows(grey, [4]))), np.repeat(grey, 3, 2))
        wide = rng.integers(0, 65536, (3, 5, 3), dtype=np.uint16)   # 16-bit: the high byte
        rows = [b"\0" + wide[r].astype(">u2").tobytes() for r in range(3)]
        np.testing.assert_array_equal(self.read(_png(5, 3, 2, 16, rows)), (wide >> 8).astype(np.uint8))
        pal = rng.integers(0, 256, (4, 3), dtype=np.uint8)           # 2-bit palette indices
        idx = rng.integers(0, 4, (3, 7))
        packed = [b"\0" + bytes(int("".join(f"{v:02b}" for v in list(r) + [0]), 2).to_bytes(2, "big")) for r in idx]
        np.testing.assert_array_equal(self.read(_png(7, 3, 3, 2, packed, palette=pal)), pal[idx])
        bits = rng.integers(0, 2, (2, 9))                             # 1-bit grey: 0 or 255
        packed = [b"\0" + int("".join(map(str, list(r) + [0] * 7)), 2).to_bytes(2, "big") for r in bits]
        np.testing.assert_array_equal(self.read(_png(9, 2, 0, 1, packed))[..., 0], bits * 255)

    @unittest.skipIf(Image is None, "Pillow is not installed")
    def test_against_pillow(self):
        rng = np.random.default_rng(2)
        base = np.clip(np.linspace(0, 200, 40)[None, :, None] + rng.normal(0, 20, (30, 40, 3)), 0, 255).astype(np.uint8)
        for mode in ("RGB", "L", "LA", "RGBA", "P", "1"):
            img = Image.fromarray(base)
            img = img.quantize(19) if mode == "P" else img.convert(mode)
            path = os.path.join(self.dir, f"{mode}.png")
            img.save(path)
            np.testing.assert_array_equal(read_png(path), np.asarray(Image.open(path).convert("RGB")), mode)

    def test_faults(self):
        good = _png(2, 2, 2, 8, [b"\0" + bytes(6)] * 2)
        cases = [(b"GIF89a", "not a PNG file"), (good[:40], "truncated"),
                 (good[:20] + bytes([good[20] ^ 1]) + good[21:], "CRC mismatch"),
                 (_png(2, 2, 2, 8, [b"\0" + bytes(6)] * 2, interlace=1), "interlaced"),
                 (_png(2, 2, 2, 8, [b"\x07" + bytes(6)] * 2), "filter type 7"),
                 (_png(2, 2, 2, 8, [b"\0" + bytes(6)]), "truncated image data"),
                 (_png(2, 1, 3, 8, [b"\0\0\5"], palette=[[1, 2, 3]]), "palette index 5"),
                 (_png(2, 2, 2, 3, [b"\0" + bytes(6)] * 2), "bit depth 3")]
        for data, what in cases:
            with self.subTest(what):
                with self.assertRaises(PngError) as e:
                    self.read(data)
                self.assertIn(what, str(e.exception))


if __name__ == "__main__":
    unittest.main()
