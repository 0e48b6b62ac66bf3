#!/usr/bin/env bash
# Interleaved passes of `hyperdet bench gen` and the PyTorch reference (unet_torch_bench.py) on
# the same configs, one keyframe (three views) each, so that both see the same load; one JSON
# line per run on stdout (`who`, `config`, `threads`, `eval_ms`, `train_step_ms`). The medians
# and ratios of docs/benchmarks.md come from these lines.
#   tools/bench/gen_vs_torch.sh PASSES "THREADS..." CONFIG... > runs.jsonl
# Environment: HYPERDET (default target/release/hyperdet), PYTHON (default
# /tmp/venv-torch/bin/python), REPS (default 3 timed repetitions per run), EXTRA (more flags
# for `bench gen`, e.g. --no-train).
set -euo pipefail
passes=$1
threads=$2
shift 2
hyperdet=${HYPERDET:-target/release/hyperdet}
python=${PYTHON:-/tmp/venv-torch/bin/python}
reps=${REPS:-3}
for pass in $(seq 1 "$passes"); do
  for t in $threads; do
    for cfg in "$@"; do
      ours=$(RAYON_NUM_THREADS=$t "$hyperdet" bench gen "$cfg" --batch 1 --no-sample \
        --reps "$reps" --json ${EXTRA:-} 2>/dev/null)
      echo "$ours" | "$python" -c 'import json,sys; b=json.load(sys.stdin); print(json.dumps(dict(who="ours", pass_no='"$pass"', config=sys.argv[1], threads=b["threads"], eval_ms=b["eval_ms"], train_step_ms=b["train_step_ms"], peak_rss_mib=b["peak_rss_mib"])))' "$cfg"
      torch_flags=()
      [[ " ${EXTRA:-} " == *" --no-train "* ]] && torch_flags+=(--forward-only)
      "$python" tools/bench/unet_torch_bench.py "$cfg" --threads "$t" --reps "$reps" \
        --warmup 1 --hyperdet "$hyperdet" "${torch_flags[@]}" |
        "$python" -c 'import json,sys; b=json.load(sys.stdin); print(json.dumps(dict(who="torch", pass_no='"$pass"', config=sys.argv[1], threads=b["threads"], eval_ms=b["eval_ms"], train_step_ms=b.get("train_step_ms"))))' "$cfg"
    done
  done
done
