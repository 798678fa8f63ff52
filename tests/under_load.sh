#!/usr/bin/env bash
# Runs the README's test command IDLE times on a quiet machine, then LOADED times with every core kept
# busy by a CPU hog started before pytest (what a busy CI machine or a laptop running a build looks like).
# Prints each run's pytest summary line and exits non-zero if any run failed.
#
#   tests/under_load.sh [IDLE=3] [LOADED=3]      (inside the venv, from anywhere in the repo)
set -uo pipefail
cd "$(dirname "$0")/.."
IDLE=${1:-3}
LOADED=${2:-3}
HOGS=${HOGS:-$(nproc)}
LOG_DIR=${LOG_DIR:-test-artifacts/under_load}
mkdir -p "$LOG_DIR"

hog_pids=()
start_hogs() {
    if command -v stress-ng >/dev/null 2>&1; then
        stress-ng --cpu "$HOGS" --quiet &
        hog_pids+=($!)
    else
        for _ in $(seq "$HOGS"); do python3 -c 'while 1: pass' & hog_pids+=($!); done
    fi
}
stop_hogs() {
    for pid in "${hog_pids[@]:-}"; do [ -n "$pid" ] && kill "$pid" 2>/dev/null; done
    for pid in "${hog_pids[@]:-}"; do [ -n "$pid" ] && wait "$pid" 2>/dev/null; done
    hog_pids=()
}
trap stop_hogs EXIT

failed=0
run_once() {  # $1: label
    local log="$LOG_DIR/$1.log" start rc
    start=$(date +%s)
    python -m pytest tests -p no:cacheprovider >"$log" 2>&1
    rc=$?
    local line
    line=$(grep -E '^(=+ )?[0-9]+ (passed|failed)|(passed|failed|error).* in [0-9.]+s' "$log" | tail -1)
    printf '%-9s rc=%d  %4ds  load %s  %s\n' "$1" "$rc" "$(( $(date +%s) - start ))" \
        "$(cut -d' ' -f1-3 /proc/loadavg)" "$line"
    if [ "$rc" -ne 0 ]; then
        failed=1
        grep -E '^(FAILED|ERROR) ' "$log" | sed 's/^/    /'
    fi
}

echo "machine: $(nproc) cores, $(python -c 'import platform; print(platform.processor() or platform.machine())'); hogs: $HOGS"
for i in $(seq "$IDLE"); do run_once "idle-$i"; done
if [ "$LOADED" -gt 0 ]; then
    start_hogs
    for i in $(seq "$LOADED"); do run_once "loaded-$i"; done
    stop_hogs
fi
exit "$failed"
