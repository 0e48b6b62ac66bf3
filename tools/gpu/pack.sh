#!/usr/bin/env bash
# Builds, strips and packs what tools/gpu/check.sh needs into one directory, for a GPU machine
# that reaches no package registry and takes at most 64 MiB of carried files (docs/gpu.md):
#   bin/hyperdet.gz     the CLI built with --features wgpu, stripped, gzipped
#   bin/wgpu_parity.gz  the wgpu parity test binary (the workspace test target wgpu_parity), stripped, gzipped
#   lib/libvulkan.so.1  this machine's Vulkan loader, used only where the GPU machine has none
#   experiments/      the configs check.sh runs
#   check.sh, MANIFEST (commit, sizes, sha256)
# Usage: tools/gpu/pack.sh [DIR]   (default target/gpu-pack; the build uses target/wgpu, as
# .ci/run does). Fails if the pack is over 64 MiB.
set -euo pipefail
cd "$(dirname "$0")/../.."
pack=${1:-target/gpu-pack}
limit=$((64 * 1024 * 1024))
export CARGO_TARGET_DIR=${HYPERDET_WGPU_TARGET_DIR:-target/wgpu}

# One build, the same as .ci/run's wgpu tests (so the two share their artifacts): building the
# parity test builds the `hyperdet` binary it runs, with the same feature set (a separate
# `cargo build -p hyperdet-train` would unify features differently and build burn again).
parity=$(cargo test --release --workspace --features hyperdet-train/wgpu --test wgpu_parity \
    --test device --no-run --message-format=json |
    grep '"name":"wgpu_parity"' | grep -o '"executable":"[^"]*"' | cut -d'"' -f4 | tail -1)
if [ -z "$parity" ] || [ ! -x "$parity" ]; then
    echo "pack.sh: could not find the wgpu_parity test binary" >&2
    exit 1
fi

tmp="$pack.tmp.$$"
rm -rf "$tmp"
mkdir -p "$tmp/bin" "$tmp/lib" "$tmp/experiments"
# Stripped, the two binaries are 76 + 64 MB (2026-12-25), over the 64 MiB by themselves; gzip
# (on every Linux image, so the GPU machine can unpack them) brings them to about 20 + 16 MB.
# check.sh unpacks them into its work directory.
strip -o "$tmp/bin/hyperdet" "$CARGO_TARGET_DIR/release/hyperdet"
strip -o "$tmp/bin/wgpu_parity" "$parity"
gzip -9 "$tmp/bin/hyperdet" "$tmp/bin/wgpu_parity"
loader=""
for d in /usr/lib/x86_64-linux-gnu /usr/lib64 /usr/lib /lib/x86_64-linux-gnu; do
    if [ -e "$d/libvulkan.so.1" ]; then
        loader="$d/libvulkan.so.1"
        break
    fi
done
if [ -n "$loader" ]; then
    cp -L "$loader" "$tmp/lib/libvulkan.so.1"
else
    echo "pack.sh: no libvulkan.so.1 here (apt-get install libvulkan1); the pack carries none" >&2
fi
for c in voxelnext_smoke centerpoint_smoke voxelnext_default_latency centerpoint_default_latency \
    gen_smoke_edm distill_smoke gen_paper_edm distill_paper; do
    cp "experiments/$c.toml" "$tmp/experiments/"
done
cp tools/gpu/check.sh "$tmp/check.sh"
{
    echo "commit $(git rev-parse HEAD 2>/dev/null || echo unknown)$(git diff --quiet HEAD 2>/dev/null || echo ' (with uncommitted changes)')"
    echo "built $(date -u +%Y-%m-%dT%H:%M:%SZ) on $(uname -m)"
    (cd "$tmp" && find . -type f ! -name MANIFEST | sort | while read -r f; do
        echo "$(stat -c %s "$f") $(sha256sum "$f" | cut -d' ' -f1) $f"
    done)
} >"$tmp/MANIFEST"
total=$(du -sb "$tmp" | cut -f1)
if [ "$total" -gt "$limit" ]; then
    echo "pack.sh: the pack is $total bytes, over the 64 MiB ($limit bytes) a GPU machine takes" >&2
    rm -rf "$tmp"
    exit 1
fi
rm -rf "$pack"
mv "$tmp" "$pack"
echo "packed $pack: $total bytes ($(awk "BEGIN{printf \"%.1f\", $total/1048576}") MiB of 64)"
cat "$pack/MANIFEST"
