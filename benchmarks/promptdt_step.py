"""Prompt-DT's training step at the reference's sizes, and the random draws of its dropout masks, on this machine.

``python benchmarks/promptdt_step.py [--precisions float32,bfloat16] [--steps 8] [--draws]``

The step is ``PromptDT._train_step`` on ``dora_updates.py``'s synthetic episodes (10 tasks, episodes of 250
steps): 16 sequences per task of K = 20 steps behind an 8-step prompt (84 tokens), 3 layers of width 128 and
inner 512. It prints the median and the minimum of ``--steps`` timed steps after 3 untimed ones, and which
``sb3_dora`` it imported, so that two versions can be compared by running it from two checkouts in turn
(``PYTHONPATH=<checkout> python benchmarks/promptdt_step.py``).

``--draws`` also times the 64-bit draws of the step's largest mask (the feed-forward block's
``(160 x 84, 512)``, a quarter as many draws as elements): torch's ``random_`` on ``int64`` (the Mersenne Twister
on a CPU) against NumPy's ``PCG64DXSM``, which :mod:`sb3_dora.kernels.dropout` uses there.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch as th
from dora_updates import synthetic_dataset

import sb3_dora
from sb3_dora import PromptDT


def median_and_min(run, repeats: int) -> tuple[float, float]:
    """:return: the median and the minimum of ``repeats`` timings of ``run()``, ms."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times), min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--precisions", default="float32,bfloat16", help="comma-separated: float32, bfloat16")
    parser.add_argument("--steps", type=int, default=8, help="timed steps per precision (after 3 untimed)")
    parser.add_argument("--draws", action="store_true", help="also time the largest mask's random draws")
    args = parser.parse_args()
    print(f"torch {th.__version__}, {th.get_num_threads()} threads, sb3_dora from {Path(sb3_dora.__file__).parent}")
    episodes = synthetic_dataset(episode_len=250)
    for precision in args.precisions.split(","):
        model = PromptDT(dataset=episodes, seed=0, precision=precision)
        for _ in range(3):
            model._train_step()
        median, least = median_and_min(model._train_step, args.steps)
        print(f"{precision:<9} training step: median {median:.0f} ms, min {least:.0f} ms")
    if args.draws:
        words = 160 * 84 * 512 // 4
        torch_median, _ = median_and_min(lambda: th.empty(words, dtype=th.int64).random_(), 9)
        numpy_median, _ = median_and_min(lambda: np.random.PCG64DXSM(0).random_raw(words), 9)
        print(f"{words} 64-bit draws: torch random_ {torch_median:.2f} ms, NumPy PCG64DXSM {numpy_median:.2f} ms")


if __name__ == "__main__":
    main()
