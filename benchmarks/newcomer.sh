#!/usr/bin/env bash
# A newcomer's first hour, timed: a fresh clone, then the README's two commands, `make demo` and `make test`.
#
#   benchmarks/newcomer.sh [REPOSITORY] [WORK_FOLDER]
#
# REPOSITORY defaults to this checkout (its committed HEAD: uncommitted changes are not cloned); WORK_FOLDER
# to a new temporary folder, removed at the end unless KEEP=1. Caches start empty, as on a newcomer's machine
# (pip's, uv's and matplotlib's, under WORK_FOLDER/cache); WARM=1 keeps the user's. Prints each command's wall
# time with the 1-minute load average before and after it, the core count and the leaderboard's widest line.
# Every time the README quotes comes from this script.
set -euo pipefail
repo=${1:-$(cd "$(dirname "$0")/.." && pwd)}
work=${2:-$(mktemp -d)}
mkdir -p "$work"
if [ -e "$work/clone" ]; then  # the clone must be fresh: an old one would be timed instead
  echo "newcomer.sh: $work/clone exists; give a new or empty WORK_FOLDER" >&2; exit 2
fi
[ "${KEEP:-0}" = 1 ] || trap 'rm -rf "$work"' EXIT
if [ "${WARM:-0}" != 1 ]; then
  export XDG_CACHE_HOME=$work/cache PIP_NO_CACHE_DIR=1
  mkdir -p "$XDG_CACHE_HOME"
fi
load() { cut -d' ' -f1 /proc/loadavg; }
timed() {  # timed LABEL COMMAND...: run it in WORK (the clone once it exists), its output to LABEL.log
  local label=$1; shift
  local before start status=0 here=$work
  [ -d "$work/clone" ] && here=$work/clone
  before=$(load); start=$(date +%s%N)
  (cd "$here" && "$@") >"$work/$label.log" 2>&1 || status=$?
  local ms=$(( ($(date +%s%N) - start) / 1000000 ))
  printf '%-10s %4d min %04.1f s   load %s -> %s   exit %d\n' "$label" $((ms / 60000)) \
    "$(( (ms % 60000) / 1000 )).$(( (ms % 1000) / 100 ))" "$before" "$(load)" "$status"
  return $status
}
echo "newcomer run: $(date -u +%FT%TZ), $(nproc) cores, $(uname -srm), clone of $repo, caches $([ "${WARM:-0}" = 1 ] && echo warm || echo empty)"
timed clone git clone -q "$repo" clone || { cat "$work/clone.log"; exit 1; }
timed make-demo make demo || { tail -20 "$work/make-demo.log"; exit 1; }
timed make-test make test || { tail -20 "$work/make-test.log"; exit 1; }
widest=$(sed -n '/^run /,/^report: /p' "$work/make-demo.log" | awk '{ if (length($0) > n) n = length($0) } END { print n + 0 }')
echo "leaderboard of make demo: widest line $widest characters"
grep -E "^[0-9]+ passed|passed" "$work/make-test.log" | tail -1
