#!/usr/bin/env bash
# make stress-test: the whole `make test` N times in a row (default 10) while a CPU hog keeps one core busy,
# the way a loaded lab PC or CI machine would; prints each run's result and the count of passes.
#   make stress-test [STRESS_RUNS=10]
set -uo pipefail
cd "$(dirname "$0")/.."
runs=${STRESS_RUNS:-10}
mkdir -p build
hog_cpu=$(( $(nproc) - 1 ))
taskset -c "$hog_cpu" sh -c 'while :; do :; done' &
hog=$!
trap 'kill $hog 2>/dev/null' EXIT
echo "stress-test: $runs runs of make test, a CPU hog on CPU $hog_cpu (pid $hog)"
passed=0
for i in $(seq 1 "$runs"); do
    start=$(date +%s)
    if make test > "build/stress-run-$i.log" 2>&1; then
        passed=$((passed + 1)); result=passed
    else
        result="FAILED ($(grep -E '^FAILED|Error [0-9]' "build/stress-run-$i.log" | head -3 | tr '\n' ' '))"
    fi
    echo "run $i: $result in $(( $(date +%s) - start )) s (log: build/stress-run-$i.log)"
done
echo "stress-test: $passed of $runs runs passed"
[ "$passed" -eq "$runs" ]
