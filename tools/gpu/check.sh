#!/usr/bin/env bash
# The GPU check in one command (docs/gpu.md): on a machine with a GPU, no package registry and
# only what tools/gpu/pack.sh packed (prebuilt stripped binaries built with --features wgpu,
# the configs, a Vulkan loader), it prints ONE table: the Vulkan loader and drivers, the wgpu
# adapter, the wgpu parity tests, `bench det` for the smoke and full-size detectors, `bench gen`
# for the paper-scale generator (one training step on a keyframe's three 512 px views with its
# time and peak device memory, one network evaluation, the one-step student per keyframe) and
# `infer` with full-size models (untrained: latency only) against the paper's RTX 4090 figures.
#
# Usage: check.sh [--small] [--pack DIR] [--work DIR] [--out DIR] [--budget SECONDS] [--slow N] [--device D]
#   --small    the smoke configs everywhere (the end-to-end test on a software Vulkan driver)
#   --slow N   every step may take N times its usual limit (a software driver on a few cores
#              compiles and runs its kernels far slower than a GPU; give --budget to match)
#   --device   the --device of every command (default wgpu; cpu dry-runs the script itself)
#   --pack     what pack.sh wrote (default: this script's directory if it holds bin/hyperdet.gz,
#              else target/gpu-pack under the repository root)
#   --work     scratch directory (default: a new temporary one)
#   --out      where the table and the logs are copied (default: $OUT if set, else the work dir)
#   --budget   wall-clock limit of the whole check, seconds (default 285: under 5 minutes);
#              each step gets what is left, and a step cut short says so in its row
# Exit status: 0 when every row passed, 1 when one failed or timed out, 2 on bad arguments.
set -uo pipefail

small=0
pack=""
work=""
out="${OUT:-}"
budget=285
slow=1
dev=wgpu
while [ $# -gt 0 ]; do
    case "$1" in
    --small) small=1 ;;
    --pack) pack="${2:?--pack needs a directory}"; shift ;;
    --work) work="${2:?--work needs a directory}"; shift ;;
    --out) out="${2:?--out needs a directory}"; shift ;;
    --budget) budget="${2:?--budget needs seconds}"; shift ;;
    --slow) slow="${2:?--slow needs a factor}"; shift ;;
    --device) dev="${2:?--device needs cpu, wgpu or cuda}"; shift ;;
    -h | --help) sed -n '2,20p' "$0"; exit 0 ;;
    *) echo "check.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done
case "$dev" in cpu | wgpu | cuda) ;; *) echo "check.sh: --device $dev: must be cpu, wgpu or cuda" >&2; exit 2 ;; esac
case "$budget" in
'' | *[!0-9]*) echo "check.sh: --budget $budget: must be a whole number of seconds" >&2; exit 2 ;;
esac
case "$slow" in
'' | 0 | *[!0-9]*) echo "check.sh: --slow $slow: must be a whole factor of at least 1" >&2; exit 2 ;;
esac
here="$(cd "$(dirname "$0")" && pwd)"
packed() { [ -e "$1/bin/hyperdet.gz" ] || [ -x "$1/bin/hyperdet" ]; }
if [ -z "$pack" ]; then
    if packed "$here"; then pack="$here"; else pack="$here/../../target/gpu-pack"; fi
fi
if ! packed "$pack"; then
    echo "check.sh: no $pack/bin/hyperdet.gz: run tools/gpu/pack.sh first (or pass --pack DIR)" >&2
    exit 2
fi
pack="$(cd "$pack" && pwd)"
if [ -z "$work" ]; then work="$(mktemp -d /tmp/hyperdet-gpu.XXXXXX)"; fi
mkdir -p "$work/logs" "$work/cfg" "$work/bin" || exit 2
work="$(cd "$work" && pwd)"
[ -n "$out" ] || out="$work"
mkdir -p "$out" || exit 2
# The binaries, unpacked into the work directory (pack.sh gzips them to fit 64 MiB).
for b in hyperdet wgpu_parity; do
    if [ -e "$pack/bin/$b.gz" ]; then
        gzip -dc "$pack/bin/$b.gz" >"$work/bin/$b" && chmod +x "$work/bin/$b" || {
            echo "check.sh: could not unpack $pack/bin/$b.gz into $work/bin" >&2
            exit 2
        }
    elif [ -e "$pack/bin/$b" ]; then
        ln -sf "$pack/bin/$b" "$work/bin/$b"
    fi
