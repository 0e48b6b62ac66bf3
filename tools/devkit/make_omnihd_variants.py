"""Writes variants of an OmniHD-Scenes dataset's tables, has the official OmniHD-Scenes devkit
load each one, and commits what it saw as a fixture for the Rust test
`hyperdet-data/tests/omnihd_variants.rs` (`reads_every_variant_as_the_devkit_does`).

The base is `hyperdet-data/tests/fixtures/omnihd_tiny` (its tables, written without this
project's reader). A variant is stored as the tables it changes (written in full) plus the names
of the tables it removes; a dataset is the base's point files and tables with those applied,
assembled the same way here and in the Rust test.

The devkit is `newscenes_devkit/newscenes.py` of the public OmniHD-Scenes repository
(TJRadarLab/OmniHD-Scenes, commit d94fcef), used from a checkout outside this repository
(DEVKIT_DIR). What it does with a dataset, in order, is the verdict:

1. `NewScenes(version, dataroot)`: `json.load` of every table and the token index (every row of
   sample, sample_data, annotations, sensor_calibration and meta needs `token`; ego_pose and
   imu_data rows `scene_token` and `token`);
2. `get_annotation_box(token)` of every sample: the boxes (center, size, `rotation.z`,
   `visibility`, `category`, `id`) and their velocities (`box_velocity`: the centres of the
   previous and next samples through their ego poses, times `int(token) * 1e-6`);
3. `int(sample['timestamp'])` where a sample has one: the mmdet3d plugin of the same repository
   reads it so (its converter copies `sample['timestamp']` into the infos and the dataset does
   `int(info['timestamp'])`; the plugin needs mmdet3d and is not run here).

Either all of this succeeds (`devkit_loads`) or it raises (`devkit_error`). For a variant it
loads, what it read (every box, the times) must equal what it read of the base, except for the
fields a variant declares it changes (`reads_differ`: visibility's JSON type); the script stops
otherwise, so that the Rust test can hold the project's reading of the variant to its reading of
the base. Every reading is recorded (`reading`, `base_reading`): the times (`int(token)`, and
`int(timestamp)` where there is one) and the boxes.

Usage (throwaway venv: numpy pyquaternion nuscenes-devkit opencv-python-headless scikit-learn
pillow matplotlib from PyPI):
    python make_omnihd_variants.py DEVKIT_DIR hyperdet-data/tests/fixtures/omnihd_tiny \
        hyperdet-data/tests/fixtures/omnihd_variants
"""
import copy
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import traceback

VERSION = 'v1.0-trainval'
TABLES = ['sample', 'sample_data', 'annotations', 'ego_pose', 'imu_data', 'sensor_calibration',
          'meta', 'scene_split']


def timestamps_as_strings(t):
    """Every timestamp as a decimal string."""
    for s in t['sample']:
        s['timestamp'] = str(s['timestamp'])
    return {'sample'}


def timestamps_in_every_int_form(t):
    """Timestamps in forms Python's int() accepts: padded with whitespace, a leading +,
    underscores between digits, a float with no fraction, a float with one (int() truncates)."""
    forms = [lambda v: f' \t+{v}\n', lambda v: f'{v:_d}', lambda v: v + 0.5]
    for s, f in zip(t['sample'], forms):
        s['timestamp'] = f(s['timestamp'])
    return {'sample'}


def timestamps_as_floats(t):
    """Timestamps as JSON numbers with a fraction part of zero."""
    for s in t['sample']:
        s['timestamp'] = float(s['timestamp'])
    return {'sample'}


def timestamps_absent(t):
    """No sample has a timestamp (the devkit times samples by int(token))."""
    for s in t['sample']:
        del s['timestamp']
    return {'sample'}


def extra_keys_everywhere(t):
    """Extra keys of every JSON type in every record of every table and in every box."""
    def extra(r, note):
        r['x_note'] = note
        r['x_number'] = 0.5
        r['x_flag'] = True
        r['x_null'] = None
        r['x_nested'] = {'list': [1, 'two', None, {'deep': [3.0]}], 'empty': {}}
    for name, rows in t.items():
        if isinstance(rows, list):
            for i, r in enumerate(rows):
                extra(r, f'{name} {i}')
    for a in t['annotations']:
        for i, b in enumerate(a['annotations']):
            extra(b, f'box {i}')
            b['center']['x_note'] = 'centre'
    for c in t['sensor_calibration']:
        for cal in c['calib'].values():
            cal['x_note'] = 'calibration'
    t['scene_split']['x_unused_split'] = []
    return {'sample', 'sample_data', 'annotations', 'ego_pose', 'imu_data',
            'sensor_calibration', 'meta', 'scene_split'}


