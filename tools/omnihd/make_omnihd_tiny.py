"""Writes a tiny OmniHD-Scenes-format dataset straight from the layout as the public devkit
(TJRadarLab/OmniHD-Scenes, newscenes_devkit/) reads it, plus the values a reader must get
from it (expected.json), computed here with numpy only -- independently of the Rust reader.

Layout (docs/omnihd.md): <root>/<clip>/radars/<radar>/<timestamp_us>.bin (float32 x 8: x, y, z,
v_r, power, motion_state, SNR, valid_flag; sensor frame), <root>/<clip>/lidar/
lidar_top_compensation/<timestamp_us>.bin (float32 x 6, ego frame), <root>/v1.0-trainval/
{sample, sample_data, annotations, ego_pose, imu_data, sensor_calibration, meta,
scene_split}.json.

Usage: python3 -m venv /tmp/ohvenv && /tmp/ohvenv/bin/pip install numpy
       /tmp/ohvenv/bin/python tools/omnihd/make_omnihd_tiny.py [OUT]
OUT defaults to hyperdet-data/tests/fixtures/omnihd_tiny.
"""
import json
import math
import os
import shutil
import sys

import numpy as np

OUT = sys.argv[1] if len(sys.argv) > 1 else os.path.join(
    os.path.dirname(__file__), "..", "..", "hyperdet-data", "tests", "fixtures", "omnihd_tiny")
VERSION = "v1.0-trainval"
CLIP = "1693714828633418"
RADARS = ["radar_front", "radar_left_front", "radar_right_front",
          "radar_back", "radar_left_back", "radar_right_back"]
LIDAR = "lidar_top_compensation"
T0 = 1693714828700000
N_SYNC = 5                      # sync records at 10 Hz
KEYFRAMES = [0, 2, 4]           # the annotated ones (samples)


def rot_zyx(yaw, pitch=0.0, roll=0.0):
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def rigid(r, t):
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    return m


# Mounting of the six radars (our own numbers, roughly a passenger car's corners).
MOUNTS = {
    "radar_front": rigid(rot_zyx(0.0, 0.02), [3.6, 0.0, 0.6]),
    "radar_left_front": rigid(rot_zyx(math.radians(60)), [3.3, 0.9, 0.6]),
    "radar_right_front": rigid(rot_zyx(math.radians(-60)), [3.3, -0.9, 0.6]),
    "radar_back": rigid(rot_zyx(math.pi), [-1.0, 0.0, 0.6]),
    "radar_left_back": rigid(rot_zyx(math.radians(120)), [-0.7, 0.9, 0.6]),
    "radar_right_back": rigid(rot_zyx(math.radians(-120)), [-0.7, -0.9, 0.6]),
}
V_EGO = np.array([8.0, 0.3, 0.0])   # ego velocity in the ego frame
YAW_RATE = 0.05


def ego_pose(t_us):
    """ego -> global at t (a gentle left curve; a small pitch so poses are not level)."""
    dt = (t_us - T0) * 1e-6
    yaw = 0.4 + YAW_RATE * dt
    pos = np.array([1000.0, 2000.0, 10.0]) + dt * (rot_zyx(0.4) @ V_EGO)
    return rigid(rot_zyx(yaw, 0.01, -0.005), pos)


def radar_time(k, i):
    return T0 + 100000 * k - 7000 - 3000 * i   # each radar a few ms before the LiDAR