done
hd="$work/bin/hyperdet"
start=$(date +%s)
deadline=$((start + budget))
failed=0
rows=()
step_no=0

# One row of the table: check | result | reference | seconds.
row() { rows+=("| $1 | $2 | $3 | $4 |"); }
left() { echo $((deadline - $(date +%s))); }
# Runs a command under what is left of the budget (at most $1 s), its output to logs/NN-$2.log;
# sets $log, $secs and $rc (124: cut short).
run_step() {
    local cap=$(($1 * slow)) name="$2"
    shift 2
    step_no=$((step_no + 1))
    log="$work/logs/$(printf %02d $step_no)-$name.log"
    local t=$(left)
    [ "$t" -lt "$cap" ] || t="$cap"
    local t0=$(date +%s)
    if [ "$t" -le 0 ]; then
        echo "skipped: the budget of $budget s was spent" >"$log"
        rc=124
    else
        echo "\$ $*" >"$log"
        timeout --kill-after=5 "$t" "$@" >>"$log" 2>&1
        rc=$?
    fi
    secs=$(($(date +%s) - t0))
}
# The result cell of a failed step.
why() {
    if [ "$rc" = 124 ] || [ "$rc" = 137 ]; then
        echo "TIMED OUT after ${secs} s (budget left $(left) s)"
    else
        echo "FAILED (exit $rc): $(grep -v '^\$ ' "$log" | grep -v '^\s*$' | tail -1 | cut -c1-160 | tr '|' '/')"
    fi
}
fail_row() { failed=1; row "$1" "$(why)" "$2" "$secs"; }
# The value after `"key": ` in a pretty-printed JSON file (first match).
json_num() { sed -n "s/^ *\"$1\": *\([-0-9.eE+]*\|null\),\{0,1\}$/\1/p" "$2" | head -1; }
fmt() { case "$1" in '' | null) echo "-" ;; *) awk -v v="$1" 'BEGIN{printf "%.1f", v}' ;; esac; }

# --- the Vulkan loader and drivers -----------------------------------------------------------
has_lib() { ldconfig -p 2>/dev/null | grep -q "[[:space:]]$1 " ||
    ls /usr/lib/x86_64-linux-gnu/"$1" /usr/lib64/"$1" /usr/lib/"$1" >/dev/null 2>&1; }
if has_lib libvulkan.so.1; then
    row "Vulkan loader" "libvulkan.so.1 found on the system" "needed by wgpu" 0
elif [ -e "$pack/lib/libvulkan.so.1" ]; then
    export LD_LIBRARY_PATH="$pack/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
    row "Vulkan loader" "none on the system: using the packed copy ($pack/lib)" "needed by wgpu" 0
else
    failed=1
    row "Vulkan loader" "ABSENT: no libvulkan.so.1 on the system or in the pack (install libvulkan1)" "needed by wgpu" 0