def optional_keys_absent(t):
    """Keys the devkit never reads left out: frame_idx, num_lidar_pts, num_radar_pts,
    rotation.x/y, cameras, meta's meta."""
    for s in t['sample']:
        del s['frame_idx']
    for a in t['annotations']:
        for b in a['annotations']:
            del b['num_lidar_pts'], b['num_radar_pts']
            del b['rotation']['x'], b['rotation']['y']
    for r in t['sample_data']:
        r.pop('cameras', None)
    for m in t['meta']:
        del m['meta']
    return {'sample', 'annotations', 'sample_data', 'meta'}


def empty_splits(t):
    """Empty split lists (val, and a test split)."""
    t['scene_split']['val'] = []
    t['scene_split']['test'] = []
    return {'scene_split'}


def sample_without_boxes(t):
    """A sample whose annotation list is empty (the devkit's box_velocity cannot transform an
    empty array of centres; the project reads it as a keyframe without boxes)."""
    t['annotations'][1]['annotations'] = []
    return {'annotations'}


def visibility_bool(t):
    """visibility as JSON booleans."""
    for a in t['annotations']:
        for b in a['annotations']:
            b['visibility'] = bool(b['visibility'])
    return {'annotations'}


def visibility_float(t):
    """visibility as JSON floats (1.0 / 0.0)."""
    for a in t['annotations']:
        for b in a['annotations']:
            b['visibility'] = float(b['visibility'])
    return {'annotations'}


def null_velocities(t):
    """Boxes with velocity keys that are null (the devkit computes velocities from centres)."""
    for a in t['annotations']:
        for i, b in enumerate(a['annotations']):
            b['velocity'] = None if i % 2 == 0 else [None, None, None]
    return {'annotations'}


def ids_as_strings(t):
    """Track ids as strings in every sample."""
    for a in t['annotations']:
        for b in a['annotations']:
            b['id'] = str(b['id'])
    return {'annotations'}


def timestamp_not_an_int(t):
    """BAD: a sample's timestamp is a string int() refuses."""
    t['sample'][1]['timestamp'] = '1693714828.9e6'
    return {'sample'}


def timestamp_null(t):
    """BAD: a sample's timestamp is null."""
    t['sample'][2]['timestamp'] = None
    return {'sample'}


def sample_without_token(t):
    """BAD: a sample record without its token."""
    del t['sample'][1]['token']
    return {'sample'}


def ego_pose_without_scene_token(t):
    """BAD: an ego pose without its scene token."""
    del t['ego_pose'][3]['scene_token']
    return {'ego_pose'}


def box_without_center(t):
    """BAD: a box without its center."""
    del t['annotations'][2]['annotations'][1]['center']
    return {'annotations'}


def box_rotation_as_string(t):
    """BAD: a box's rotation.z is a string (Quaternion(radians=...) refuses it)."""
    t['annotations'][0]['annotations'][2]['rotation']['z'] = '0.5'
    return {'annotations'}


def pose_as_string(t):
    """BAD: the ego pose of a keyframe is a string."""
    t['ego_pose'][0]['pose'] = ' '.join(map(str, t['ego_pose'][0]['pose']))
    return {'ego_pose'}


def no_meta_table(t):
    """BAD: meta.json absent (the devkit opens it)."""
    del t['meta']
    return set()


def truncated_annotations(t):
    """BAD: annotations.json cut in the middle of a record."""
    return {'annotations': json.dumps(t['annotations'], indent=1)[:700]}


VARIANTS = [timestamps_as_strings, timestamps_in_every_int_form, timestamps_as_floats,
            timestamps_absent,
            extra_keys_everywhere, optional_keys_absent, empty_splits, sample_without_boxes, visibility_bool,
            visibility_float, null_velocities, ids_as_strings, timestamp_not_an_int,
            timestamp_null, sample_without_token, ego_pose_without_scene_token,
            box_without_center, box_rotation_as_string, pose_as_string, no_meta_table,
            truncated_annotations]

# Variants whose devkit reading differs from the base's only in these fields.
READS_DIFFER = {'visibility_bool': ['visibility'], 'visibility_float': ['visibility']}


def load_base(base):
    d = os.path.join(base, VERSION)
    return {n: json.load(open(os.path.join(d, n + '.json'))) for n in TABLES}


