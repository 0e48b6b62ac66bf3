#!/usr/bin/env python3
"""Writes the seed inputs of the fuzz targets checkpoint, submission, experiment_config and
cloud_cache into fuzz/seeds/<target>/ (standard library only).

    python3 tools/fuzz/make_seeds.py [CACHE_DIR]

CACHE_DIR: a refinement cache written by `hyperdet refine` (its manifest and first entries
become cloud_cache seeds). The checkpoint seeds are small HDCK files written here in the
documented layout (docs/training.md): magic, version 2, header length, JSON header, f32 payload,
FNV-1a 64 checksum; the first byte of every seed is the target's mode byte.
"""
import json
import math
import pathlib
import struct
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
SEEDS = ROOT / "fuzz" / "seeds"


def fnv1a(data: bytes) -> int:
    h = 0xCBF29CE484222325
    for b in data:
        h ^= b
        h = (h * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def compact(v) -> bytes:
    # serde_json::to_vec of a Value: no spaces, object keys sorted (BTreeMap).
    return json.dumps(v, separators=(",", ":"), sort_keys=True).encode()


def container(magic: bytes, version: int, header: dict, payload: bytes) -> bytes:
    h = json.dumps(header, separators=(",", ":")).encode()
    body = magic + struct.pack("<II", version, len(h)) + h + payload
    return body + struct.pack("<Q", fnv1a(body))


def write(target: str, name: str, data: bytes) -> None:
    d = SEEDS / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)


def checkpoint(config, position, groups) -> bytes:
    """groups: (name, step, [shape or None], [f32 values of every present slot])."""
    gh = []
    payload = b""
    for name, step, shapes, values in groups:
        gh.append(
            {
                "name": name,
                "step": step,
                "fingerprint": f"{fnv1a(compact(shapes)):016x}",
                "shapes": shapes,
            }
        )
        payload += struct.pack(f"<{len(values)}f", *values)
    header = {
        "config": config,
        "config_key": f"{fnv1a(compact(config)):016x}",
        "position": position,
        "groups": gh,
    }
    return container(b"HDCK", 2, header, payload)


def checkpoints() -> None:
    pos = {"epoch": 1, "batch": 2, "step": 5}
    model = ("model", None, [[2, 3], [3]], [0.5, -1.0, 2.0, 0.0, 1e-3, -7.25, 1.0, 2.0, 3.0])
    optim = ("optim", 5, [[6], [6], None, None, [3], [3]], [0.1] * 6 + [0.2] * 6 + [0.3] * 3 + [0.4] * 3)
    cfg = {"name": "seed", "train": {"lr": 0.003, "epochs": 2}, "list": [1, 2.5, None, True]}
    seeds = {
        "model_optim": checkpoint(cfg, pos, [model, optim]),
        "empty": checkpoint(None, {"epoch": 0, "batch": 0, "step": 0}, []),
        "ema_teacher": checkpoint(cfg, pos, [model, ("ema", None, [[2, 3], [3]], [1.0] * 9), ("teacher", None, [[]], [4.0])]),
        "nan_values": checkpoint({"x": "y"}, pos, [("model", None, [[2]], [math.nan, math.inf])]),
    }
    for name, b in seeds.items():
        # Mode 0: the file as it is; mode 3: magic/version and checksum are rewritten.
        write("checkpoint", name, bytes([0]) + b)
        write("checkpoint", name + "_repaired", bytes([3]) + b[:-8])


def submissions() -> None:
    src = json.loads((ROOT / "hyperdet-det/tests/fixtures/eval/predictions/perfect.json").read_text())
    results = dict(list(src["results"].items())[:2])
    for tok in results:
        results[tok] = results[tok][:2]
    sub = {"meta": src["meta"], "results": results}
    texts = {
        "pretty": json.dumps(sub, indent=2),
        "compact": json.dumps(sub, separators=(",", ":")),
        "empty": json.dumps({"meta": src["meta"], "results": {}}),
    }
    tok, boxes = next(iter(results.items()))
    nan = dict(boxes[0], velocity=[math.nan, 0.5], num_pts=7, visibility=1)
    texts["nan_velocity"] = json.dumps({"meta": src["meta"], "results": {tok: [nan]}})
    for name, t in texts.items():
        write("submission", "whole_" + name, b"\x01" + t.encode())
    body = json.dumps(results)[1:-1]
    write("submission", "members", b"\x00" + body.encode())
    write("submission", "members_nan", b"\x00" + json.dumps({tok: [nan]})[1:-1].encode())


def configs() -> None:
    for p in sorted((ROOT / "experiments").glob("*.toml")):
        write("experiment_config", p.stem, p.read_bytes())


def shrink_cloud(b: bytes, keep: int) -> bytes:
    """An HDCL cloud file cut to its first `keep` points (columns x y z rcs v_d dt as f32,
    sweep as u32, origin as u8), header and meta otherwise as written."""
    assert b[:4] == b"HDCL"
    version, hlen = struct.unpack("<II", b[4:12])
    header = json.loads(b[12 : 12 + hlen])
    payload = b[12 + hlen : -8]
    n = header["points"]
    keep = min(keep, n)
    cols = [payload[4 * n * c : 4 * n * c + 4 * keep] for c in range(7)]
    origins = payload[28 * n : 28 * n + keep]
    header["points"] = keep
    return container(b"HDCL", version, header, b"".join(cols) + origins)


def caches(cache_dir: pathlib.Path) -> None:
    manifest = (cache_dir / "manifest.json").read_bytes()
    m = json.loads(manifest)
    write("cloud_cache", "manifest_only", b"\x01" + manifest)
    for i, tok in enumerate(m["keyframes"][:3]):
        entry = shrink_cloud((cache_dir / f"{tok}.hdcl").read_bytes(), 12)
        # Mode 0: a cloud file; mode 6: magic/version and checksum rewritten.
        write("cloud_cache", f"cloud_{i}", b"\x00" + entry)
        write("cloud_cache", f"cloud_{i}_repaired", b"\x06" + entry[:-8])
        # Mode 1: the manifest, NUL, the entry of its first keyframe (listed first).
        listed = dict(m, keyframes=[tok] + [k for k in m["keyframes"] if k != tok])
        write("cloud_cache", f"manifest_entry_{i}", b"\x01" + json.dumps(listed).encode() + b"\x00" + entry)


if __name__ == "__main__":
    checkpoints()
    submissions()
    configs()
    if len(sys.argv) > 1:
        caches(pathlib.Path(sys.argv[1]))
    for d in sorted(SEEDS.iterdir()):
        if d.is_dir():
            print(d.name, len(list(d.iterdir())))
