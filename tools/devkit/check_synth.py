"""Checks a synthetic-world dataset (`hyperdet synth`) with the official truckscenes-devkit 1.2.0.

Loads the dataset with `TruckScenes(...)` (version auto-detection as the devkit does), walks every
scene's samples through the `next` links, and for every sample:
- reads every radar and LiDAR keyframe file with the devkit's own loaders
  (`RadarPointCloud.from_file`, `LidarPointCloud.from_file`) and the radar window with
  `RadarPointCloud.from_file_multisweep` (reference channel LIDAR_LEFT), and checks that all
  values are finite and plausible (radar: at most 800 returns, range < 250 m, |v_d| < 100 m/s,
  RCS in [-60, 60] dBsm; LiDAR: range < 300 m, timestamps equal to the sample_data timestamp);
- checks the boxes: `get_boxes` of the LIDAR_LEFT keyframe returns one box per annotation, every
  box has a positive size and a unit quaternion, `box_velocity` is finite wherever the devkit's
  own time-gap rule allows (NaN only without neighbours within 1.5 s, centred 3 s), categories are TruckScenes categories, the ego trailer is there;
- recounts every annotation's `num_lidar_pts` / `num_radar_pts` with the devkit's
  `points_in_box` on the keyframe clouds taken to the global frame (calibration, then ego pose)
  and compares them with the tables;
- reads every other sample_data file (sweeps) with the devkit loaders.
Optionally (`--bev OUT.png`) draws a bird's-eye view of one sample from what the devkit loaded
(LiDAR grey, the six radars' 0.5 s windows: static returns red, moving ones blue by their
Doppler against the ego motion; devkit boxes green),
to look at. The devkit's own renderer needs open3d and OpenCV, which this check avoids; the
PNG is written with numpy and zlib only.

Usage (throwaway venv with truckscenes-devkit==1.2.0):
    python check_synth.py DATAROOT [--bev OUT.png] [--bev-sample N]
Exits non-zero on the first failed check; prints a summary otherwise.
"""
import argparse
import struct
import sys
import zlib

import numpy as np
from pyquaternion import Quaternion
from truckscenes import TruckScenes
from truckscenes.utils.data_classes import LidarPointCloud, RadarPointCloud
from truckscenes.utils.geometry_utils import points_in_box


def fail(msg):
    print(f"FAIL: {msg}")
    sys.exit(1)


def to_global(ts, sd, pc):
    cs = ts.get('calibrated_sensor', sd['calibrated_sensor_token'])
    pose = ts.get('ego_pose', sd['ego_pose_token'])
    pc.rotate(Quaternion(cs['rotation']).rotation_matrix)
    pc.translate(np.array(cs['translation']))
    pc.rotate(Quaternion(pose['rotation']).rotation_matrix)
    pc.translate(np.array(pose['translation']))
    return pc


def check_radar(pc, where):
    p = pc.points
    if p.shape[0] != 7:
        fail(f"{where}: radar cloud has {p.shape[0]} fields, expected 7")
    if p.shape[1] > 800:
        fail(f"{where}: {p.shape[1]} radar returns (> 800)")
    if not np.all(np.isfinite(p)):
        fail(f"{where}: non-finite radar values")
    r = np.linalg.norm(p[:3], axis=0)
    if p.shape[1] and r.max() > 250:
        fail(f"{where}: radar range {r.max():.1f} m")
    vd = np.sum(p[3:6] * p[:3], axis=0) / np.maximum(r, 1e-6)
    if p.shape[1] and np.abs(vd).max() > 100:
        fail(f"{where}: Doppler {np.abs(vd).max():.1f} m/s")
    if p.shape[1] and (p[6].min() < -60 or p[6].max() > 60):
        fail(f"{where}: RCS out of [-60, 60]")


def check_lidar(pc, sd, where):
    p = pc.points
    if p.shape[0] != 4:
        fail(f"{where}: LiDAR cloud has {p.shape[0]} fields, expected 4")
    if not np.all(np.isfinite(p)):
        fail(f"{where}: non-finite LiDAR values")
    if p.shape[1] and np.linalg.norm(p[:3], axis=0).max() > 300:
        fail(f"{where}: LiDAR range > 300 m")
    if p.shape[1] and not np.all(pc.timestamps == sd['timestamp']):
        fail(f"{where}: LiDAR point timestamps differ from the sample_data timestamp")


def write_png(path, rgb):
    h, w, _ = rgb.shape
    raw = b''.join(b'\x00' + rgb[y].tobytes() for y in range(h))

    def chunk(kind, data):
        c = struct.pack('>I', len(data)) + kind + data
        return c + struct.pack('>I', zlib.crc32(kind + data) & 0xffffffff)
    png = b'\x89PNG\r\n\x1a\n' + chunk(b'IHDR', struct.pack('>IIBBBBB', w, h, 8, 2, 0, 0, 0))
    png += chunk(b'IDAT', zlib.compress(raw, 6)) + chunk(b'IEND', b'')
    open(path, 'wb').write(png)


