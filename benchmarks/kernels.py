"""What each CPU speed-up of ``sb3_dora.kernels`` gains on the step a user waits for, measured with it off and on.

    python benchmarks/kernels.py [--rounds 3] [--steps 20] [--precisions float32,bfloat16] [--kernels ...]

For each speed-up the step it speeds up runs in fresh processes, with ``SB3_DORA_KERNELS_OFF`` naming it (off)
and not (on), the two taking turns for ``--rounds`` rounds so that the machine's slow spells fall on both:

- ``fused_critic``, ``int_relu``: one DORA CQL update (``DORA._offline_step``, the encoder frozen) at the paper's
  sizes (batch 256, 10 sampled actions, critics 3 x 256) on synthetic Cheetah-sized data;
- ``cpu_dropout``, ``cpu_transformer``: one Prompt-DT training step at the reference's sizes;
- ``retain_freed_memory``, ``fused_adam``: the same DORA CQL update.

Each figure is the median over rounds of each process's median step time; ``gain`` is off / on (above 1: the
speed-up pays). The table is in markdown, with torch's version, the threads and the CPU's model name above it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

#: speed-up -> the step it is measured on.
STEPS = {
    "fused_critic": "cql",
    "int_relu": "cql",
    "retain_freed_memory": "cql",
    "fused_adam": "cql",
    "cpu_dropout": "promptdt",
    "cpu_transformer": "promptdt",
}


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def child(step: str, precision: str, steps: int) -> None:
    """One process's measurement: prints the median milliseconds of ``steps`` steps as JSON."""
    import torch as th

    sys.path.insert(0, str(Path(__file__).parent))
    from dora_updates import PRESETS, synthetic_dataset

    from sb3_dora import DORA, PromptDT

    th.set_num_threads(1)
    if step == "cql":
        data = synthetic_dataset()
        model = DORA(dataset=data, encoder_steps=0, device="cpu", seed=0, precision=precision, **PRESETS["paper"])
        model.train_encoder(0)
        labels = model._label_transitions()
        run = lambda: model._offline_step(labels)  # noqa: E731
    else:
        model = PromptDT(dataset=synthetic_dataset(episode_len=250), seed=0, precision=precision)
        run = model._train_step
    for _ in range(3):
        run()
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        run()
        times.append(1000 * (time.perf_counter() - start))
    print(json.dumps({"ms": statistics.median(times)}))


def measure(kernel: str, off: bool, precision: str, steps: int) -> float:
    env = {**os.environ, "SB3_DORA_KERNELS_OFF": kernel if off else ""}
    command = [sys.executable, __file__, "--child", STEPS[kernel], precision, str(steps)]
    output = subprocess.run(command, env=env, check=True, capture_output=True, text=True).stdout
    return float(json.loads(output.strip().splitlines()[-1])["ms"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--precisions", default="float32,bfloat16")
    parser.add_argument("--kernels", default=",".join(STEPS))
    parser.add_argument("--child", nargs=3, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        step, precision, steps = args.child
        child(step, precision, int(steps))
        return
    import torch as th

    print(f"torch {th.__version__}, 1 thread per process, {_cpu_name()}\n")
    print("| speed-up | step | precision | off (ms) | on (ms) | gain (off / on) |")
    print("|---|---|---|---|---|---|")
    for kernel in args.kernels.split(","):
        for precision in args.precisions.split(","):
            times: dict[bool, list[float]] = {True: [], False: []}
            for _ in range(args.rounds):
                for off in (True, False):
                    times[off].append(measure(kernel, off, precision, args.steps))
            off_ms, on_ms = statistics.median(times[True]), statistics.median(times[False])
            print(
                f"| {kernel} | {STEPS[kernel]} | {precision} | {off_ms:.1f} | {on_ms:.1f} | {off_ms / on_ms:.2f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
