"""Writes a small TruckScenes-format dataset with the devkit's conventions, independently of
this project: JSON tables written by hand here and point files written by pypcd4 (radar in all
three encodings, with shuffled field order and an extra field; LiDAR binary_compressed with
per-point uint64 timestamps). The ego turns and pitches, the sensors are rotated, so every
part of the pose composition matters.

The Rust test `hyperdet-data/tests/devkit_parity.rs` reads it with this project and compares
against what the official devkit reads from it (`devkit_view.py`).

Usage: python make_devkit_style_dataset.py OUT_DIR
"""
import json
import math
import os
import sys

import numpy as np
import pypcd4
from pyquaternion import Quaternion

rng = np.random.default_rng(7)
VERSION = 'v1.2-mini'


def tok(*parts):
    import hashlib
    return hashlib.md5('/'.join(map(str, parts)).encode()).hexdigest()


def q_list(q):
    return [float(q.w), float(q.x), float(q.y), float(q.z)]


def main(out):
    os.makedirs(os.path.join(out, VERSION), exist_ok=True)
    t0 = 1_696_000_000_000_000
    radars = [('RADAR_LEFT_FRONT', (6.1, 1.25, 0.7), 28.0, pypcd4.Encoding.ASCII),
              ('RADAR_RIGHT_FRONT', (6.1, -1.25, 0.7), -32.0, pypcd4.Encoding.BINARY),
              ('RADAR_LEFT_BACK', (-7.5, 1.3, 0.8), 155.0, pypcd4.Encoding.BINARY_COMPRESSED)]
    lidars = [('LIDAR_LEFT', (5.0, 1.4, 2.1), 40.0), ('LIDAR_TOP_FRONT', (6.0, 0.0, 3.6), -3.0)]
    tables = {k: [] for k in ['attribute', 'calibrated_sensor', 'category', 'ego_motion_cabin',
                              'ego_motion_chassis', 'ego_pose', 'instance', 'sample',
                              'sample_annotation', 'sample_data', 'scene', 'sensor', 'visibility',
                              'weather_annotation']}
    for i, lvl in enumerate(['v0-40', 'v40-60', 'v60-80', 'v80-100']):
        tables['visibility'].append({'token': str(i + 1), 'level': lvl, 'description': ''})
    for a in ['vehicle.moving', 'vehicle.parked', 'pedestrian.moving']:
        tables['attribute'].append({'token': tok('attr', a), 'name': a, 'description': ''})
    for i, c in enumerate(['vehicle.car', 'vehicle.ego_trailer', 'human.pedestrian.adult']):
        tables['category'].append({'token': tok('cat', c), 'name': c, 'description': '', 'index': i})
    tables['weather_annotation'].append({'token': tok('weather'), 'rain': 0.0, 'fog': 0.25, 'daytime': 1.0})

    def ego(t):
        s = (t - t0) * 1e-6
        yaw = 0.3 + 0.08 * s          # turning left at 0.08 rad/s
        pitch = 0.01 * math.sin(s)
        x = 691000.0 + 15.0 * s * math.cos(yaw)
        y = 5336000.0 + 15.0 * s * math.sin(yaw)
        q = Quaternion(axis=[0, 0, 1], angle=yaw) * Quaternion(axis=[0, 1, 0], angle=pitch)
        return [x, y, 120.0 + 0.1 * s], q

    n_key = 3
    key_t = [t0 + 500_000 + k * 500_000 for k in range(n_key)]
    samples = [tok('sample', k) for k in range(n_key)]
    scene = tok('scene')
    for k in range(n_key):
        tables['sample'].append({'token': samples[k], 'timestamp': key_t[k], 'scene_token': scene,
                                 'prev': samples[k - 1] if k else '',
                                 'next': samples[k + 1] if k + 1 < n_key else ''})
    tables['scene'].append({'token': scene, 'name': 'scene-' + tok('log') + '-3',
                            'description': 'weather.overcast;area.city', 'log_token': '',
                            'nbr_samples': n_key, 'first_sample_token': samples[0],
                            'last_sample_token': samples[-1],
                            'weather_annotation_token': tok('weather')})
    t_end = key_t[-1]
    t = t0
    while t <= t_end:
        for table in ['ego_motion_chassis', 'ego_motion_cabin']:
            tables[table].append({'token': tok(table, t), 'timestamp': t, 'vx': 15.0, 'vy': 0.0,
                                  'vz': 0.0, 'ax': 0.0, 'ay': 0.0, 'az': 0.0, 'yaw': 0.0,
                                  'pitch': 0.0, 'roll': 0.0, 'yaw_rate': 0.08,
                                  'pitch_rate': 0.0, 'roll_rate': 0.0})
        t += 10_000

    def add_sensor(ch, modality, pos, yaw_deg, period, phase, write):
        tables['sensor'].append({'token': tok('sensor', ch), 'channel': ch, 'modality': modality})
        q = Quaternion(axis=[0, 0, 1], degrees=yaw_deg) * Quaternion(axis=[1, 0, 0], degrees=1.5)
        tables['calibrated_sensor'].append({'token': tok('cs', ch), 'sensor_token': tok('sensor', ch),
                                            'translation': list(pos), 'rotation': q_list(q),
                                            'camera_intrinsic': []})
        times = list(range(t0 + phase, t_end + period, period))
        key_idx = [min(range(len(times)), key=lambda i: abs(times[i] - kt)) for kt in key_t]
        toks = [tok('sd', ch, i) for i in range(len(times))]
        for i, ts in enumerate(times):
            is_key = i in key_idx
            owner = key_idx.index(i) if is_key else next((k for k, kt in enumerate(key_t) if kt >= ts), n_key - 1)
            folder = 'samples' if is_key else 'sweeps'
            fn = f'{folder}/{ch}/{ch}_{ts}.pcd'
            tr, qe = ego(ts)
            tables['ego_pose'].append({'token': tok('pose', toks[i]), 'translation': tr,
                                       'rotation': q_list(qe), 'timestamp': ts})
            tables['sample_data'].append({'token': toks[i], 'sample_token': samples[owner],
                                          'ego_pose_token': tok('pose', toks[i]),
                                          'calibrated_sensor_token': tok('cs', ch), 'filename': fn,
                                          'fileformat': 'pcd', 'width': 0, 'height': 0,
                                          'timestamp': ts, 'is_key_frame': is_key,
                                          'prev': toks[i - 1] if i else '',
                                          'next': toks[i + 1] if i + 1 < len(times) else ''})
            os.makedirs(os.path.join(out, folder, ch), exist_ok=True)
            write(os.path.join(out, fn), ts)

    def write_radar(enc):
        def w(path, ts):
            n = int(rng.integers(3, 25))
            cols = {
                'rcs': rng.uniform(-10, 30, n).astype(np.float32),
                'x': rng.uniform(2, 150, n).astype(np.float32),
                'y': rng.uniform(-60, 60, n).astype(np.float32),
                'z': rng.uniform(-2, 4, n).astype(np.float32),
                'vrel_x': rng.uniform(-30, 5, n).astype(np.float32),
                'vrel_y': rng.uniform(-3, 3, n).astype(np.float32),
                'vrel_z': rng.uniform(-0.5, 0.5, n).astype(np.float32),
                'snr': rng.integers(0, 60, n).astype(np.uint16),
            }
            names = ['rcs', 'z', 'x', 'snr', 'vrel_y', 'y', 'vrel_x', 'vrel_z']
            pc = pypcd4.PointCloud.from_points([cols[k] for k in names], names,
                                               [cols[k].dtype for k in names])
            pc.save(path, encoding=enc)
        return w

    def write_lidar(path, ts):
        n = int(rng.integers(150, 300))
        xyz = rng.uniform(-60, 60, (n, 3)).astype(np.float32)
        xyz[:, 2] = rng.uniform(-2, 3, n)
        inten = rng.uniform(0, 255, n).astype(np.float32)
        stamps = (ts - 50_000 + np.sort(rng.integers(0, 100_000, n))).astype(np.uint64)
        pc = pypcd4.PointCloud.from_points([xyz[:, 0], xyz[:, 1], xyz[:, 2], inten, stamps],
                                           ['x', 'y', 'z', 'intensity', 'timestamp'],
                                           [np.float32, np.float32, np.float32, np.float32, np.uint64])
        pc.save(path, encoding=pypcd4.Encoding.BINARY_COMPRESSED)

    for i, (ch, pos, yaw, enc) in enumerate(radars):
        add_sensor(ch, 'radar', pos, yaw, 50_000, 9_000 * i, write_radar(enc))
    for i, (ch, pos, yaw) in enumerate(lidars):
        add_sensor(ch, 'lidar', pos, yaw, 100_000, 0 if ch == 'LIDAR_LEFT' else 4_000, write_lidar)

    # Annotations: a car that turns, a pedestrian seen on two keyframes only, the ego trailer.
    objs = [('vehicle.car', [1.9, 4.6, 1.5], 'vehicle.moving', range(n_key)),
            ('human.pedestrian.adult', [0.6, 0.7, 1.8], 'pedestrian.moving', range(1, n_key)),
            ('vehicle.ego_trailer', [2.5, 13.6, 4.0], 'vehicle.moving', range(n_key))]
    for j, (cat, wlh, attr, ks) in enumerate(objs):
        ks = list(ks)
        inst = tok('inst', j)
        atoks = [tok('ann', j, k) for k in ks]
        tables['instance'].append({'token': inst, 'category_token': tok('cat', cat),
                                   'nbr_annotations': len(ks), 'first_annotation_token': atoks[0],
                                   'last_annotation_token': atoks[-1]})
        for n, k in enumerate(ks):
            s = (key_t[k] - t0) * 1e-6
            c = [691030.0 + 9.0 * s + 3 * j, 5336010.0 + 2.0 * s * s - 4 * j, 121.0]
            q = Quaternion(axis=[0, 0, 1], angle=0.2 + 0.3 * s + j)
            tables['sample_annotation'].append({
                'token': atoks[n], 'sample_token': samples[k], 'instance_token': inst,
                'attribute_tokens': [tok('attr', attr)], 'visibility_token': str(1 + (j + k) % 4),
                'translation': c, 'size': wlh, 'rotation': q_list(q),
                'num_lidar_pts': 20 + j, 'num_radar_pts': j,
                'prev': atoks[n - 1] if n else '', 'next': atoks[n + 1] if n + 1 < len(ks) else ''})
    for name, rows in tables.items():
        with open(os.path.join(out, VERSION, name + '.json'), 'w') as f:
            json.dump(rows, f, indent=2)
    print('wrote', {k: len(v) for k, v in tables.items()})


if __name__ == '__main__':
    main(sys.argv[1])
