"""A world scene written in OPV2V's folder layout, so that tools/opv2v_to_scene.py can be tested
end to end (and the world fed to tools that read OPV2V):

    SCENARIO/<cav id>/<timestamp>.yaml
    SCENARIO/<cav id>/<timestamp>_camera0.png .. _camera3.png
    SCENARIO/<cav id>/<timestamp>_bev_dynamic.png, _bev_visibility.png, _bev_visibility_corp.png,
                      _bev_static.png, _bev_lane.png

Each of the world's own conventions (scenes.py) is converted to OPV2V's, as the OpenCDA data
dumper wrote its yaml files and OpenCOOD's logreplay map manager its BEV maps:
* `lidar_pose` [x, y, z, roll, yaw, pitch], CARLA's left-handed world, degrees: the world's
  poses already are that (scenes.carla_pose). `true_ego_pos` (and `predicted_ego_pos`): the
  vehicle's own pose, on the ground (z 0), which the official camera loader reads.
* `camera{i}`: `cords`, the camera's CARLA pose with UE4 camera axes (x forward, y right, z up)
  in the left-handed world, made from the world's camera -> own vehicle extrinsic (OpenCV camera
  axes, right-handed vehicle frame); `extrinsic`, lidar -> camera (UE4 axes) as OpenCDA's
  dumper computes it, inv(M(cords)) M(lidar_pose); `intrinsic`, K as it is. Cameras 0..3 are
  the world's front, left, right, back.
* BEV maps: 256 x 256 cells of 0.390625 m, row 0 the front, column 0 the left, 3-channel
  white-on-black PNGs, the vehicle at the map's centre (cell 127.5, 127.5) instead of the
  world's STTF pivot (123.5, 131.5). (OpenCOOD's rasteriser puts the vehicle at pixel
  raster_size // 2 = 128 in OpenCV's pixel-centre coordinates, half a cell further back and
  right; the world uses the exact centre so that the converter's whole-cell shift back to the
  pivot is exact.) `bev_static` is the road with its markings, `bev_lane` the markings;
  `bev_dynamic`, `bev_visibility` and `bev_visibility_corp` all hold every vehicle's footprint
  (the world has no visibility labels).
* `vehicles`: every other vehicle of the town as an OPV2V box entry (location, angle as [roll,
  yaw, pitch], extent, center, speed), for the official loader's box code; the converter does
  not read it.
"""
import math
import os

import numpy as np
import yaml

from .png import write_png
from .scenes import GT_SIZE, gt_dynamic, gt_static

# OPV2V's BEV maps are centred on the vehicle (see the module docstring)
CENTRE = (GT_SIZE - 1) / 2.0
# y mirrored: CARLA's left-handed frames <-> the world's right-handed ones
MIRROR = np.diag([1.0, -1.0, 1.0, 1.0])
# OpenCV camera axes (x right, y down, z forward) -> UE4 camera axes (x forward, y right, z up)
CV_TO_UE4 = np.array([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def carla_matrix(pose):
    """4x4 frame -> CARLA world of a pose [x, y, z, roll, yaw, pitch] (degrees), the formula of
    docs/numerics.md section 2."""
    x, y, z, roll, yaw, pitch = (float(v) for v in pose)
    r, w, p = math.radians(roll), math.radians(yaw), math.radians(pitch)
    cr, sr, cw, sw, cp, sp = math.cos(r), math.sin(r), math.cos(w), math.sin(w), math.cos(p), math.sin(p)
    m = np.eye(4)
    m[:3, :3] = [[cp * cw, cw * sp * sr - sw * cr, -cw * sp * cr - sw * sr],
                 [sw * cp, sw * sp * sr + cw * cr, -sw * sp * cr + cw * sr],
                 [sp, -cp * sr, cp * cr]]
    m[:3, 3] = (x, y, z)
    return m


def carla_pose_of(m):
    """[x, y, z, roll, yaw, pitch] (degrees) of a rigid 4x4 in carla_matrix's form (pitch within
    +-90 degrees)."""
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, m[2, 0]))))
    yaw = math.degrees(math.atan2(m[1, 0], m[0, 0]))
    roll = math.degrees(math.atan2(-m[2, 1], m[2, 2]))
    return [float(m[0, 3]), float(m[1, 3]), float(m[2, 3]), roll + 0.0, yaw + 0.0, pitch + 0.0]  # no -0.0