fi
icds=$(ls /usr/share/vulkan/icd.d/*.json /etc/vulkan/icd.d/*.json /usr/local/share/vulkan/icd.d/*.json 2>/dev/null |
    xargs -r -n1 basename | tr '\n' ' ' | sed 's/ $//')
if ! echo "$icds" | grep -qi nvidia && has_lib libGLX_nvidia.so.0; then
    # NVIDIA's Vulkan driver is libGLX_nvidia; containers often get the library without its
    # ICD file (driver capabilities without "graphics").
    printf '{"file_format_version":"1.0.0","ICD":{"library_path":"libGLX_nvidia.so.0","api_version":"1.3.0"}}\n' >"$work/nvidia_icd.json"
    export VK_ICD_FILENAMES="$work/nvidia_icd.json" VK_DRIVER_FILES="$work/nvidia_icd.json"
    icds="$icds(nvidia_icd.json written for libGLX_nvidia.so.0)"
fi
row "Vulkan drivers (ICD files)" "${icds:-none found}" "-" 0
if command -v nvidia-smi >/dev/null 2>&1; then
    gpus=$(nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>&1 | head -2 | tr '\n' ';')
    row "nvidia-smi" "$gpus" "-" 0
fi

# --- configs ---------------------------------------------------------------------------------
if [ "$small" = 1 ]; then
    dets=(voxelnext_smoke centerpoint_smoke)
    gen=gen_smoke_edm dist=distill_smoke det_full=voxelnext_smoke
else
    dets=(voxelnext_smoke centerpoint_smoke voxelnext_default_latency centerpoint_default_latency)
    gen=gen_paper_edm dist=distill_paper det_full=voxelnext_default_latency
fi
# Work copies: batch 1 (one keyframe, three views) for the one-step runs, runs under the work
# dir, the data root the smoke dataset (a generator's run key holds its config as loaded, so
# train-gen, distill and infer must all see the same root).
data="$work/data/smoke"
for c in "${dets[@]}" "$gen" "$dist" gen_smoke_edm; do
    sed -e 's/^batch_size = .*/batch_size = 1/' -e "s#^out_dir = .*#out_dir = \"$work/runs\"#" \
        -e "s#^root = .*#root = \"$data\"#" "$pack/experiments/$c.toml" >"$work/cfg/$c.toml"
done

# --- the dataset (CPU) -----------------------------------------------------------------------
run_step 60 synth "$hd" synth --preset smoke --out "$data"
if [ "$rc" = 0 ]; then row "synthetic smoke dataset (CPU)" "written" "-" "$secs"; else fail_row "synthetic smoke dataset (CPU)" "-"; fi

# --- the adapter -----------------------------------------------------------------------------
run_step 60 adapter "$hd" bench gen "$work/cfg/gen_smoke_edm.toml" --device "$dev" --batch 1 --reps 1 --no-train --no-sample
adapter=$(sed -n 's/^device //p' "$log" | head -1)
if [ "$rc" = 0 ] && [ -n "$adapter" ]; then
    note=""
    if [ "$small" = 0 ] && echo "$adapter" | grep -qi "llvmpipe\|swiftshader\|software"; then
        note=" (a software driver, not the GPU)"
        failed=1
    fi
    row "adapter (--device $dev)" "$adapter$note" "Vulkan on the GPU" "$secs"
else
    fail_row "adapter (--device $dev)" "Vulkan on the GPU"
fi

# --- the wgpu parity tests -------------------------------------------------------------------
run_step 90 wgpu-parity "$work/bin/wgpu_parity" --test-threads 1
res=$(grep -o 'test result: [a-zA-Z]*\. [0-9]* passed; [0-9]* failed' "$log" | tail -1)
if [ "$rc" = 0 ] && [ -n "$res" ]; then
    row "wgpu parity tests (sparse block, UNet vs CPU)" "${res#test result: }" "2 passed" "$secs"
else
    fail_row "wgpu parity tests (sparse block, UNet vs CPU)" "2 passed"
fi

# --- bench det -------------------------------------------------------------------------------
# Six keyframes, three repetitions; --small times two keyframes once (a software driver runs a
# training step in minutes).
det_reps=(--frames 6 --reps 3)
[ "$small" = 1 ] && det_reps=(--frames 2 --reps 1)
for c in "${dets[@]}"; do
    run_step 75 "bench-det-$c" "$hd" bench det "$pack/experiments/$c.toml" --data "$data" --device "$dev" "${det_reps[@]}"
    e2e=$(sed -n 's/.*end to end (voxelize + forward + decode) \([0-9.]*\) ms.*/\1/p' "$log")
    step=$(sed -n 's/.*training step (batch \([0-9]*\),.*) \([0-9.]*\) ms (median.*/\2 ms (batch \1)/p' "$log")
    ref="-"
    case "$c" in voxelnext_default_latency) ref="VoxelNeXt 43 ms" ;; esac
    if [ "$rc" = 0 ] && [ -n "$e2e" ]; then
        row "bench det $c" "voxelize + forward + decode ${e2e} ms per keyframe; training step ${step:--}" "$ref" "$secs"
    else
        fail_row "bench det $c" "$ref"
    fi
done

# --- bench gen -------------------------------------------------------------------------------
mem="$work/nvidia-smi-memory.csv"
smi_pid=""
base_mib=""
if command -v nvidia-smi >/dev/null 2>&1; then
    base_mib=$(nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits 2>/dev/null | head -1 | tr -d ' ')
    nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 100 >"$mem" 2>/dev/null &
    smi_pid=$!