def main():
    if os.path.exists(OUT):
        shutil.rmtree(OUT)
    tdir = os.path.join(OUT, VERSION)
    os.makedirs(tdir)
    rng = np.random.default_rng(17)
    sample, sample_data, ego_poses, imu, annotations = [], [], [], [], []
    expected = {"clip": CLIP, "version": VERSION, "radar": {}, "lidar": {}, "samples": [],
                "imu": {}}
    sync_tokens = [str(T0 + 100000 * k) for k in range(N_SYNC)]
    for k in range(N_SYNC):
        tok = sync_tokens[k]
        rec = {"token": tok, "prev": sync_tokens[k - 1] if k > 0 else "",
               "next": sync_tokens[k + 1] if k + 1 < N_SYNC else "",
               "lidar": {}, "radars": {}, "ego_pose": {}}
        # LiDAR, ego frame, 6 floats per point.
        t_l = int(tok)
        lp = np.array([[10.0 + k, 2.0, -1.5, 0.3, 7.0, 0.0],
                       [-4.0, -3.0 - k, 0.2, 0.9, 3.0, 1.0]], dtype=np.float32)
        rel = f"{CLIP}/lidar/{LIDAR}/{t_l}.bin"
        os.makedirs(os.path.dirname(os.path.join(OUT, rel)), exist_ok=True)
        lp.tofile(os.path.join(OUT, rel))
        rec["lidar"][LIDAR] = rel
        rec["ego_pose"][LIDAR] = str(t_l)
        readings = [(LIDAR, t_l)]
        expected["lidar"][rel] = {"timestamp": t_l, "xyz": lp[:, :3].tolist(),
                                  "intensity": lp[:, 3].tolist()}
        for i, radar in enumerate(RADARS):
            t_r = radar_time(k, i)
            n = 3 if (radar == "radar_front" and k == 4) else 2
            pts = np.zeros((n, 8), dtype=np.float32)
            pts[:, 0] = rng.uniform(5, 40, n)
            pts[:, 1] = rng.uniform(-8, 8, n)
            pts[:, 2] = rng.uniform(-1, 2, n)
            pts[:, 3] = rng.uniform(-10, 10, n)     # v_r
            pts[:, 4] = rng.uniform(40, 90, n)      # power
            pts[:, 5] = rng.integers(0, 2, n)       # motion_state
            pts[:, 6] = rng.uniform(5, 30, n)       # SNR
            pts[:, 7] = 1.0                         # valid_flag
            if n == 3:
                pts[2, 7] = 0.0                     # the one invalid point
            rel = f"{CLIP}/radars/{radar}/{t_r}.bin"
            os.makedirs(os.path.dirname(os.path.join(OUT, rel)), exist_ok=True)
            pts.tofile(os.path.join(OUT, rel))
            rec["radars"][radar] = rel
            rec["ego_pose"][radar] = str(t_r)
            readings.append((radar, t_r))
            valid = pts[pts[:, 7] != 0]
            p = valid[:, :3].astype(np.float64)
            ego = (MOUNTS[radar][:3, :3] @ p.T).T + MOUNTS[radar][:3, 3]
            expected["radar"][rel] = {
                "channel": radar, "timestamp": t_r, "invalid": int(n - len(valid)),
                "xyz_sensor": valid[:, :3].tolist(), "xyz_ego": ego.tolist(),
                "doppler": valid[:, 3].tolist(), "power": valid[:, 4].tolist(),
            }
        for sensor, t in readings:
            ego_poses.append({"token": str(t), "scene_token": CLIP,
                              "pose": ego_pose(t).reshape(-1).tolist()})
            dt = (t - T0) * 1e-6
            vel = (V_EGO + [0.0, 0.0, 0.0]).tolist()
            vel[0] += 0.5 * dt    # slowly accelerating
            imu.append({"token": str(t), "scene_token": CLIP,
                        "acc_xyz": [0.5, 0.0, 9.81], "gyro_xyz": [0.001, -0.002, YAW_RATE],
                        "velocity_ego": vel})
            expected["imu"][str(t)] = {"velocity": vel, "rates_ypr": [YAW_RATE, -0.002, 0.001]}
        sample_data.append(rec)
    # Samples and annotations (ego frame of the keyframe LiDAR pose).
    tracks = {   # id -> (category, base centre, size {x: length, y: width, z}, yaw, per-frame motion)
        1: ("suv", [12.0, 3.0, 0.8], [4.6, 1.9, 1.6], 0.1, [1.5, 0.2, 0.0]),
        2: ("pedestrian", [6.0, -5.0, 0.9], [0.7, 0.8, 1.7], 1.2, [0.0, 0.3, 0.0]),
        3: ("bus", [-20.0, 4.0, 1.5], [11.0, 2.6, 3.1], -3.0, [0.8, 0.0, 0.0]),
        4: ("cyclist", [25.0, -12.0, 0.9], [1.8, 0.6, 1.6], 2.0, [0.0, 0.0, 0.0]),
        5: ("rider", [-8.0, 9.0, 0.9], [1.9, 0.9, 1.6], -1.0, [0.5, -0.5, 0.0]),
    }
    present = {0: [1, 2, 3, 5], 2: [1, 2, 4, 5], 4: [1, 3, 5]}
    centres_global = {}
    for j, k in enumerate(KEYFRAMES):
        tok = sync_tokens[k]
        sample.append({"token": tok, "timestamp": int(tok), "scene_token": CLIP,
                       "prev": sync_tokens[KEYFRAMES[j - 1]] if j > 0 else "",
                       "next": sync_tokens[KEYFRAMES[j + 1]] if j + 1 < len(KEYFRAMES) else "",
                       "frame_idx": j})
        pose = ego_pose(int(tok))
        boxes = []
        for tid in present[k]:
            cat, c, s, yaw, mv = tracks[tid]
            centre = (np.array(c) + k * np.array(mv)).tolist()
            vis = 0 if (tid == 2 and k == 2) else 1
            boxes.append({"center": dict(zip("xyz", centre)), "size": dict(zip("xyz", s)),
                          "rotation": {"x": 0.0, "y": 0.0, "z": yaw + 0.05 * k},
                          "visibility": vis, "category": cat, "id": tid,
                          "num_lidar_pts": 10 * tid, "num_radar_pts": tid})
            centres_global[(tok, tid)] = (pose @ np.array(centre + [1.0]))[:3]
        annotations.append({"token": tok, "annotations": boxes})
    # Expected boxes, velocity by the devkit's box_velocity (centred difference in the global
    # frame between the neighbouring samples, matched by track id, times as its
    # `1e-6 * int(token)`; into the ego frame via global_to_ego).
    cls = {"suv": "car", "pedestrian": "pedestrian", "bus": "large_vehicle", "cyclist": None,
           "rider": "rider"}
    for j, k in enumerate(KEYFRAMES):
        tok = sync_tokens[k]
        prev = sync_tokens[KEYFRAMES[j - 1]] if j > 0 else None
        nxt = sync_tokens[KEYFRAMES[j + 1]] if j + 1 < len(KEYFRAMES) else None
        g2e = np.linalg.inv(ego_pose(int(tok)))
        out = []
        for b in annotations[j]["annotations"]:
            tid = b["id"]
            a = (prev, tid) in centres_global if prev else False
            z = (nxt, tid) in centres_global if nxt else False
            if a and z:
                v = (centres_global[(nxt, tid)] - centres_global[(prev, tid)]) / (
                    1e-6 * int(nxt) - 1e-6 * int(prev))
            elif a:
                v = (centres_global[(tok, tid)] - centres_global[(prev, tid)]) / (
                    1e-6 * int(tok) - 1e-6 * int(prev))
            elif z:
                v = (centres_global[(nxt, tid)] - centres_global[(tok, tid)]) / (
                    1e-6 * int(nxt) - 1e-6 * int(tok))
            else:
                v = np.array([np.nan] * 3)
            v_ego = g2e[:3, :3] @ v
            out.append({"id": tid, "category": b["category"], "class": cls[b["category"]],
                        "center": [b["center"][c] for c in "xyz"],
                        "wlh": [b["size"]["y"], b["size"]["x"], b["size"]["z"]],
                        "yaw": b["rotation"]["z"], "visibility": b["visibility"],
                        "num_lidar_pts": b["num_lidar_pts"], "num_radar_pts": b["num_radar_pts"],
                        "velocity_ego": [None if math.isnan(x) else x for x in v_ego[:2]]})
        expected["samples"].append({"token": tok, "timestamp": int(tok),
                                    "global_from_ego": ego_pose(int(tok)).tolist(),
                                    "boxes": out})
    calib = {r: {"radar2ego": MOUNTS[r].reshape(-1).tolist()} for r in RADARS}
    calib["camera_front"] = {"camera2ego": np.eye(4).tolist(), "intrinsic": np.eye(3).tolist(),
                             "distortion": [0.0] * 5}
    tables = {
        "sample": sample, "sample_data": sample_data, "annotations": annotations,
        "ego_pose": ego_poses, "imu_data": imu,
        "sensor_calibration": [{"token": CLIP, "calib": calib}],
        "meta": [{"token": CLIP, "meta": {"weather": "sunny", "lighting": "day"}}],
        "scene_split": {"train": [CLIP], "val": []},
    }
    for name, rows in tables.items():
        with open(os.path.join(tdir, f"{name}.json"), "w") as f:
            json.dump(rows, f, indent=1)
    expected["mounts"] = {r: MOUNTS[r].tolist() for r in RADARS}
    with open(os.path.join(OUT, "expected.json"), "w") as f:
        json.dump(expected, f, indent=1)


if __name__ == "__main__":
    main()