def _wrap(deg):
    return (deg + 180.0) % 360.0 - 180.0


def _mask_png(path, mask):
    write_png(path, np.repeat((np.asarray(mask, dtype=np.uint8) * 255)[..., None], 3, axis=2))


def _floats(a):
    return [float(v) for v in np.asarray(a, dtype=np.float64).ravel()]


def _rows(m):
    return [_floats(row) for row in np.asarray(m, dtype=np.float64)]


def frame_yaml(scene, k, cav_ids):
    """The yaml dict of scene agent k."""
    pose = _floats(scene.poses[k])
    true = [pose[0], pose[1], 0.0, pose[3], pose[4], pose[5]]
    lidar = carla_matrix(pose)
    doc = {"lidar_pose": pose, "true_ego_pos": true, "predicted_ego_pos": list(true), "ego_speed": 0.0}
    for c in range(scene.extrinsics.shape[1]):
        # camera (OpenCV axes) -> right-handed world, then to CARLA's frames and UE4 camera axes
        cam_world = MIRROR @ scene.camera_to_world(k, c) @ CV_TO_UE4.T
        cords = carla_pose_of(cam_world)
        doc[f"camera{c}"] = {"cords": cords,
                             "extrinsic": _rows(np.linalg.inv(carla_matrix(cords)) @ lidar),
                             "intrinsic": _rows(scene.intrinsics[k, c])}
    own = scene.agents[k]
    ids = {i: int(cav_ids[scene.agents.index(i)]) if i in scene.agents else 10000 + i
           for i in range(len(scene.town.vehicles))}
    vehicles = {}
    for i, v in enumerate(scene.town.vehicles):
        if i == own:
            continue
        vehicles[ids[i]] = {"angle": [0.0, _wrap(-math.degrees(v["yaw"])), 0.0],
                            "center": [0.0, 0.0, float(v["height"]) / 2],
                            "extent": [float(v["length"]) / 2, float(v["width"]) / 2, float(v["height"]) / 2],
                            "location": [float(v["x"]), -float(v["y"]), 0.0], "speed": 0.0}
    doc["vehicles"] = vehicles
    return doc


def write_opv2v(scene, root, scenario=None, timestamp="000000", cav_ids=None, images=None):
    """Write one frame of `scene` (a scenes.Scene) as `root`/`scenario`/<cav id>/... in
    OPV2V's layout (module docstring). `cav_ids`: one folder name per agent, ego first (default
    1000, 1001, ...; the official loader takes the first in string order as the ego); `images`:
    the scene's rendered [N, 4, S, S, 3] images if already at hand. Returns the scenario folder."""
    n = len(scene.agents)
    cav_ids = [str(1000 + k) for k in range(n)] if cav_ids is None else [str(c) for c in cav_ids]
    if len(cav_ids) != n or len(set(cav_ids)) != n:
        raise ValueError(f"need {n} distinct CAV ids, got {cav_ids}")
    scenario = f"world_{scene.seed}" if scenario is None else str(scenario)
    images = scene.images() if images is None else np.asarray(images)
    folder = os.path.join(root, scenario)
    for k, cav in enumerate(cav_ids):
        d = os.path.join(folder, cav)
        os.makedirs(d, exist_ok=True)
        stem = os.path.join(d, timestamp)
        with open(stem + ".yaml", "w") as f:
            yaml.safe_dump(frame_yaml(scene, k, cav_ids), f, default_flow_style=False, sort_keys=True)
        for c in range(images.shape[1]):
            write_png(f"{stem}_camera{c}.png", images[k, c])
        v = scene.vehicles[k]
        dyn = gt_dynamic(scene.town, v, CENTRE, CENTRE)
        sta = gt_static(scene.town, v, CENTRE, CENTRE)
        for name in ("bev_dynamic", "bev_visibility", "bev_visibility_corp"):
            _mask_png(f"{stem}_{name}.png", dyn)
        _mask_png(f"{stem}_bev_static.png", sta >= 1)
        _mask_png(f"{stem}_bev_lane.png", sta == 2)
    return folder


def opv2v_ground_truth(scene, k=0):
    """(gt_dynamic, gt_static) u8 [256, 256] of agent k as write_opv2v places them (the vehicle
    at the centre), in our class codes."""
    v = scene.vehicles[k]
    return gt_dynamic(scene.town, v, CENTRE, CENTRE), gt_static(scene.town, v, CENTRE, CENTRE)
