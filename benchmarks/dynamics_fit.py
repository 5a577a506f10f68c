"""COMBO's dynamics fit (``GaussianEnsemble.fit``) at the reference's sizes: seconds per epoch and the holdout error.

The ensemble is OfflineRL-Kit's (7 members of 4 x 200 SiLU layers, 5 elites, batch 256, lr 1e-3, its per-layer
weight decays) on HalfCheetah's sizes: inputs ``[s, z, a]`` of 17 + 2 + 6, targets ``[Delta s, r]`` of 18. The
data are learnable: ``targets = 0.5 tanh(x W) + 0.01 noise`` for a fixed random ``W``, so the holdout error after
the epochs says whether a faster fit still learns (the noise alone gives 0.0001). Each round fits a fresh
ensemble for ``--epochs`` epochs (``max_epochs``: early stopping may end a fit sooner, and the epochs it ran are
printed) in each precision in turn, so that a slow spell of the machine falls on both; the precisions' columns
are the median over the rounds. ``bfloat16`` runs the training loss's forward pass in autocast, as
``DORA(precision="bfloat16")`` does.

At the paper's data sizes (200,000 transitions per task, 10 or more tasks) one epoch is ``N / 256`` steps: the
seconds per epoch here, scaled by ``N``, give the cost of each epoch of a full fit, which runs until no member's
holdout error has improved by 1% for 5 epochs.

    python benchmarks/dynamics_fit.py [--transitions 50000] [--epochs 2] [--rounds 3] [--threads N]
        [--precisions float32,bfloat16]

To compare two versions of the library, run it with ``PYTHONPATH=<checkout>`` for each, in turn.
"""

from __future__ import annotations

import argparse
import statistics
import time
from contextlib import nullcontext
from functools import partial

import numpy as np
import torch as th

import sb3_dora
from sb3_dora.kernels.allocator import retain_freed_memory
from sb3_dora.learners.dynamics import GaussianEnsemble

IN_DIM, OUT_DIM = 17 + 2 + 6, 17 + 1


def learnable_data(n: int, seed: int = 0) -> tuple[th.Tensor, th.Tensor]:
    """:return: ``n`` inputs ``(n, 25)`` and their targets ``0.5 tanh(x W) + 0.01 noise`` ``(n, 18)``."""
    gen = th.Generator().manual_seed(seed)
    inputs = th.randn(n, IN_DIM, generator=gen)
    weight = th.randn(IN_DIM, OUT_DIM, generator=gen) / IN_DIM**0.5
    return inputs, 0.5 * th.tanh(inputs @ weight) + 0.01 * th.randn(n, OUT_DIM, generator=gen)


def fit_once(inputs: th.Tensor, targets: th.Tensor, precision: str, epochs: int, seed: int) -> dict[str, float]:
    """:return: seconds, epochs and the elites' holdout MSE of one fit of a fresh reference-size ensemble."""
    th.manual_seed(seed)
    ensemble = GaussianEnsemble(IN_DIM, OUT_DIM)
    autocast = partial(th.autocast, "cpu", dtype=th.bfloat16) if precision == "bfloat16" else nullcontext
    start = time.perf_counter()
    result = ensemble.fit(inputs, targets, np.random.default_rng(seed), max_epochs=epochs, autocast=autocast)
    return {"seconds": time.perf_counter() - start, **result}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--transitions", type=int, default=50_000)
    parser.add_argument("--epochs", type=int, default=2, help="max_epochs of each fit")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--precisions", default="float32,bfloat16")
    args = parser.parse_args()
    precisions = args.precisions.split(",")
    unknown = set(precisions) - {"float32", "bfloat16"}
    if unknown:
        parser.error(f"--precisions: unknown {sorted(unknown)}; choose from float32, bfloat16")
    if args.threads:
        th.set_num_threads(args.threads)
    retain_freed_memory()  # as DORA's training does on a CPU
    inputs, targets = learnable_data(args.transitions)
    print(
        f"sb3_dora from {sb3_dora.__file__}, torch {th.__version__}, threads {th.get_num_threads()}, "
        f"{args.transitions} transitions, at most {args.epochs} epochs, {args.rounds} rounds"
    )
    results: dict[str, list[dict[str, float]]] = {p: [] for p in precisions}
    for round_ in range(args.rounds):
        for precision in precisions:
            result = fit_once(inputs, targets, precision, args.epochs, seed=round_)
            results[precision].append(result)
            print(
                f"round {round_} {precision:<8} {result['seconds']:7.2f} s, {result['epochs']:.0f} epochs, "
                f"{result['seconds'] / result['epochs']:6.2f} s/epoch, holdout MSE {result['holdout_mse']:.5f}"
            )
    for precision, runs in results.items():
        per_epoch = statistics.median(r["seconds"] / r["epochs"] for r in runs)
        mse = statistics.median(r["holdout_mse"] for r in runs)
        print(
            f"median {precision:<8} {per_epoch:6.2f} s/epoch ({per_epoch / args.transitions * 1e6:.1f} s per "
            f"million transitions), holdout MSE {mse:.5f}"
        )


if __name__ == "__main__":
    main()
