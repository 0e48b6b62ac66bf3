"""Writes variants of a TruckScenes dataset's tables that differ only where the official devkit
does not look (or that are genuinely broken), has truckscenes-devkit 1.2.0 load each one, and
commits what it saw as a fixture for the Rust test `hyperdet-data/tests/devkit_parity.rs`
(`reads_every_table_variant_as_the_devkit_does`).

The base is `hyperdet-data/tests/fixtures/devkit_style` (written without this project, see
make_devkit_style_dataset.py). Each variant is stored as the tables it changes (written in
full) plus the names of the tables it removes; a dataset is the base's point files and tables
with those applied, assembled the same way here and in the Rust test.

For every variant the devkit either loads the dataset or raises; the manifest records which,
with the devkit's error. For a variant the devkit loads, `devkit_view.py` is run on it and its
output must equal the committed base view (`fixtures/devkit/devkit_style_view.json`): the
variant changes nothing the devkit reads, so the Rust test can check the project's reading of
the variant against that view.

Usage (throwaway venv with truckscenes-devkit==1.2.0):
    python make_table_variants.py hyperdet-data/tests/fixtures/devkit_style \
        hyperdet-data/tests/fixtures/devkit/devkit_style_view.json \
        hyperdet-data/tests/fixtures/devkit_variants
"""
import copy
import json
import os
import shutil
import sys
import tempfile
import traceback
from importlib import metadata

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import devkit_view  # noqa: E402
from truckscenes import TruckScenes  # noqa: E402

VERSION = 'v1.2-mini'
TABLES = ['attribute', 'calibrated_sensor', 'category', 'ego_motion_cabin', 'ego_motion_chassis',
          'ego_pose', 'instance', 'sample', 'sample_annotation', 'sample_data', 'scene', 'sensor',
          'visibility', 'weather_annotation']


def level_numeric(t):
    """visibility.level as integers (as some exports write it)."""
    for i, v in enumerate(t['visibility']):
        v['level'] = i + 1
    return {'visibility'}


def level_float_description_null(t):
    """visibility.level as the upper bound fraction, descriptions null."""
    for v, lvl in zip(t['visibility'], [0.4, 0.6, 0.8, 1.0]):
        v['level'] = lvl
        v['description'] = None
    return {'visibility'}


def extra_keys_everywhere(t):
    """Extra keys of every JSON type in every record of every table."""
    for name, rows in t.items():
        for i, r in enumerate(rows):
            r['x_note'] = f'{name} {i}'
            r['x_number'] = i + 0.5
            r['x_flag'] = i % 2 == 0
            r['x_null'] = None
            r['x_nested'] = {'list': [1, 'two', None, {'deep': [3.0]}], 'empty': {}}
    return set(t)


def no_weather_table(t):
    """weather_annotation.json absent (before v1.1); scenes still name a weather token."""
    del t['weather_annotation']
    return set()


def no_weather_anywhere(t):
    """weather_annotation.json absent and no scene names a weather token."""
    del t['weather_annotation']
    for s in t['scene']:
        del s['weather_annotation_token']
    return {'scene'}


def unused_fields_foreign_types(t):
    """Every field the project never interprets with a JSON type other than the usual one."""
    for s in t['scene']:
        s['description'] = {'weather': 'overcast', 'area': ['city']}
        s['log_token'] = None
        s['nbr_samples'] = '3'
    for sd in t['sample_data']:
        sd['fileformat'] = 7
        sd['width'] = None
        sd['height'] = 'n/a'
    for c in t['calibrated_sensor']:
        c['camera_intrinsic'] = None
    for i in t['instance']:
        i['nbr_annotations'] = str(i['nbr_annotations'])
    for c in t['category']:
        c['description'] = 12
        c['index'] = 'first'
    for a in t['attribute']:
        a['description'] = ['moving', 'or', 'not']
    for v in t['visibility']:
        v['level'] = [0, 40]
        v['description'] = False
    return {'scene', 'sample_data', 'calibrated_sensor', 'instance', 'category', 'attribute',
            'visibility'}


