#!/usr/bin/env bash
# check_under_load.sh — run the whole test suite with CPU-bound busy processes beside it.
#
# Why: tests must hold on a loaded machine (a CI runner, a laptop compiling, 2 cores shared by several users).
# Every test waits on conditions with generous deadlines (tests/support.py: wait_for, MIN_TIMEOUT_S) and asserts
# timing only on the server's own clock; this script is the check that they really do.
#
# What it does: starts BUSY (default 2) processes that spin the CPU (pure Python loops, one core each), runs
# `python -m pytest -q` with the arguments given (default: the whole suite, browser tests included), stops
# the busy processes (by their own PIDs) and exits with pytest's status. The machine's load average before and
# after is printed.
#
# Usage (from the repository root):
#   scripts/check_under_load.sh                      # the whole suite beside 2 busy processes
#   BUSY=4 scripts/check_under_load.sh -m "not slow" # more load, the fast lane only
#   scripts/check_under_load.sh tests/test_input_browser.py -x
set -u
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
PY="${PYTHON:-python}"
BUSY="${BUSY:-2}"

pids=()
cleanup() {
  for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null; done
  for pid in "${pids[@]}"; do wait "$pid" 2>/dev/null; done
}
trap cleanup EXIT INT TERM

for _ in $(seq 1 "$BUSY"); do
  "$PY" -c "while True: pass" &
  pids+=("$!")
done
echo "check_under_load: ${BUSY} busy processes (${pids[*]}); load average: $(cut -d' ' -f1-3 /proc/loadavg)"

start=$(date +%s)
"$PY" -m pytest -q "$@"
status=$?
echo "check_under_load: pytest exit ${status} after $(( $(date +%s) - start )) s;" \
     "load average: $(cut -d' ' -f1-3 /proc/loadavg)"
exit "$status"