fi
run_step 120 "bench-gen-$gen" "$hd" bench gen "$work/cfg/$gen.toml" --device "$dev" --batch 1 --reps 3 --no-sample --json
[ -z "$smi_pid" ] || { kill "$smi_pid" 2>/dev/null; wait "$smi_pid" 2>/dev/null; }
json="$work/bench-gen.json"
sed -n '/^{/,/^}/p' "$log" >"$json"
if [ "$rc" = 0 ] && [ -s "$json" ]; then
    px=$(json_num resolution "$json")
    smi=""
    if [ -s "$mem" ] && [ -n "$base_mib" ]; then
        peak=$(awk 'BEGIN{m=0} {v=$1+0; if (v>m) m=v} END{print m}' "$mem")
        smi="; nvidia-smi: $((peak - base_mib)) MiB over the $base_mib MiB in use before"
    fi
    row "bench gen $gen: training step, 1 keyframe (3 x $px px views)" \
        "$(fmt "$(json_num train_step_ms "$json")") ms; device pools peak $(fmt "$(json_num device_pool_peak_mib "$json")") MiB, reserved $(fmt "$(json_num device_reserved_mib "$json")") MiB$smi; host peak RSS $(fmt "$(json_num peak_rss_mib "$json")") MiB" \
        "-" "$secs"
    row "bench gen $gen: one network evaluation (3 views)" "$(fmt "$(json_num eval_ms "$json")") ms" "-" 0
    row "bench gen $gen: one-step student per keyframe" "$(fmt "$(json_num one_step_ms_per_keyframe "$json")") ms" "student 69 ms" 0
else
    fail_row "bench gen $gen" "-"
fi

# --- infer with full-size (untrained) models -------------------------------------------------
# `infer --untrained`: the detector and the student start from their configs' initial weights
# (their cost does not depend on them) and recovery reads the condition's own views, so no
# training step (and no paper-scale training memory) is needed for the latency rows.
run_step 90 infer "$hd" infer --untrained --detector "$work/cfg/$det_full.toml" \
    --generator "$work/cfg/$dist.toml" --data "$data" --split mini_val --max-frames 6 \
    --period-ms 500 --out "$work/submission.json" --json --device "$dev"
ok=$rc
json="$work/infer.json"
sed -n '/^{/,/^}/p' "$log" >"$json"
if [ "$ok" = 0 ] && [ -s "$json" ]; then
    stage() { awk -v s="$1" '/"stage":/ {gsub(/[",]/, "", $2); cur=$2} /"median_ms":/ && cur==s {gsub(/,/, "", $2); print $2; exit}' "$json"; }
    sum() { local t=0 v; for s in "$@"; do v=$(stage "$s"); t=$(awk -v a="$t" -v b="${v:-0}" 'BEGIN{print a+b}'); done; echo "$t"; }
    n=$(json_num keyframes "$json")
    what="infer $det_full + $dist (untrained, $n keyframes released every 500 ms, medians)"
    row "$what: refinement (accumulate + validate + compensate)" "$(fmt "$(sum accumulate validate compensate)") ms (read $(fmt "$(stage read)") ms)" "refinement 42 ms" "$secs"
    row "$what: views + one-step student + recovery" "$(fmt "$(stage views)") + $(fmt "$(stage generator)") + $(fmt "$(stage recovery)") ms" "student 69 ms" 0
    row "$what: detector (voxelize + network + decode)" "$(fmt "$(sum voxelize detector decode)") ms ($(fmt "$(json_num mean_points "$json")") points per keyframe: the condition plus its recovered cells)" "VoxelNeXt 43 ms" 0
    row "$what: end to end" "$(fmt "$(json_num end_to_end_median_ms "$json")") ms (p95 $(fmt "$(json_num end_to_end_p95_ms "$json")") ms)" "pipeline 154 ms" 0
else
    fail_row "infer $det_full + $dist" "pipeline 154 ms"
fi

# --- the table -------------------------------------------------------------------------------
total=$(($(date +%s) - start))
{
    echo "hyperdet GPU check ($([ "$small" = 1 ] && echo "--small: smoke configs" || echo "full-size configs")), $(date -u +%Y-%m-%dT%H:%M:%SZ), $(uname -m), $(nproc) CPUs, $(head -1 "$pack/MANIFEST" 2>/dev/null)"
    echo
    echo "| check | result | paper (RTX 4090) / expected | s |"
    echo "|---|---|---|---|"
    printf '%s\n' "${rows[@]}"
    echo
    echo "total ${total} s of a ${budget} s budget; $([ "$failed" = 0 ] && echo "every row passed" || echo "SOME ROWS FAILED (logs: $out/logs)")"
} | tee "$work/table.md"
if [ "$out" != "$work" ]; then
    cp -r "$work/table.md" "$work/logs" "$out/" 2>/dev/null
    cp "$work"/*.json "$out/" 2>/dev/null
fi
exit "$failed"
