"""What a training's checkpoint costs: the time of one checkpoint against the training time between two.

For the paper's network sizes and the small CPU preset (synthetic Cheetah-sized data, as
``benchmarks/dora_updates.py``), times ``Checkpointer.write`` (an SB3 zip with optimizers and training state,
written under a temporary name and rotated) and the CQL update, and prints the fraction of the training time
that checkpoints take at the default frequency (every 10,000 steps or 10 minutes, whichever comes first).

    python benchmarks/checkpoint_cost.py [--seconds 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch as th
from dora_updates import PRESETS, rate, synthetic_dataset

from sb3_dora import DORA
from sb3_dora.checkpoint import CHECKPOINT_EVERY_MINUTES, CHECKPOINT_EVERY_STEPS, Checkpointer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=5.0)
    args = parser.parse_args()
    data = synthetic_dataset()
    print(
        f"torch threads {th.get_num_threads()}; default: every {CHECKPOINT_EVERY_STEPS} steps or "
        f"{CHECKPOINT_EVERY_MINUTES:g} minutes"
    )
    print(f"{'preset':<7} {'checkpoint s':>12} {'file MB':>8} {'CQL upd/s':>10} {'steps in 10 min':>15} {'cost':>7}")
    for name, preset in PRESETS.items():
        model = DORA(dataset=data, encoder_steps=0, device="cpu", seed=0, **preset)
        model.train_encoder(0)
        labels = model._label_transitions()
        cql_rate = rate(lambda model=model, labels=labels: model._offline_step(labels), args.seconds, lambda: None)
        with tempfile.TemporaryDirectory() as folder:
            checkpointer = Checkpointer(Path(folder) / "ckpt.zip", model.save)
            times = []
            for _ in range(5):
                start = time.perf_counter()
                checkpointer.write()
                times.append(time.perf_counter() - start)
            size = checkpointer.path.stat().st_size / 1e6
        write = statistics.median(times)
        interval = min(CHECKPOINT_EVERY_STEPS / cql_rate, 60.0 * CHECKPOINT_EVERY_MINUTES)  # seconds between two
        print(
            f"{name:<7} {write:>12.3f} {size:>8.2f} {cql_rate:>10.1f} {cql_rate * 600:>15.0f} "
            f"{write / (interval + write):>7.3%}"
        )


if __name__ == "__main__":
    main()