def assemble(base, tables, raw, out):
    """The dataset of a variant: the base's point files, then its tables."""
    for e in os.listdir(base):
        src = os.path.join(base, e)
        if os.path.isdir(src) and e != VERSION:
            shutil.copytree(src, os.path.join(out, e))
    os.makedirs(os.path.join(out, VERSION))
    for n, rows in tables.items():
        with open(os.path.join(out, VERSION, n + '.json'), 'w') as f:
            f.write(raw.get(n) or json.dumps(rows, indent=1))


# Run in a child process (the devkit imports cv2, matplotlib, ...): prints the reading as JSON.
READER = r'''
import json, math, sys
sys.path.insert(0, sys.argv[1])
from newscenes_devkit.newscenes import NewScenes
ns = NewScenes(version=sys.argv[3], dataroot=sys.argv[2], verbose=False)
def num(v):
    v = float(v)
    return None if math.isnan(v) else round(v, 9)
out = []
for s in ns.sample:
    boxes = ns.get_annotation_box(s['token'])
    r = {'token': s['token'], 'time_us': int(s['token'])}
    if 'timestamp' in s:
        r['timestamp'] = int(s['timestamp'])
    r['boxes'] = [{'center': [num(x) for x in b.center], 'wlh': [num(x) for x in b.wlh],
                   'yaw': num(b.orientation.yaw_pitch_roll[0]),
                   'visibility': repr(b.visibility), 'visible': bool(b.visibility == 1),
                   'name': b.name, 'id': str(b.track_id),
                   'velocity': [num(x) for x in b.velocity]} for b in boxes]
    out.append(r)
print(json.dumps(out))
'''


def devkit_read(devkit, root):
    p = subprocess.run([sys.executable, '-c', READER, devkit, root, VERSION],
                       capture_output=True, text=True)
    if p.returncode != 0:
        last = [l for l in p.stderr.strip().splitlines() if l.strip()][-1]
        return None, last.replace(root, '<dataset>')
    return json.loads(p.stdout.strip().splitlines()[-1]), None


def main(devkit, base, out):
    base_tables = load_base(base)
    with tempfile.TemporaryDirectory() as tmp:
        assemble(base, base_tables, {}, tmp)
        base_read, err = devkit_read(devkit, tmp)
        if base_read is None:
            sys.exit(f'the devkit does not load the base: {err}')
    if os.path.isdir(out):
        shutil.rmtree(out)
    os.makedirs(out)
    manifest = {'devkit': 'OmniHD-Scenes newscenes_devkit/newscenes.py at commit d94fcef',
                'base': 'omnihd_tiny', 'version': VERSION, 'variants': []}
    for fn in VARIANTS:
        t = copy.deepcopy(base_tables)
        changed = fn(t)
        raw = changed if isinstance(changed, dict) else {}
        changed = set(changed)
        removed = sorted(set(TABLES) - set(t))
        vdir = os.path.join(out, fn.__name__)
        os.makedirs(vdir)
        for n in sorted(changed):
            with open(os.path.join(vdir, n + '.json'), 'w') as f:
                f.write(raw.get(n) or json.dumps(t[n], indent=1))
        entry = {'name': fn.__name__, 'what': ' '.join(fn.__doc__.split()),
                 'changed': sorted(changed), 'removed': removed}
        with tempfile.TemporaryDirectory() as tmp:
            assemble(base, t, raw, tmp)
            read, err = devkit_read(devkit, tmp)
        entry['devkit_loads'] = read is not None
        if read is None:
            entry['devkit_error'] = err
        else:
            differ = READS_DIFFER.get(fn.__name__)
            same = strip(read) == strip(base_read)
            if differ:
                entry['reads_differ'] = differ
            elif not same:
                sys.exit(f'{fn.__name__}: the devkit reads this variant differently')
            entry['reading'] = read
        print(fn.__name__, entry['devkit_loads'], entry.get('devkit_error', ''))
        manifest['variants'].append(entry)
    manifest['base_reading'] = base_read
    with open(os.path.join(out, 'manifest.json'), 'w') as f:
        json.dump(manifest, f, indent=1)
        f.write('\n')


def strip(read):
    """A reading less the timestamp key (present or not, it is the token's time here)."""
    return [{k: v for k, v in r.items() if k != 'timestamp'} for r in read]


if __name__ == '__main__':
    main(*sys.argv[1:4])
