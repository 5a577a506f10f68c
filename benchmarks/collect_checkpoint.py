"""What a collection task's checkpoint costs at the paper's sizes, against the SAC steps between two.

Builds SAC for a family with the packaged config (``zoo_configs/sac.yml``: 256x256, batch 256, a replay buffer of
the whole budget), fills its replay buffer and the transition recorder to ``--filled`` transitions (random
numbers: the cost depends on the sizes, not on the values), and times :func:`save_task_state` through the
checkpointer (a zip under a temporary name, rotated) and :func:`load_task_state`. It then times SAC's steps after
``learning_starts`` (one env step and one gradient step each, one torch thread, as a collection job runs) and
prints the fraction of a task's time that checkpoints take at the default frequency (every 10,000 steps or 10
minutes, whichever comes first).

    python benchmarks/collect_checkpoint.py [--env DoraCheetahGravity-v0] [--filled 200000] [--steps 300]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC

from sb3_dora.checkpoint import CHECKPOINT_EVERY_MINUTES, CHECKPOINT_EVERY_STEPS, Checkpointer
from sb3_dora.config import default_config_path, load_hyperparams
from sb3_dora.data.collect import TransitionRecorder, sac_hyperparams, task_settings
from sb3_dora.data.sac_checkpoint import load_task_state, save_task_state


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="DoraCheetahGravity-v0")
    parser.add_argument("--filled", type=int, default=None, help="transitions in the buffers (default: the budget)")
    parser.add_argument("--steps", type=int, default=300, help="SAC steps timed")
    parser.add_argument("--rounds", type=int, default=5, help="checkpoints written and read")
    args = parser.parse_args()
    torch.set_num_threads(1)  # as a collection job

    hyperparams = load_hyperparams(args.env, default_config_path("sac"))
    budget, policy, kwargs = sac_hyperparams(hyperparams)
    filled = budget if args.filled is None else min(args.filled, budget)
    recorder = TransitionRecorder(gym.make(args.env, split="train", task=0), budget)
    model = SAC(policy, recorder, seed=0, verbose=0, **kwargs)
    model.learn(int(kwargs["learning_starts"]) + 1, progress_bar=False)  # past the random steps
    rng = np.random.default_rng(0)
    buffer = model.replay_buffer
    for name in ("observations", "next_observations", "actions", "rewards"):
        array = getattr(buffer, name)
        array[:filled] = rng.standard_normal(array[:filled].shape).astype(array.dtype)
    buffer.pos, buffer.full = filled % buffer.buffer_size, filled >= buffer.buffer_size
    for array in recorder.arrays.values():
        if array.dtype != bool:
            array[:filled] = rng.standard_normal(array[:filled].shape).astype(array.dtype)
    recorder.size = filled
    settings = task_settings(args.env, 0, budget, 0, hyperparams)

    with tempfile.TemporaryDirectory() as folder:
        checkpointer = Checkpointer(Path(folder) / "task_00.zip", lambda path: save_task_state(model, path, settings))
        writes, reads = [], []
        for _ in range(args.rounds):
            start = time.perf_counter()
            checkpointer.write()
            writes.append(time.perf_counter() - start)
            start = time.perf_counter()
            load_task_state(checkpointer.path)
            reads.append(time.perf_counter() - start)
        size = checkpointer.path.stat().st_size / 1e6

    start = time.perf_counter()
    model.learn(args.steps, reset_num_timesteps=False, progress_bar=False)
    step = (time.perf_counter() - start) / args.steps
    write, read = statistics.median(writes), statistics.median(reads)
    interval = min(CHECKPOINT_EVERY_STEPS * step, 60.0 * CHECKPOINT_EVERY_MINUTES)
    print(f"{args.env}: {filled:,} transitions in the buffers, budget {budget:,}, torch threads 1")
    print(
        f"checkpoint write {write:.3f} s (of {', '.join(f'{t:.3f}' for t in writes)}), read {read:.3f} s, {size:.1f} MB"
    )
    print(
        f"SAC step {1e3 * step:.2f} ms ({1 / step:.0f} steps/s); a checkpoint every {interval:.0f} s at the default "
        f"(every {CHECKPOINT_EVERY_STEPS} steps or {CHECKPOINT_EVERY_MINUTES:g} minutes): "
        f"{write / (interval + write):.3%} of a task's time"
    )


if __name__ == "__main__":
    main()
