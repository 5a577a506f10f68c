"""Distortion-loss hyperparameters the paper does not give (alpha, lambda) and the KL scale (latent_std).

Trains DoraEncoder on random-action data of the 10 training tasks and reports the linear-probe R^2 of the true
log-parameter from z on windows of the 10 IID test tasks:

    python benchmarks/encoder_sweep.py [--env DoraCheetahGravity-v0] [--steps 1500]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch as th
from encoder_design import encode, task_dataset

from sb3_dora import DORA
from sb3_dora.data import MultiTaskDataset
from sb3_dora.diagnostics import linear_probe_r2

GRID = [
    dict(distortion_alpha=0.1, ema_lambda=0.1, latent_std=0.5, beta=1.0),
    dict(distortion_alpha=1.0, ema_lambda=0.1, latent_std=0.5, beta=1.0),
    dict(distortion_alpha=0.01, ema_lambda=0.1, latent_std=0.5, beta=1.0),
    dict(distortion_alpha=0.1, ema_lambda=0.01, latent_std=0.5, beta=1.0),
    dict(distortion_alpha=0.1, ema_lambda=0.1, latent_std=0.1, beta=1.0),
    dict(distortion_alpha=0.1, ema_lambda=0.1, latent_std=0.5, beta=0.0),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="DoraCheetahGravity-v0")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--transitions", type=int, default=3000)
    args = parser.parse_args()
    th.set_num_threads(1)
    train = MultiTaskDataset([task_dataset(args.env, "train", k, args.transitions, None, seed=k) for k in range(10)])
    iid = [MultiTaskDataset([task_dataset(args.env, "iid", k, 400, None, seed=100 + k)]) for k in range(10)]
    print(f"{args.env}: random actions, 10 tasks x {args.transitions} transitions, {args.steps} encoder steps, lr 3e-4")
    print(f"{'alpha':>6} {'lambda':>7} {'latent_std':>10} {'beta':>5} {'IID R2':>7}")
    for config in GRID:
        model = DORA(dataset=train, encoder_steps=args.steps, seed=0, device="cpu", **config)
        model.train_encoder(args.steps, log_interval=0)
        z = [encode(model, d, min_history=0) for d in iid]
        u = [np.full(len(zi), d.log_scales[0]) for zi, d in zip(z, iid, strict=True)]
        r2 = linear_probe_r2(np.concatenate(z), np.concatenate(u))
        print(
            f"{config['distortion_alpha']:>6} {config['ema_lambda']:>7} {config['latent_std']:>10} "
            f"{config['beta']:>5} {r2:>7.3f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
