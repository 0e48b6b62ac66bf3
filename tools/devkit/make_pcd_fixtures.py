"""Writes PCD fixtures with pypcd4 (an independent writer) in the three encodings, with every
scalar type, a COUNT-3 field and an organised (width x height) cloud, plus `expected.json`:
the values as pypcd4 itself reads them back. `hyperdet-data/tests/pcd_fixtures.rs` checks that
this project reads exactly the same values.

Usage: python make_pcd_fixtures.py OUT_DIR
"""
import json
import os
import sys

import numpy as np
import pypcd4

rng = np.random.default_rng(11)


def main(out):
    os.makedirs(out, exist_ok=True)
    n = 64
    types = [np.int8, np.uint8, np.int16, np.uint16, np.int32, np.uint32, np.int64, np.uint64,
             np.float32, np.float64]
    cols, names = [], []
    for t in types:
        if np.issubdtype(t, np.integer):
            info = np.iinfo(t)
            lo, hi = max(info.min, -2**40), min(info.max, 2**40)
            v = rng.choice(rng.integers(lo, hi, 8, dtype=np.int64), n).astype(t)
            v[0], v[1] = info.min if info.min > -2**53 else -2**53, info.max if info.max < 2**53 else 2**53
        else:
            v = rng.choice((rng.standard_normal(8) * 1000).astype(t), n)
            v[0] = 0.0
        cols.append(v)
        names.append('f_' + np.dtype(t).name)
    expected = {}
    for enc in [pypcd4.Encoding.ASCII, pypcd4.Encoding.BINARY, pypcd4.Encoding.BINARY_COMPRESSED]:
        pc = pypcd4.PointCloud.from_points(cols, names, types)
        path = os.path.join(out, f'all_types_{enc.value}.pcd')
        pc.save(path, encoding=enc)
        back = pypcd4.PointCloud.from_path(path)
        expected[os.path.basename(path)] = {
            'width': int(back.metadata.width), 'height': int(back.metadata.height),
            'fields': {f: [repr(x) if isinstance(x, float) else int(x) for x in back.pc_data[f].tolist()]
                       for f in back.fields},
        }
        # Organised 4 x 3 cloud with a COUNT 3 field.
        xyz = (np.round(rng.uniform(-5, 5, (12, 3)) * 2) / 2).astype(np.float32)
        normal = (np.round(rng.uniform(-1, 1, (12, 3)) * 4) / 4).astype(np.float32)
        # pypcd4 lays out a COUNT > 1 field in binary_compressed as one block per component,
        # PCL (the format's reference) as one block of point-major values: they disagree, so
        # the COUNT 3 field is only written in ascii and binary, where both agree.
        count = 1 if enc == pypcd4.Encoding.BINARY_COMPRESSED else 3
        md = pypcd4.MetaData(fields=('x', 'y', 'z', 'normal'), size=(4, 4, 4, 4),
                             type=('F', 'F', 'F', 'F'), count=(1, 1, 1, count), width=4,
                             height=3, points=12)
        arr = np.zeros(12, dtype=md.build_dtype())
        arr['x'], arr['y'], arr['z'] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        if count == 1:
            arr['normal'] = normal[:, 0]
        else:
            for c in range(3):
                arr[f'normal__{c:04d}'] = normal[:, c]
        pc2 = pypcd4.PointCloud(md, arr)
        path2 = os.path.join(out, f'organised_{enc.value}.pcd')
        pc2.save(path2, encoding=enc)
        back2 = pypcd4.PointCloud.from_path(path2)
        if count == 1:
            normals = back2.pc_data['normal']
        else:
            normals = np.stack([back2.pc_data[f'normal__{c:04d}'] for c in range(3)], axis=1)
        expected[os.path.basename(path2)] = {
            'width': int(back2.metadata.width), 'height': int(back2.metadata.height),
            'count': count,
            'fields': {'x': [repr(float(v)) for v in back2.pc_data['x']],
                       'normal': [repr(float(v)) for v in np.asarray(normals).reshape(-1)]},
        }
    with open(os.path.join(out, 'expected.json'), 'w') as f:
        json.dump(expected, f, indent=1)
    print('wrote', sorted(expected))


if __name__ == '__main__':
    main(sys.argv[1])
