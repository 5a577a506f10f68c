"""Where one CQL update's time goes: the real ``CQL.update``, timed part by part, in both precisions.

Each function that ``sb3_dora.learners.cql.CQL.update`` calls is wrapped with a timer in the module it is looked
up in, so the update that runs is the library's own, in its own order; the critics' backward pass and their
optimizer step are timed apart inside ``critic_step``. "batch and losses" is the rest: drawing the
batch, and the loss arithmetic between the parts. The precisions take turns in blocks of ``--steps`` updates
(after 3 untimed ones: taking turns at every update would charge each precision for the other's churn of the
caches and the allocator), so that a slow spell of the machine falls on both; each figure is the median over
the timed updates, in milliseconds. On a GPU (``--device cuda``) each part waits for the device's queue before
and after it, so that each part's time is its own (the update then runs slower than it would unsynchronised).

Only the critics' CQL pass, forward and backward, runs at ``batch x (1 + 3 cql_n_actions)`` rows (7936 in the
paper preset: 256 states x (1 + 3 x 10) actions); every other part runs networks on ``batch`` or ``2 batch``
rows.

    python benchmarks/cql_phases.py [--device cpu] [--rounds 6] [--steps 10] [--threads N] [--presets paper,cpu]
        [--precisions float32,bfloat16]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import defaultdict
from collections.abc import Callable

import torch as th
from dora_updates import PRESETS, parse_names, synthetic_dataset

import sb3_dora.learners.base as base
import sb3_dora.learners.cql as cql
from sb3_dora import DORA

#: The parts of CQL.update, by the function that runs each (in the module where CQL.update looks it up).
PARTS = ["actor_and_entropy_step", "sampled_actions", "deterministic_target", "data_and_sampled_q", "cql_penalty"]


def part_labels(batch_size: int, n_actions: int) -> dict[str, str]:
    """:return: what each timed part is, with the rows its networks run on."""
    return {
        "actor_and_entropy_step": f"actor and entropy steps ({batch_size} rows)",
        "sampled_actions": f"penalty's samples: actor at s, s' ({2 * batch_size} rows)",
        "deterministic_target": f"target critics at s' ({batch_size} rows)",
        "data_and_sampled_q": f"critics' CQL pass, forward ({batch_size * (1 + 3 * n_actions)} rows)",
        "cql_penalty": "logsumexp penalty",
        "critic_backward": f"critics' CQL pass, backward ({batch_size * (1 + 3 * n_actions)} rows)",
        "critic_optimizer": "critics' Adam step",
        "polyak": "target critics' Polyak update",
        "rest": "batch and losses",
        "total": "the whole update",
    }


class Timers:
    """Wall time per named part of the step now running.

    :param sync: waits for the device's queued work (CUDA), so that each part's time is its own
    """

    def __init__(self, sync: Callable[[], None]) -> None:
        self.step: dict[str, float] = defaultdict(float)
        self.sync = sync

    def wrap(self, name: str, fn: Callable) -> Callable:
        def timed(*args, **kwargs):
            self.sync()
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.sync()
                self.step[name] += time.perf_counter() - start

        return timed


def instrument(models: list[DORA], timers: Timers) -> Callable[[], None]:
    """Wrap the parts of the CQL update with ``timers``: the functions ``CQL.update`` calls, and inside
    ``critic_step`` the models' critic optimizer steps and the Polyak update (its backward pass is the rest of
    ``critic_step``). :return: a function that undoes it."""
    originals = {name: getattr(cql, name) for name in [*PARTS, "critic_step"]}
    for name, fn in originals.items():
        setattr(cql, name, timers.wrap(name, fn))
    original_polyak = base.polyak_update
    base.polyak_update = timers.wrap("polyak", original_polyak)
    for model in models:
        model.critic_optimizer.step = timers.wrap("critic_optimizer", model.critic_optimizer.step)

    def undo() -> None:
        for name, fn in originals.items():
            setattr(cql, name, fn)
        base.polyak_update = original_polyak
        for model in models:
            del model.critic_optimizer.step  # the class's method again

    return undo


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=6, help="blocks of updates per precision, taking turns")
    parser.add_argument("--steps", type=int, default=10, help="timed updates per block")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--presets", default="paper", help=f"comma-separated, of: {', '.join(PRESETS)}")
    parser.add_argument("--precisions", default="float32,bfloat16", help="comma-separated: float32, bfloat16")
    args = parser.parse_args()
    presets = parse_names(parser, args.presets, PRESETS)
    precisions = parse_names(parser, args.precisions, {"float32": th.float32, "bfloat16": th.bfloat16})
    if args.threads is not None:
        th.set_num_threads(args.threads)
    print(
        f"torch {th.__version__}, device {args.device}, threads {th.get_num_threads()}, median ms per update over "
        f"{args.rounds} blocks of {args.steps} updates"
    )
    device = th.device(args.device)
    sync = th.cuda.synchronize if device.type == "cuda" else (lambda: None)
    data = synthetic_dataset()
    for preset in presets:
        models = {}
        for precision in precisions:
            model = DORA(dataset=data, encoder_steps=0, device=device, seed=0, precision=precision, **PRESETS[preset])
            model.train_encoder(0)
            labels = model._label_transitions()
            for _ in range(3):  # warm-up
                model._offline_step(labels)
            models[precision] = (model, labels)
        times: dict[str, dict[str, list[float]]] = {p: defaultdict(list) for p in precisions}
        timers = Timers(sync)
        undo = instrument([model for model, _ in models.values()], timers)
        try:
            for _ in range(args.rounds):
                for precision, (model, labels) in models.items():  # the precisions take turns, block by block
                    for _ in range(3):  # untimed: the other precision's block has just churned caches and allocator
                        model._offline_step(labels)
                    for _ in range(args.steps):
                        timers.step.clear()
                        sync()
                        start = time.perf_counter()
                        model._offline_step(labels)
                        sync()
                        total = time.perf_counter() - start
                        parts = dict(timers.step)
                        # critic_step's own time, less the optimizer step and the Polyak update it ran: its backward
                        parts["critic_backward"] = (
                            parts.pop("critic_step") - parts["critic_optimizer"] - parts["polyak"]
                        )
                        for part, seconds in parts.items():
                            times[precision][part].append(seconds * 1e3)
                        times[precision]["rest"].append((total - sum(parts.values())) * 1e3)
                        times[precision]["total"].append(total * 1e3)
        finally:
            undo()
        print(f"\npreset {preset}")
        print(f"{'part':<48}" + "".join(f" {p:>9} {'share':>6}" for p in precisions))
        sizes = PRESETS[preset]["batch_size"], PRESETS[preset]["learner_kwargs"]["cql_n_actions"]
        for part, label in part_labels(*sizes).items():
            cells = ""
            for precision in precisions:
                median = statistics.median(times[precision][part])
                share = median / statistics.median(times[precision]["total"])
                cells += f" {median:>9.2f} {share:>6.0%}"
            print(f"{label:<48}{cells}")


if __name__ == "__main__":
    main()
