#!/usr/bin/env bash
# Slowdown on a shared machine: the MLP alone (forward + backward, 2048 × 64, benchmarks/neural_timing.py) and
# a quick hash job (200 iterations on quick Poiseuille), each idle and beside a neighbour, side by side.
#
#   benchmarks/shared_machine.sh [TREE ...]
#
# Each TREE is a checkout of this repository (default: this one), measured in turn with the same Python
# (.venv here): e.g. `git worktree add /tmp/before <commit>` gives the code before a change. The neighbour is
# a 2-thread torch process, such as a second benchmark: once with torch's defaults (OpenMP threads that spin),
# once with this suite's thread policy (passive waiting). Prints seconds per MLP iteration and the job's wall
# time, idle and beside each neighbour, their ratios and the load.
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
python=$here/.venv/bin/python
data=$here/data
trees=("$@")
[ ${#trees[@]} -gt 0 ] || trees=("$here")
work=$(mktemp -d)
neighbour_pid=
trap '[ -n "$neighbour_pid" ] && kill "$neighbour_pid" 2>/dev/null; rm -rf "$work"' EXIT
load() { cut -d' ' -f1 /proc/loadavg; }

neighbour() {  # start a neighbour: a 2-thread torch process doing matrix products without end; $1 = spin: torch's
  # defaults (OpenMP threads spin between products), passive: the thread policy of bench.core.threads
  local policy=()
  [ "$1" = passive ] && policy=(OMP_WAIT_POLICY=PASSIVE)
  env -u OMP_WAIT_POLICY -u OMP_NUM_THREADS "${policy[@]}" "$python" -c "
import torch
torch.set_num_threads(2)
a = torch.rand(512, 512)
while True:
    a @ a" &
  neighbour_pid=$!
  sleep 5
}

stop_neighbour() {
  kill "$neighbour_pid"; wait "$neighbour_pid" 2>/dev/null || true; neighbour_pid=
  sleep 5
}

mlp() {  # seconds per MLP iteration in TREE
  (cd "$1/benchmarks" && PYTHONPATH="$1" "$python" -c "
from neural_timing import mlp_seconds
print(f'{mlp_seconds(2048, 64, 10):.3f}')")
}

job() {  # wall time of the quick hash job (200 iterations) in TREE, s
  local out=$work/results-$RANDOM
  (cd "$1" && "$python" -m bench run --profile quick --methods hash --datasets poiseuille \
     --set hash.iterations=200 --data "$data" --out "$out" --quiet >/dev/null)
  "$python" -c "
import pandas as pd, sys
from pathlib import Path
table = pd.read_parquet(next(Path(sys.argv[1]).glob('*/results.parquet')))
print(f\"{table['wall_s'].iloc[0]:.1f}\")" "$out"
}

echo "shared machine: $(date -u +%FT%TZ), $(nproc) cores, load $(load)"
for tree in "${trees[@]}"; do
  commit=$(git -C "$tree" rev-parse --short HEAD)
  job "$tree" >/dev/null  # datasets built and kernels compiled outside the timings
  idle_mlp=$(mlp "$tree"); idle_job=$(job "$tree"); idle_load=$(load)
  for kind in spin passive; do
    neighbour $kind
    busy_mlp=$(mlp "$tree"); busy_job=$(job "$tree"); busy_load=$(load)
    stop_neighbour
    "$python" -c "
import sys
commit, kind, im, ij, bm, bj, il, bl = sys.argv[1:]
im, ij, bm, bj = map(float, (im, ij, bm, bj))
print(f'{commit}, {kind} neighbour: MLP fwd+bwd {im:.3f} s idle, {bm:.3f} s beside it: {bm / im:.2f}x;'
      f' quick hash job {ij:.1f} s idle, {bj:.1f} s beside it: {bj / ij:.2f}x (load {il} idle, {bl} beside)')
" "$commit" "$kind" "$idle_mlp" "$idle_job" "$busy_mlp" "$busy_job" "$idle_load" "$busy_load"
  done
  echo "$commit: MLP idle again after both: $(mlp "$tree") s"
done
