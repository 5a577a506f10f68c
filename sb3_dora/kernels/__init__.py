"""Every CPU speed-up of the package, in one room, each with a switch that turns it off.

The maths modules (the policies, the learners, Prompt-DT) call these and read as the paper's equations; what is
here changes how fast a step runs, not what it computes (up to rounding, and the edge cases each module names).
The speed-ups and what each gains on the step a user waits for are listed in :data:`KERNELS`: the median step
time with the speed-up off over the time with it on, in fresh single-threaded processes taking turns, measured on
2026-12-18 on an AMD EPYC with AVX2 only (no AMX or AVX-512 BF16), in float32, with
``python benchmarks/kernels.py --rounds 2 --steps 10 --precisions float32``. In bfloat16 on that CPU (emulated:
4.7 s a paper-size CQL update against 0.23 s in float32) the fused critic gained 1.01x; the speed-ups were written
for bfloat16 on CPUs that have it in hardware, where no measurement of today exists.

Turn speed-ups off with the environment variable ``SB3_DORA_KERNELS_OFF``: a comma-separated list of names of
:data:`KERNELS`, or ``all``. It is read where each speed-up acts (a model built, a step run), so it reaches job
processes too. ``SB3_DORA_RETAIN_FREED_MEMORY=0`` (the allocator's own switch) still works.
"""

from __future__ import annotations

import os

#: The environment variable that turns speed-ups off.
OFF_VARIABLE = "SB3_DORA_KERNELS_OFF"

#: name -> (what it does, its measured gain).
KERNELS: dict[str, tuple[str, str]] = {
    "int_relu": (
        "ReLU and its backward as integer passes on the floats' bits (kernels.bits)",
        "1.08x on the paper-size CQL update, float32 (on top of fused_critic, which calls it)",
    ),
    "fused_critic": (
        "the twin critics' forward and backward as one autograd function, ReLU in place (kernels.fused_critic)",
        "1.16x on the paper-size CQL update, float32",
    ),
    "cpu_dropout": (
        "Prompt-DT's dropout masks from a quarter of the random draws, applied on the bits (kernels.dropout)",
        "1.05x on Prompt-DT's training step at the reference's sizes, float32",
    ),
    "cpu_transformer": (
        "Prompt-DT's transformer layer with a fused feed-forward block and batch-first attention (kernels.transformer)",
        "1.47x on Prompt-DT's training step at the reference's sizes, float32",
    ),
    "fused_adam": (
        "every optimizer's Adam / AdamW step as torch's fused kernel (kernels.optim)",
        "0.98x on the paper-size CQL update, float32: no gain there; kept since it costs no line of the maths "
        "and turning it off changes every training's weights by rounding",
    ),
    "retain_freed_memory": (
        "glibc keeps the memory a training step frees for the next one (kernels.allocator)",
        "1.14x on the paper-size CQL update, float32",
    ),
}


def disabled() -> frozenset[str]:
    """:return: the names of the speed-ups turned off by :data:`OFF_VARIABLE`
    :raises ValueError: for a name that is not one of :data:`KERNELS`"""
    text = os.environ.get(OFF_VARIABLE, "").strip()
    if not text:
        return frozenset()
    if text == "all":
        return frozenset(KERNELS)
    names = frozenset(part.strip() for part in text.split(",") if part.strip())
    unknown = sorted(names - set(KERNELS))
    if unknown:
        raise ValueError(
            f"{OFF_VARIABLE} names unknown speed-ups {unknown}: use 'all' or some of {', '.join(KERNELS)}."
        )
    return names


def enabled(name: str) -> bool:
    """:return: whether the speed-up ``name`` (one of :data:`KERNELS`) is on"""
    if name not in KERNELS:
        raise KeyError(f"No speed-up named {name!r}: the speed-ups are {', '.join(KERNELS)}.")
    return name not in disabled()
