#!/bin/bash
# The quickstart uninterrupted, and again with SIGTERM half-way through its CQL stage, then resumed: prints both
# wall times and whether the two results.csv are identical. Run from any folder: bash benchmarks/resume_check.sh DIR
set -u
out=${1:-runs/resume_check}
mkdir -p "$out" && cd "$out" && rm -rf full interrupted
start=$(date +%s.%N); sb3-dora run --preset quickstart --out full --no-progress > full.log 2>&1
echo "uninterrupted run: $(echo "$(date +%s.%N) - $start" | bc) s"
sb3-dora run --preset quickstart --out interrupted --no-progress > interrupted1.log 2>&1 &
pid=$!
# Two encoder rows, then one row per 1,000 CQL steps: 8 lines (header included) is the CQL stage half done.
until [ "$(grep -c '' interrupted/logs/dora/seed_0/progress.csv 2>/dev/null || echo 0)" -ge 8 ]; do sleep 2; done
kill -TERM $pid; wait $pid; echo "interrupted run: exit code $?"; grep "SIGTERM" interrupted1.log
start=$(date +%s.%N); sb3-dora run --preset quickstart --out interrupted --no-progress > interrupted2.log 2>&1
echo "resumed run: $(echo "$(date +%s.%N) - $start" | bc) s"; grep "resuming" interrupted2.log
cmp full/results.csv interrupted/results.csv && echo "results.csv identical"
