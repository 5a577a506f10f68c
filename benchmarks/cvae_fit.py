"""CORRO's CVAE fit (``CorroEncoder.setup_data``): seconds per epoch and per step at CORRO's sizes.

CORRO fits its CVAE of ``s'`` given ``(s, a)`` before the encoder stage: 100 epochs of batch 128 over every
transition of the dataset (CORRO's defaults: latent 64, hidden 128, lr 3e-4). This times ``--epochs`` of them on
``dora_updates.py``'s synthetic data with HalfCheetah's sizes (obs 17, action 6, 10 tasks), ``--rounds`` times,
and projects the whole fit at ``--project`` transitions (the paper's 200,000 per task over 10 tasks: 2 million).
The steps' cost does not depend on the number of transitions, so the projection is the median seconds per step
times the fit's steps.

    python benchmarks/cvae_fit.py [--transitions 200000] [--epochs 1] [--rounds 2] [--threads N]
        [--project 2000000]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch as th
from dora_updates import synthetic_dataset

from sb3_dora.encoders.corro import CorroEncoder
from sb3_dora.kernels.allocator import retain_freed_memory


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--transitions", type=int, default=200_000, help="a multiple of 10 (10 tasks)")
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--project", type=int, default=2_000_000, help="transitions of the projected fit")
    args = parser.parse_args()
    if args.threads:
        th.set_num_threads(args.threads)
    retain_freed_memory()  # as DORA's training does on a CPU
    data = synthetic_dataset(n_tasks=10, n=args.transitions // 10)
    per_step = []
    for round_ in range(args.rounds):
        th.manual_seed(round_)
        encoder = CorroEncoder(data.observation_space, data.action_space, latent_dim=5, cvae_epochs=args.epochs)
        start = time.perf_counter()
        encoder.setup_data(data)
        seconds = time.perf_counter() - start
        steps = args.epochs * math.ceil(len(data) / encoder.cvae_batch_size)
        per_step.append(seconds / steps)
        print(
            f"round {round_}: {len(data)} transitions, {args.epochs} epochs in {seconds:.1f} s, "
            f"{seconds / args.epochs:.2f} s/epoch, {seconds / steps * 1e3:.2f} ms/step, "
            f"last epoch's loss {encoder.cvae_loss:.4f}"
        )
    step = statistics.median(per_step)
    defaults = CorroEncoder(data.observation_space, data.action_space)
    projected_steps = defaults.cvae_epochs * math.ceil(args.project / defaults.cvae_batch_size)
    print(
        f"torch {th.__version__}, threads {th.get_num_threads()}: median {step * 1e3:.2f} ms/step; CORRO's fit "
        f"({defaults.cvae_epochs} epochs of batch {defaults.cvae_batch_size}) on {args.project} transitions: "
        f"{projected_steps} steps, about {projected_steps * step / 3600:.2f} h"
    )


if __name__ == "__main__":
    main()
