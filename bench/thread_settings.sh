#!/usr/bin/env bash
# Do the thread settings speed up the base's real training (data pipeline included)? Interleaved
# runs of `configs/base_mini.py` for 200 steps, by default and with XLA's multi-threaded Eigen off
# and TensorFlow's thread pools at 1; prints each run's mean logged examples/s over steps 100-200
# and MFU, then the medians. Needs the base's world (data/base_world, made by its first run).
#
#     bash bench/thread_settings.sh [RUNS]        # default 3 runs of each setting
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-3}
scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
rate() {
  python - "$1" <<'PY'
import json, sys
rows = [json.loads(line) for line in open(sys.argv[1] + "/logs/metrics.jsonl")]
late = [r for r in rows if r["step"] >= 100]
print(f"{sum(r['examples_per_s'] for r in late) / len(late):.1f} {sum(r['mfu'] for r in late) / len(late):.4f}")
PY
}
declare -A results
for i in $(seq "$runs"); do
  for mode in default tuned; do
    workdir="$scratch/${mode}_$i"
    flags=()
    [ "$mode" = tuned ] && flags=(XLA_FLAGS=--xla_cpu_multi_thread_eigen=false TF_NUM_INTEROP_THREADS=1 TF_NUM_INTRAOP_THREADS=1)
    env "${flags[@]}" python train.py --config=configs/base_mini.py --workdir="$workdir" --config.num_steps=200 \
      --config.checkpoint.every=1000 --config.final_closed_loop.episodes=0 > "$workdir.log" 2>&1
    line=$(rate "$workdir")
    echo "run $i $mode: examples/s, MFU = $line"
    results[$mode]+="${line%% *} "
  done
done
for mode in default tuned; do
  echo "$mode median examples/s: $(echo ${results[$mode]} | tr ' ' '\n' | sort -n | awk '{a[NR]=$1} END {print a[int((NR+1)/2)]}')"
done
