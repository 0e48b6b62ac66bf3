"""Reads a TruckScenes-format dataset with the official truckscenes-devkit (1.2.0) and writes
what the devkit sees as JSON: for every sample, the multi-sweep radar cloud of each radar
channel in the LIDAR_LEFT keyframe sensor frame (devkit `RadarPointCloud.from_file_multisweep`,
positions and rotated velocities, with time lags), every keyframe LiDAR file's point count and
sums (devkit `LidarPointCloud.from_file`), and every annotation's global box and
`box_velocity`. It also reads every sample_data file once with the devkit loaders.

The Rust test `hyperdet-data/tests/devkit_parity.rs` compares the project's own reading of the
same dataset against this output (committed as a fixture).

Usage (throwaway venv with truckscenes-devkit==1.2.0):
    python devkit_view.py DATAROOT VERSION OUT.json
"""
import json
import sys

import numpy as np
from truckscenes import TruckScenes
from truckscenes.utils.data_classes import LidarPointCloud, RadarPointCloud


def main(root, version, out):
    ts = TruckScenes(version=version, dataroot=root, verbose=False)
    radar = sorted(s['channel'] for s in ts.sensor if s['modality'] == 'radar')
    lidar = sorted(s['channel'] for s in ts.sensor if s['modality'] == 'lidar')
    # Every file must load with the devkit's own readers.
    n_files = 0
    for sd in ts.sample_data:
        path = ts.get_sample_data_path(sd['token'])
        if sd['sensor_modality'] == 'radar':
            RadarPointCloud.from_file(path)
        elif sd['sensor_modality'] == 'lidar':
            LidarPointCloud.from_file(path)
        n_files += 1
    samples = []
    for scene in ts.scene:
        tok = scene['first_sample_token']
        while tok:
            s = ts.get('sample', tok)
            entry = {'token': tok, 'radar': {}, 'lidar': {}, 'boxes': []}
            for ch in radar:
                pc, times = RadarPointCloud.from_file_multisweep(
                    ts, s, ch, 'LIDAR_LEFT', nsweeps=12, min_distance=0.0)
                entry['radar'][ch] = {
                    'points': np.round(pc.points.T.astype(np.float64), 6).tolist(),
                    'time_lag': np.round(times[0].astype(np.float64), 6).tolist(),
                }
            for ch in lidar:
                pc = LidarPointCloud.from_file(ts.get_sample_data_path(s['data'][ch]))
                entry['lidar'][ch] = {
                    'n': int(pc.points.shape[1]),
                    'sum': [float(v) for v in pc.points.astype(np.float64).sum(axis=1)],
                    'ts_min': int(pc.timestamps.min()) if pc.points.shape[1] else 0,
                    'ts_max': int(pc.timestamps.max()) if pc.points.shape[1] else 0,
                }
            for ann_tok in s['anns']:
                b = ts.get_box(ann_tok)
                v = ts.box_velocity(ann_tok)
                entry['boxes'].append({
                    'token': ann_tok,
                    'name': b.name,
                    'center': b.center.tolist(),
                    'wlh': b.wlh.tolist(),
                    'yaw': float(b.orientation.yaw_pitch_roll[0]),
                    'velocity': [None if np.isnan(x) else float(x) for x in v],
                })
            samples.append(entry)
            tok = s['next']
    json.dump({'version': ts.version, 'files_read': n_files, 'samples': samples}, open(out, 'w'))
    print(f'devkit read {n_files} files, {len(samples)} samples')


if __name__ == '__main__':
    main(*sys.argv[1:4])