def unused_fields_absent(t):
    """Every field the project never interprets left out."""
    drop = {'scene': ['description', 'log_token', 'nbr_samples'],
            'sample_data': ['fileformat', 'width', 'height'],
            'calibrated_sensor': ['camera_intrinsic'],
            'instance': ['nbr_annotations'],
            'category': ['description', 'index'],
            'attribute': ['description'],
            'visibility': ['level', 'description']}
    for name, keys in drop.items():
        for r in t[name]:
            for k in keys:
                del r[k]
    return set(drop)


def dangling_instance(t):
    """BAD: an annotation names an instance that does not exist."""
    t['sample_annotation'][2]['instance_token'] = 'f' * 32
    return {'sample_annotation'}


def dangling_visibility(t):
    """BAD: an annotation names a visibility level that does not exist (the devkit loads it,
    and only a lookup of that token fails)."""
    t['sample_annotation'][1]['visibility_token'] = '9'
    return {'sample_annotation'}


def no_visibility_table(t):
    """BAD: visibility.json absent (only weather_annotation is optional to the devkit)."""
    del t['visibility']
    return set()


def truncated_sample(t):
    """BAD: sample.json cut in the middle of a record."""
    return {'sample': json.dumps(t['sample'], indent=2)[:300]}


VARIANTS = [level_numeric, level_float_description_null, extra_keys_everywhere,
            no_weather_table, no_weather_anywhere, unused_fields_foreign_types,
            unused_fields_absent, dangling_instance, dangling_visibility, no_visibility_table,
            truncated_sample]


def load_base(base):
    d = os.path.join(base, VERSION)
    return {n: json.load(open(os.path.join(d, n + '.json'))) for n in TABLES}


def assemble(base, tables, raw, out):
    """The dataset of a variant: the base's point files, then its tables."""
    for sub in ['samples', 'sweeps']:
        shutil.copytree(os.path.join(base, sub), os.path.join(out, sub))
    os.makedirs(os.path.join(out, VERSION))
    for n, rows in tables.items():
        with open(os.path.join(out, VERSION, n + '.json'), 'w') as f:
            f.write(raw.get(n) or json.dumps(rows, indent=2))


def main(base, base_view_path, out):
    base_tables = load_base(base)
    base_view = json.load(open(base_view_path))
    if os.path.isdir(out):
        shutil.rmtree(out)
    os.makedirs(out)
    manifest = {'devkit': 'truckscenes-devkit ' + metadata.version('truckscenes-devkit'),
                'base': 'devkit_style', 'version': VERSION, 'variants': []}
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
                # Small tables readable, large ones compact (the fixture stays small).
                f.write(raw.get(n) or json.dumps(t[n], indent=1 if len(t[n]) < 50 else None))
        entry = {'name': fn.__name__, 'what': ' '.join(fn.__doc__.split()),
                 'changed': sorted(changed), 'removed': removed}
        with tempfile.TemporaryDirectory() as tmp:
            assemble(base, t, raw, tmp)
            try:
                ts = TruckScenes(version=None, dataroot=tmp, verbose=False)
                entry['devkit_loads'] = True
                # Looking every annotation's visibility up, as a user of the table would.
                try:
                    for a in ts.sample_annotation:
                        ts.get('visibility', a['visibility_token'])
                    entry['devkit_lookups'] = 'ok'
                except Exception as e:  # noqa: BLE001
                    entry['devkit_lookups'] = f'{type(e).__name__}: {e}'
            except Exception as e:  # noqa: BLE001
                entry['devkit_loads'] = False
                entry['devkit_error'] = f'{type(e).__name__}: {e}'.replace(tmp, '<dataset>')
                traceback.print_exc(limit=1)
            if entry['devkit_loads'] and entry['devkit_lookups'] == 'ok':
                view_path = os.path.join(tmp, 'view.json')
                devkit_view.main(tmp, VERSION, view_path)
                view = json.load(open(view_path))
                entry['view_equals_base'] = view == base_view
                if not entry['view_equals_base']:
                    sys.exit(f'{fn.__name__}: the devkit reads this variant differently')
        print(fn.__name__, {k: v for k, v in entry.items() if k.startswith('devkit')})
        manifest['variants'].append(entry)
    with open(os.path.join(out, 'manifest.json'), 'w') as f:
        json.dump(manifest, f, indent=2)
        f.write('\n')


if __name__ == '__main__':
    main(*sys.argv[1:4])
