#!/bin/bash
# `sb3-dora collect` with the packaged SAC config (HalfCheetah-gravity: 256x256, batch 256, learning_starts 10,000),
# 2 tasks of 14,000 transitions in 2 worker processes: once uninterrupted, and once with SIGTERM to the command
# 20 s after its first checkpoint (by then in SAC's learning steps), then the same command again. Prints the wall
# times, the checkpoints' SAC steps, and whether both runs' data are identical.
# Run from any folder: bash benchmarks/resume_collect_check.sh [DIR]
set -u
out=${1:-runs/resume_collect_check}
mkdir -p "$out" && cd "$out" && rm -rf full interrupted
args="--env DoraCheetahGravity-v0 --tasks 0,1 --transitions 14000 --n-jobs 2 --no-progress --checkpoint-every-steps 1000"
start=$(date +%s.%N); sb3-dora collect $args --out full > full.log 2>&1
echo "uninterrupted run: exit code $?, $(echo "$(date +%s.%N) - $start" | bc) s"
sb3-dora collect $args --out interrupted > interrupted1.log 2>&1 &
pid=$!
until ls interrupted/checkpoints/*.zip > /dev/null 2>&1; do sleep 0.2; done
sleep 20
kill -TERM $pid; wait $pid; echo "interrupted run: exit code $?"
python - <<'PY'
import glob
from sb3_dora.data.sac_checkpoint import load_task_state
for path in sorted(glob.glob("interrupted/checkpoints/*.zip")):
    print(f"  {path}: SAC step {load_task_state(path).num_timesteps}")
PY
start=$(date +%s.%N); sb3-dora collect $args --out interrupted > interrupted2.log 2>&1
echo "resumed run: exit code $?, $(echo "$(date +%s.%N) - $start" | bc) s"; grep "resuming" interrupted2.log
python - <<'PY'
from sb3_dora.data import load_task_datasets
full = [t.meta["checksum"] for t in load_task_datasets("full")]
resumed = [t.meta["checksum"] for t in load_task_datasets("interrupted")]
print("data identical" if full == resumed else f"data differ: {full} against {resumed}")
PY
ls interrupted
