"""Page faults and time of a training step with glibc's default thresholds and with ``retain_freed_memory``.

Each measurement is a fresh process (the allocator's state is the process's): it builds the model at the
chosen preset's sizes, warms it up, then runs ``--blocks`` blocks of ``--steps`` updates of the chosen stage
and prints the minor page faults and the milliseconds per update of each block. ``default`` turns the library's
setting off (``SB3_DORA_RETAIN_FREED_MEMORY=0``), ``retained`` leaves it on; the two take turns for ``--rounds``
rounds, so that the machine's slow spells fall on both. Some default processes fault and others do not, so the
table counts the processes that did.

    python benchmarks/allocator.py [--rounds 6] [--blocks 3] [--steps 20] [--preset paper]
        [--precisions bfloat16,float32] [--stages cql,encoder]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

VARIANTS = ("default", "retained")


def child(args: argparse.Namespace) -> None:
    """One process's measurement, printed as one JSON line."""
    import torch as th
    from dora_updates import PRESETS, encoder_step, minor_faults, synthetic_dataset

    from sb3_dora import DORA
    from sb3_dora.kernels.allocator import retain_freed_memory

    retain_freed_memory()  # as DORA's training does it; SB3_DORA_RETAIN_FREED_MEMORY=0 turns it off
    data = synthetic_dataset()
    model = DORA(dataset=data, encoder_steps=0, device="cpu", seed=0, precision=args.precision, **PRESETS[args.preset])
    if args.stage == "cql":
        model.train_encoder(0)  # frozen, as after DORA's first stage
        labels = model._label_transitions()

        def step() -> None:
            model._offline_step(labels)
    else:
        model.policy.context_encoder.setup_tasks(data.n_tasks)  # untrained, as in the first stage

        def step() -> None:
            with model._autocast():
                encoder_step(model, data, model.device)

    for _ in range(10):
        step()
    blocks = []
    for _ in range(args.blocks):
        faults = minor_faults()
        start = time.perf_counter()
        for _ in range(args.steps):
            step()
        ms = (time.perf_counter() - start) / args.steps * 1e3
        blocks.append({"ms": ms, "faults": (minor_faults() - faults) / args.steps})
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"blocks": blocks, "maxrss_mb": maxrss, "threads": th.get_num_threads()}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--blocks", type=int, default=3)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--precisions", default="bfloat16,float32")
    parser.add_argument("--stages", default="cql,encoder")
    parser.add_argument("--child", choices=VARIANTS, help=argparse.SUPPRESS)
    parser.add_argument("--precision", help=argparse.SUPPRESS)
    parser.add_argument("--stage", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    here = Path(__file__).resolve().parent
    rows = [(s, p) for s in args.stages.split(",") for p in args.precisions.split(",")]
    results: dict[tuple[str, str, str], list[dict]] = {}
    print(f"preset {args.preset}, {args.rounds} processes per row and variant, {args.blocks} blocks of {args.steps}")
    for _ in range(args.rounds):
        for stage, precision in rows:
            for variant in VARIANTS:
                env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
                env["SB3_DORA_RETAIN_FREED_MEMORY"] = "1" if variant == "retained" else "0"
                command = [sys.executable, str(Path(__file__).resolve()), "--child", variant]
                command += ["--precision", precision, "--stage", stage, "--preset", args.preset]
                command += ["--blocks", str(args.blocks), "--steps", str(args.steps)]
                out = subprocess.run(command, env=env, cwd=here, capture_output=True, text=True, check=True)
                result = json.loads(out.stdout.strip().splitlines()[-1])
                results.setdefault((stage, precision, variant), []).append(result)
                blocks = result["blocks"]
                print(
                    f"  {stage:8} {precision:9} {variant:9} ms/update "
                    + " ".join(f"{b['ms']:6.1f}" for b in blocks)
                    + "  faults/update "
                    + " ".join(f"{b['faults']:6.0f}" for b in blocks)
                    + f"  max RSS {result['maxrss_mb']:.0f} MB",
                    flush=True,
                )
    print(
        f"\n{'stage':8} {'precision':9} {'variant':9} {'median ms':>10} {'median faults':>14} "
        f"{'processes faulting':>19} {'max RSS MB':>11}"
    )
    for (stage, precision, variant), runs in results.items():
        ms = statistics.median(b["ms"] for r in runs for b in r["blocks"])
        faults = statistics.median(b["faults"] for r in runs for b in r["blocks"])
        faulting = sum(any(b["faults"] > 100 for b in r["blocks"]) for r in runs)
        rss = max(r["maxrss_mb"] for r in runs)
        print(
            f"{stage:8} {precision:9} {variant:9} {ms:10.1f} {faults:14.0f} {f'{faulting} of {len(runs)}':>19} "
            f"{rss:11.0f}"
        )


if __name__ == "__main__":
    main()