def write_bev(ts, s, radar, lidar, path, half=100.0, res=0.2):
    """BEV in the LIDAR_LEFT keyframe's ego frame: x up, y left."""
    ref = ts.get('sample_data', s['data']['LIDAR_LEFT'])
    pose = ts.get('ego_pose', ref['ego_pose_token'])
    q = Quaternion(pose['rotation'])
    n = int(2 * half / res)
    img = np.full((n, n, 3), 255, np.uint8)

    def ego(points_global):
        p = points_global - np.array(pose['translation']).reshape(3, 1)
        return np.dot(q.inverse.rotation_matrix, p)

    def plot(p, color, size=0):
        u = ((half - p[0]) / res).astype(int)
        v = ((half - p[1]) / res).astype(int)
        for du in range(-size, size + 1):
            for dv in range(-size, size + 1):
                uu, vv = u + du, v + dv
                ok = (uu >= 0) & (uu < n) & (vv >= 0) & (vv < n)
                img[uu[ok], vv[ok]] = color
    for ch in lidar:
        sd = ts.get('sample_data', s['data'][ch])
        pc = to_global(ts, sd, LidarPointCloud.from_file(ts.get_sample_data_path(sd['token'])))
        plot(ego(pc.points[:3]), (170, 170, 170))
    # The radar windows (0.5 s), sweep by sweep: each return is static when its Doppler matches
    # -u . v_sensor for the sweep's ego motion (chassis table), moving (blue) otherwise.
    for ch in radar:
        sd = ts.get('sample_data', s['data'][ch])
        for _ in range(11):
            pc = RadarPointCloud.from_file(ts.get_sample_data_path(sd['token']))
            cs = ts.get('calibrated_sensor', sd['calibrated_sensor_token'])
            m = ts.getclosest('ego_motion_chassis', sd['timestamp'])
            lever = np.array(cs['translation'])
            v_ego = np.array([m['vx'] - m['yaw_rate'] * lever[1], m['vy'] + m['yaw_rate'] * lever[0], 0.0])
            v_s = np.dot(Quaternion(cs['rotation']).inverse.rotation_matrix, v_ego)
            p = pc.points
            u = p[:3] / np.maximum(np.linalg.norm(p[:3], axis=0), 1e-6)
            vd = np.sum(p[3:6] * u, axis=0)
            moving = np.abs(vd + np.dot(v_s, u)) > 1.0
            g = ego(to_global(ts, sd, pc).points[:3])
            plot(g[:, ~moving], (220, 40, 40), 1)
            plot(g[:, moving], (40, 40, 230), 1)
            if sd['prev'] == '':
                break
            sd = ts.get('sample_data', sd['prev'])
    for b in ts.get_boxes(ref['token']):
        c = ego(b.corners()[:, [0, 1, 5, 4, 0]])
        for k in range(4):
            t = np.linspace(0, 1, 200)
            seg = c[:, k:k + 1] + (c[:, k + 1:k + 2] - c[:, k:k + 1]) * t
            plot(seg, (0, 160, 0))
    write_png(path, img)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('root')
    ap.add_argument('--bev', default=None)
    ap.add_argument('--bev-sample', type=int, default=0)
    a = ap.parse_args()
    ts = TruckScenes(version=None, dataroot=a.root, verbose=False)
    categories = {c['name'] for c in ts.category}
    radar = sorted(s['channel'] for s in ts.sensor if s['modality'] == 'radar')
    lidar = sorted(s['channel'] for s in ts.sensor if s['modality'] == 'lidar')
    n_samples = n_boxes = n_files = 0
    n_radar_pts = n_lidar_pts = 0
    mismatch_lidar = mismatch_radar = 0
    ego_trailers = 0
    for scene in ts.scene:
        tok = scene['first_sample_token']
        seen = 0
        while tok:
            s = ts.get('sample', tok)
            seen += 1
            n_samples += 1
            for ch in radar + lidar:
                if ch not in s['data']:
                    fail(f"sample {tok}: no keyframe data for {ch}")
            # Keyframe clouds, checked and taken to the global frame.
            glob_radar, glob_lidar = [], []
            for ch in radar:
                sd = ts.get('sample_data', s['data'][ch])
                pc = RadarPointCloud.from_file(ts.get_sample_data_path(sd['token']))
                check_radar(pc, sd['filename'])
                n_radar_pts += pc.points.shape[1]
                glob_radar.append(to_global(ts, sd, pc).points[:3])
                multi, times = RadarPointCloud.from_file_multisweep(
                    ts, s, ch, 'LIDAR_LEFT', nsweeps=11, min_distance=0.0)
                if not np.all(np.isfinite(multi.points)) or not np.all(np.isfinite(times)):
                    fail(f"sample {tok} {ch}: non-finite multisweep values")
                if times.size and (times.min() < -0.05 or times.max() > 0.6):
                    fail(f"sample {tok} {ch}: multisweep time lags {times.min()}..{times.max()}")
            for ch in lidar:
                sd = ts.get('sample_data', s['data'][ch])
                pc = LidarPointCloud.from_file(ts.get_sample_data_path(sd['token']))
                check_lidar(pc, sd, sd['filename'])
                n_lidar_pts += pc.points.shape[1]
                glob_lidar.append(to_global(ts, sd, pc).points[:3])
            glob_radar = np.concatenate(glob_radar, axis=1) if glob_radar else np.zeros((3, 0))
            glob_lidar = np.concatenate(glob_lidar, axis=1) if glob_lidar else np.zeros((3, 0))
            # Boxes.
            boxes = ts.get_boxes(s['data']['LIDAR_LEFT'])
            if len(boxes) != len(s['anns']):
                fail(f"sample {tok}: {len(boxes)} boxes for {len(s['anns'])} annotations")
            for ann_tok in s['anns']:
                ann = ts.get('sample_annotation', ann_tok)
                b = ts.get_box(ann_tok)
                n_boxes += 1
                if b.name not in categories:
                    fail(f"annotation {ann_tok}: unknown category {b.name}")
                if b.name == 'vehicle.ego_trailer':
                    ego_trailers += 1
                if not (np.all(b.wlh > 0) and abs(np.linalg.norm(ann['rotation']) - 1) < 1e-6):
                    fail(f"annotation {ann_tok}: size {b.wlh} / rotation {ann['rotation']}")
                v = ts.box_velocity(ann_tok)
                # The devkit gives NaN without neighbours or when they are more than 1.5 s
                # (centred: 3 s) apart (an object unseen for a while); otherwise finite.
                near = []
                for nb in (ann['prev'], ann['next']):
                    if nb:
                        t_nb = ts.get('sample', ts.get('sample_annotation', nb)['sample_token'])['timestamp']
                        near.append(abs(t_nb - s['timestamp']) * 1e-6)
                limit = 3.0 if len(near) == 2 else 1.5
                expect_finite = bool(near) and (max(near) if len(near) == 1 else sum(near)) <= limit
                if expect_finite and np.any(np.isnan(v)):
                    fail(f"annotation {ann_tok}: NaN velocity with neighbours {near}")
                if not np.any(np.isnan(v)) and np.linalg.norm(v[:2]) > 60:
                    fail(f"annotation {ann_tok}: velocity {v}")
                nl = int(points_in_box(b, glob_lidar).sum())
                nr = int(points_in_box(b, glob_radar).sum())
                mismatch_lidar += nl != ann['num_lidar_pts']
                mismatch_radar += nr != ann['num_radar_pts']
                if abs(nl - ann['num_lidar_pts']) > 2 or abs(nr - ann['num_radar_pts']) > 2:
                    fail(f"annotation {ann_tok} ({b.name}): devkit counts lidar {nl} radar {nr}, "
                         f"tables {ann['num_lidar_pts']} / {ann['num_radar_pts']}")
            tok = s['next']
        if seen != scene['nbr_samples']:
            fail(f"scene {scene['name']}: {seen} samples, nbr_samples {scene['nbr_samples']}")
    # Every file once with the devkit loaders.
    for sd in ts.sample_data:
        path = ts.get_sample_data_path(sd['token'])
        if sd['sensor_modality'] == 'radar':
            check_radar(RadarPointCloud.from_file(path), sd['filename'])
        elif sd['sensor_modality'] == 'lidar':
            check_lidar(LidarPointCloud.from_file(path), sd, sd['filename'])
        n_files += 1
    if ego_trailers != n_samples:
        fail(f"{ego_trailers} ego-trailer boxes for {n_samples} samples")
    if a.bev:
        samples = []
        for scene in ts.scene:
            tok = scene['first_sample_token']
            while tok:
                samples.append(tok)
                tok = ts.get('sample', tok)['next']
        write_bev(ts, ts.get('sample', samples[a.bev_sample % len(samples)]), radar, lidar, a.bev)
        print(f"wrote {a.bev}")
    print(f"devkit {ts.version}: {len(ts.scene)} scenes, {n_samples} samples, {n_files} files read, "
          f"{n_boxes} boxes ({ego_trailers} ego trailers), keyframe radar {n_radar_pts} / LiDAR "
          f"{n_lidar_pts} points; point counts differing from the tables: LiDAR {mismatch_lidar}, "
          f"radar {mismatch_radar} of {n_boxes}")


if __name__ == '__main__':
    main()
