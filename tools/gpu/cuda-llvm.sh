#!/usr/bin/env bash
# Stages LLVM 23.1 for burn's CUDA backend from PyPI, so that `cargo build --features cuda`
# needs no download outside the package registries (docs/gpu.md). burn 0.22.1's CUDA backend
# links LLVM through tracel-llvm-bundler 23.1.0-4, whose build script downloads a prebuilt LLVM
# unless it finds one installed at $XDG_DATA_HOME/tracel/tracel-llvm-23.1.0-4 (default
# ~/.local/share); this script puts LLVM 23.1.1's static SDK (the mlc-llvm-static wheels, with
# the extra targets that hold NVPTX) at that path. Linux x86_64 only (the wheels are pinned by
# hash). Needs python3 with pip; the build then needs g++, zlib1g-dev and libzstd-dev.
# Usage: tools/gpu/cuda-llvm.sh [SDK_DIR]   (default ~/.local/share/hyperdet/mlc-llvm-static-23.1.1)
set -euo pipefail
sdk=${1:-$HOME/.local/share/hyperdet/mlc-llvm-static-23.1.1}
data=${XDG_DATA_HOME:-$HOME/.local/share}
dest="$data/tracel/tracel-llvm-23.1.0-4"
if [ "$(uname -sm)" != "Linux x86_64" ]; then
    echo "cuda-llvm.sh: the pinned wheels are for Linux x86_64, not $(uname -sm)" >&2
    exit 2
fi
req=$(mktemp)
trap 'rm -f "$req"' EXIT
cat >"$req" <<'REQ'
mlc-llvm-static==23.1.1.post0 --hash=sha256:dcfec888abfaa418be77d41af585805f31463584cf9c90582992c00f392c1ac5
mlc-llvm-static-extra-targets==23.1.1.post0 --hash=sha256:c36e834d9a4e9cf9759f27fece65711ece7a2fc2b5a96dbb15d66f5e9e787929
REQ
python3 -m pip install --no-deps --only-binary=:all: --require-hashes --target "$sdk" -r "$req"
prefix="$sdk/mlc_llvm_static/static"
version=$("$prefix/bin/llvm-config" --version)
case "$version" in
23.1.*) ;;
*) echo "cuda-llvm.sh: $prefix/bin/llvm-config reports LLVM $version, not 23.1" >&2; exit 1 ;;
esac
"$prefix/bin/llvm-config" --targets-built | grep -qw NVPTX ||
    { echo "cuda-llvm.sh: the SDK at $prefix has no NVPTX target" >&2; exit 1; }
mkdir -p "$data/tracel"
if [ -e "$dest" ] && [ ! -L "$dest" ]; then
    echo "cuda-llvm.sh: $dest exists and is not a link made by this script; move it away first" >&2
    exit 1
fi
ln -sfn "$prefix" "$dest"
touch "$dest/.tracel-llvm-installed"
echo "LLVM $version (NVPTX) staged: $dest -> $prefix"
echo "now: cargo build --release --features cuda   (with the same XDG_DATA_HOME, if set)"
