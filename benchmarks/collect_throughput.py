"""Behaviour-data collection throughput: transitions per second with 1 and with 2 worker jobs.

Collects the same tasks twice into temporary folders, with the packaged SAC config (networks 256x256, batch
256, one gradient step per transition) and a short random warm-up, so that most of the time is SAC training:

    python benchmarks/collect_throughput.py [--env DoraPendulumGravity-v0] [--tasks 2] [--transitions 3000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import yaml

from sb3_dora.config import default_config_path, load_hyperparams
from sb3_dora.data.collect import collect


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="DoraPendulumGravity-v0")
    parser.add_argument("--tasks", type=int, default=2)
    parser.add_argument("--transitions", type=int, default=3000)
    parser.add_argument("--learning-starts", type=int, default=500)
    args = parser.parse_args()
    hyperparams = load_hyperparams(args.env, default_config_path("sac"))
    hyperparams["learning_starts"] = args.learning_starts
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "sac.yml"
        config.write_text(yaml.safe_dump({args.env: hyperparams}))
        total = args.tasks * args.transitions
        print(
            f"{args.env}: {args.tasks} tasks x {args.transitions} transitions, learning_starts {args.learning_starts}"
        )
        print(f"{'n_jobs':>6} {'seconds':>8} {'transitions/s':>14}")
        for n_jobs in (1, 2):
            start = time.perf_counter()
            collect(
                args.env,
                Path(tmp) / f"jobs{n_jobs}",
                tasks=range(args.tasks),
                transitions=args.transitions,
                n_jobs=n_jobs,
                config=config,
                progress_bar=False,
            )
            seconds = time.perf_counter() - start
            print(f"{n_jobs:>6} {seconds:>8.1f} {total / seconds:>14.0f}")


if __name__ == "__main__":
    main()
