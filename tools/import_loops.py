#!/usr/bin/env python3
"""Two-file import loops in the library crates: file A names an item of file B (`use` or an
inline `crate::` / `super::` / `self::` path) and B names an item of A. Test code (`#[cfg(test)]`
modules and files) is left out. Prints each loop, sibling loops (two files of which neither is
the other's parent module) first; exits 1 if there is a sibling loop. A loop between a `mod.rs`
and its own child (the child uses a type the parent defines, the parent re-exports the child)
is listed but allowed.

Usage: python3 tools/import_loops.py [crate ...]   (default: the four library crates)
"""
import os
import re
import sys

CRATES = ["hyperdet-data", "hyperdet-det", "hyperdet-gen", "hyperdet-train"]


def modules(src):
    """Module path (tuple) -> file, for every .rs file under `src`."""
    out = {}
    for dirpath, _, files in os.walk(src):
        for f in files:
            if not f.endswith(".rs"):
                continue
            rel = os.path.relpath(os.path.join(dirpath, f), src)
            parts = rel[:-3].split(os.sep)
            if parts in (["lib"], ["main"]):
                parts = []
            elif parts[-1] == "mod":
                parts = parts[:-1]
            out[tuple(parts)] = os.path.join(dirpath, f)
    return out


def strip_tests(text):
    """The text without comments and `#[cfg(test)]` items (brace-matched)."""
    text = re.sub(r"//[^\n]*", "", text)
    out, i = [], 0
    for m in re.finditer(r"#\[cfg\(test\)\]", text):
        if m.start() < i:
            continue
        out.append(text[i : m.start()])
        j = m.end()
        semi = text.find(";", j)
        brace = text.find("{", j)
        if brace == -1 or (semi != -1 and semi < brace):
            i = semi + 1  # `#[cfg(test)] mod tests;`
            continue
        depth, k = 0, brace
        while k < len(text):
            if text[k] == "{":
                depth += 1
            elif text[k] == "}":
                depth -= 1
                if depth == 0:
                    break
            k += 1
        i = k + 1
    out.append(text[i:])
    return "".join(out)


def expand(tree):
    """`a::{b, c::{d, e}}` -> ['a::b', 'a::c::d', 'a::c::e']."""
    tree = re.sub(r"\s+as\s+\w+", "", tree)
    tree = re.sub(r"\s+", "", tree)
    m = re.match(r"^([^{]*)\{(.*)\}$", tree)
    if not m:
        return [tree]
    prefix, inner = m.groups()
    items, depth, cur = [], 0, ""
    for c in inner:
        if c == "," and depth == 0:
            items.append(cur)
            cur = ""
            continue
        depth += c == "{"
        depth -= c == "}"
        cur += c
    items.append(cur)
    return [p for it in items if it for p in expand(prefix + it)]


def resolve(path, here, mods):
    """The file of the longest module prefix of `path` named from module `here`."""
    segs = [s for s in path.split("::") if s]
    if not segs:
        return None
    if segs[0] == "crate":
        base, segs = (), segs[1:]
    elif segs[0] in ("super", "self"):
        base = here
        while segs and segs[0] in ("super", "self"):
            if segs[0] == "super":
                base = base[:-1]
            segs = segs[1:]
    elif here + (segs[0],) in mods:
        base = here
    else:
        return None
    best = None
    for k in range(len(segs) + 1):
        key = base + tuple(segs[:k])
        if key in mods:
            best = mods[key]
    return best


def edges(src):
    mods = modules(src)
    test_files = set()
    for mod, f in mods.items():
        text = open(f).read()
        for m in re.finditer(r"#\[cfg\(test\)\]\s*mod\s+(\w+)\s*;", text):
            if mod + (m.group(1),) in mods:
                test_files.add(mods[mod + (m.group(1),)])
    out = set()
    for mod, f in mods.items():
        if f in test_files:
            continue
        text = strip_tests(open(f).read())
        paths = []
        for m in re.finditer(r"\buse\s+([^;]+);", text):
            paths += expand(m.group(1))
        paths += re.findall(r"\b(?:crate|super|self)(?:::\w+)+", text)
        for p in paths:
            g = resolve(p.strip(), mod, mods)
            if g and g != f and g not in test_files:
                out.add((f, g))
    return out


def main():
    crates = sys.argv[1:] or CRATES
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    loops = []
    for c in crates:
        e = edges(os.path.join(root, c, "src"))
        loops += sorted({tuple(sorted((a, b))) for a, b in e if (b, a) in e})
    def parent_child(a, b):
        for p, c in ((a, b), (b, a)):
            if os.path.basename(p) in ("mod.rs", "lib.rs") and os.path.dirname(c).startswith(
                os.path.dirname(p)
            ):
                return True
        return False

    sibling = [l for l in loops if not parent_child(*l)]
    nested = [l for l in loops if parent_child(*l)]
    for title, group in (("sibling", sibling), ("parent-child", nested)):
        for a, b in group:
            print(f"{title}: {os.path.relpath(a, root)} <-> {os.path.relpath(b, root)}")
    print(f"{len(sibling)} sibling loops, {len(nested)} parent-child loops")
    return 1 if sibling else 0


if __name__ == "__main__":
    sys.exit(main())
