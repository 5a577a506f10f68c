"""Encoder and CQL updates per second, and the CQL update's achieved GFLOP/s against a plain matmul peak.

Runs on synthetic offline data with the Cheetah dimensions (obs 17, action 6, 10 tasks), at the paper's sizes and
at those of the pipeline's ``cpu`` and ``quickstart`` presets (read from ``zoo_configs/dora.yml``), on the chosen
device. The FLOPs of one CQL update (forward and backward of
every network) are counted by ``torch.utils.flop_counter``; the peak is a large float32 matmul timed in the
same run. A second table gives the encoder updates per second of every method of ``zoo_configs/dora.yml``'s
registry that has an encoder (batch 256, H = 8; CORRO's CVAE fitted for one epoch first, not timed).

    python benchmarks/dora_updates.py [--device cpu] [--seconds 10] [--precisions float32,bfloat16] [--compile]
        [--threads N] [--repeats 3] [--presets paper,cpu,quickstart] [--main-only]

The fused critic's matmuls alone, at the CQL step's own shapes, give the ceiling of its largest part. Each
precision's rates are set against that precision's matmul peak, measured in the same run, right after the
row's updates; and since the machine's speed drifts during a run, the main table's rows take turns for
``--repeats`` rounds and each figure is the median of its rounds (the bfloat16 / float32 ratios the median of
the rounds' ratios). The main table also gives the minor page faults per CQL update of the row's process (on
a CPU, a step that faults in its activations afresh runs slower: ``benchmarks/allocator.py``). ``--compile``
adds a row per preset and precision with ``DORA(torch_compile=True)`` (the critics compiled), and the seconds
its first three steps took (the compilation).
"""

from __future__ import annotations

import argparse
import itertools
import math
import statistics
import time
import warnings

import gymnasium as gym
import numpy as np
import torch as th
from torch.utils.flop_counter import FlopCounterMode

from sb3_dora import DORA, PromptDT
from sb3_dora.config import default_config_path, load_hyperparams
from sb3_dora.data import MultiTaskDataset
from sb3_dora.data.storage import TaskDataset, build_meta
from sb3_dora.offline import upload
from sb3_dora.pipeline import load_methods, load_presets, merge


def preset_sizes(name: str) -> dict:
    """The update's sizes in ``sb3-dora run --preset NAME`` (``zoo_configs/dora.yml``): the env's settings with
    the preset's ``dora`` entries over them, as the pipeline merges them.

    :return: ``batch_size``, ``encoder_batch_size``, the CQL learner's ``learner_kwargs.cql_n_actions`` and
        ``policy_kwargs.net_arch``
    """
    preset = load_presets()[name]
    dora = merge(load_hyperparams(preset["env"], default_config_path("dora")), preset.get("dora") or {})
    sizes = {key: dora[key] for key in ("batch_size", "encoder_batch_size")}
    learner_kwargs = dict(cql_n_actions=dora["learner_kwargs"]["cql_n_actions"])
    return {
        **sizes,
        "learner_kwargs": learner_kwargs,
        "policy_kwargs": dict(net_arch=dora["policy_kwargs"]["net_arch"]),
    }


#: The sizes of the timed updates: the paper's (``dora.yml``'s env settings), and those of the pipeline's
#: ``cpu`` and ``quickstart`` presets.
PRESETS = {
    "paper": dict(
        batch_size=256,
        encoder_batch_size=256,
        learner_kwargs=dict(cql_n_actions=10),
        policy_kwargs=dict(net_arch=[256] * 3),
    ),
    "cpu": preset_sizes("cpu"),
    "quickstart": preset_sizes("quickstart"),
}


def synthetic_dataset(
    n_tasks: int = 10, n: int = 5000, obs_dim: int = 17, act_dim: int = 6, episode_len: int = 1000
) -> MultiTaskDataset:
    rng = np.random.default_rng(0)
    obs_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float64)
    act_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)
    tasks = []
    for k in range(n_tasks):
        done = np.zeros(n, dtype=bool)
        done[episode_len - 1 :: episode_len] = True
        arrays = {
            "observations": rng.normal(size=(n, obs_dim)),
            "actions": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
            "rewards": rng.normal(size=n).astype(np.float32),
            "next_observations": rng.normal(size=(n, obs_dim)),
            "terminated": np.zeros(n, dtype=bool),
            "truncated": done,
        }
        task = {"index": k, "split": "train", "log_scale": 0.0, "multiplier": 1.0, "parameter": "synthetic"}
        # HalfCheetah-gravity's id: its dimensions, and its termination function (never) for COMBO's rollouts.
        meta = build_meta(arrays, "DoraCheetahGravity-v0", {}, task, obs_space, act_space, {})
        tasks.append(TaskDataset(arrays, meta))
    return MultiTaskDataset(tasks)


def minor_faults() -> float:
    """:return: this process's minor page faults so far (NaN where ``resource`` is missing, as on Windows)."""
    try:
        import resource
    except ImportError:
        return math.nan
    return float(resource.getrusage(resource.RUSAGE_SELF).ru_minflt)


def rate(step, seconds: float, sync) -> float:
    step()  # warm-up
    sync()
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        step()
        n += 1
    sync()
    return n / (time.perf_counter() - start)


def matmul_peak(device: th.device, seconds: float, sync, dtype: th.dtype = th.float32) -> float:
    a = th.randn(2048, 2048, device=device, dtype=dtype)
    b = th.randn(2048, 2048, device=device, dtype=dtype)
    return rate(lambda: a @ b, seconds, sync) * 2 * 2048**3 / 1e9


def critic_matmul_ceiling(
    device: th.device, seconds: float, sync, dtype: th.dtype, rows: int, in_dim: int, width: int, layers: int
) -> float:
    """GFLOP/s of the fused twin critic's matmuls alone at the CQL step's own shapes: per layer the forward
    product and the two of its backward pass (input and weight gradients), no activation, bias or cast: what the
    update's largest part could reach if nothing else took time.

    :param rows: rows of the critic's input (``batch * (1 + 3 cql_n_actions)``)
    """
    dims = [in_dim, *[width] * layers, 1]
    weights = [th.randn(2, a, b, device=device, dtype=dtype) for a, b in itertools.pairwise(dims)]
    inputs = [th.randn(2, rows, a, device=device, dtype=dtype) for a in dims[:-1]]
    grads = [th.randn(2, rows, b, device=device, dtype=dtype) for b in dims[1:]]

    def step() -> None:
        for x, w, g in zip(inputs, weights, grads, strict=True):
            th.bmm(x, w)  # forward
            th.bmm(g, w.transpose(1, 2))  # gradient of the input
            th.bmm(x.transpose(1, 2), g)  # gradient of the weight

    flops = sum(3 * 2 * 2 * rows * a * b for a, b in itertools.pairwise(dims))
    return rate(step, seconds, sync) * flops / 1e9


def encoder_step(model: DORA, data: MultiTaskDataset, device: th.device) -> None:
    """One encoder update, as ``DORA.train_encoder`` runs it."""
    windows, task_ids = data.sample_windows(model.encoder_batch_size, model._rng)
    loss, _ = model.policy.context_encoder.representation_loss(upload(windows, device), upload(task_ids, device))
    model.encoder_optimizer.zero_grad(set_to_none=True)
    loss.backward()
    model.encoder_optimizer.step()


def method_encoder_rates(data: MultiTaskDataset, device: th.device, seconds: float, sync) -> None:
    """Print the encoder updates per second of each registry method with an encoder."""
    print(f"\n{'method':<14} {'latent_dim':>10} {'encoder upd/s':>13}")
    for name, entries in load_methods().items():
        if "algorithm" in entries or "learner" in entries:
            continue  # Prompt-DT has no encoder; DORA with another learner has DORA's
        kwargs = merge(dict(encoder_steps=0, encoder_batch_size=256, policy_kwargs=dict(net_arch=[64])), entries)
        if kwargs["policy_kwargs"].get("context_encoder_class") == "CorroEncoder":
            kwargs = merge(kwargs, dict(policy_kwargs=dict(context_encoder_kwargs=dict(cvae_epochs=1))))
        model = DORA(dataset=data, device=device, seed=0, **kwargs)
        encoder = model.policy.context_encoder
        if not encoder.trainable:
            continue
        encoder.setup_data(data)
        encoder.setup_tasks(data.n_tasks)
        encoder_rate = rate(lambda model=model: encoder_step(model, data, device), seconds, sync)
        print(f"{name:<14} {model.latent_dim:>10} {encoder_rate:>13.0f}")


def learner_rates(data: MultiTaskDataset, device: th.device, seconds: float, sync, precisions: list[str]) -> None:
    """Print the offline step's updates per second of every learner at the paper's sizes, and Prompt-DT's."""
    from sb3_dora.learners import LEARNERS, inherited_learner_kwargs

    print(f"\n{'learner':<8} {'precision':<9} {'critics':>7} {'upd/s':>7}")
    for name in LEARNERS:
        # The paper preset's learner_kwargs are CQL's: each learner takes those it has (COMBO's conservative term
        # all of them, EDAC none), and COMBO fits its dynamics for one epoch first, not timed (its rollouts,
        # every 1000 steps, neither).
        learner_kwargs = inherited_learner_kwargs(PRESETS["paper"], name)
        if name == "combo":
            learner_kwargs["dynamics_max_epochs"] = 1
        preset = {**PRESETS["paper"], "learner_kwargs": learner_kwargs}
        for precision in precisions:
            model = DORA(
                dataset=data, encoder_steps=0, device=device, seed=0, precision=precision, learner=name, **preset
            )
            model.train_encoder(0)
            labels = model._label_transitions()
            model._learner.setup(model, labels)

            def step(model=model, labels=labels) -> None:
                model._offline_step(labels)
                model.num_timesteps += 1  # as learn counts them (COMBO's rollouts are due by this count)

            updates = rate(step, seconds, sync)
            print(f"{name:<8} {precision:<9} {model.policy.n_critics:>7} {updates:>7.1f}")
    # Prompt-DT at the reference's sizes (K = 20, batch 16 per task, 3 layers x 128): episodes of 250 steps, so
    # that each task has prompt (5 best) and training episodes.
    episodes = synthetic_dataset(episode_len=250)
    for precision in precisions:
        model = PromptDT(dataset=episodes, device=device, seed=0, precision=precision)
        updates = rate(lambda model=model: model._train_step(), seconds, sync)
        print(f"{'promptdt':<8} {precision:<9} {'-':>7} {updates:>7.1f}")


class Row:
    """One row of the main table: a model's encoder and CQL updates, timed again at each :meth:`measure`."""

    def __init__(self, data: MultiTaskDataset, device: th.device, sync, precision: str, compiled: bool, preset: dict):
        self.precision, self.compiled, self.sync, self.data, self.device = precision, compiled, sync, data, device
        kwargs = dict(dataset=data, encoder_steps=0, device=device, seed=0, precision=precision, **preset)
        # Two copies: the encoder's updates on one whose encoder trains, the CQL stage's on one whose encoder is
        # frozen (as after DORA's first stage).
        self.encoder_model = DORA(**kwargs)
        self.encoder_model.policy.context_encoder.setup_tasks(data.n_tasks)
        self.model = DORA(torch_compile=compiled, **kwargs)
        self.model.train_encoder(0)
        self.labels = self.model._label_transitions()
        start = time.perf_counter()
        for _ in range(3):  # a compiled model compiles here (the critic's shapes and grad modes)
            self.model._offline_step(self.labels)
        sync()
        self.warm_up = time.perf_counter() - start
        counter = FlopCounterMode(display=False)
        with counter:
            self.model._offline_step(self.labels)
        self.flops = counter.get_total_flops()
        self.encoder: list[float] = []
        self.cql: list[float] = []
        self.peak: list[float] = []
        self.faults: list[float] = []  # minor page faults per CQL update

    def encoder_step(self) -> None:
        with self.encoder_model._autocast():
            encoder_step(self.encoder_model, self.data, self.device)

    def measure(self, seconds: float, dtype: th.dtype) -> None:
        self.encoder.append(rate(self.encoder_step, seconds, self.sync))
        updates = 0

        def cql_step() -> None:
            nonlocal updates
            self.model._offline_step(self.labels)
            updates += 1

        faults = minor_faults()
        self.cql.append(rate(cql_step, seconds, self.sync))
        self.faults.append((minor_faults() - faults) / updates)
        self.peak.append(matmul_peak(self.device, 1.0, self.sync, dtype))

    def median(self, name: str) -> float:
        if name == "achieved":
            return statistics.median(self.flops * r / 1e9 for r in self.cql)
        if name == "fraction":
            return statistics.median(self.flops * r / 1e9 / p for r, p in zip(self.cql, self.peak, strict=True))
        return statistics.median(getattr(self, name))


def parse_names(parser: argparse.ArgumentParser, text: str, known: dict) -> list[str]:
    """:return: the comma-separated names of ``text``, each one of ``known`` (else the parser's error)."""
    names = [name.strip() for name in text.split(",") if name.strip()]
    for name in names:
        if name not in known:
            parser.error(f"unknown name {name!r}: use one of {', '.join(known)}")
    return names


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--precisions", default="float32,bfloat16", help="comma-separated: float32, bfloat16")
    parser.add_argument("--compile", action="store_true", help="also time DORA(torch_compile=True)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats of each main-table row")
    parser.add_argument("--presets", default=",".join(PRESETS), help="comma-separated: the main table's presets")
    parser.add_argument(
        "--main-only", action="store_true", help="only the main table (not the ceiling, learners and methods)"
    )
    args = parser.parse_args()
    dtypes = {"float32": th.float32, "bfloat16": th.bfloat16}
    presets, precisions = parse_names(parser, args.presets, PRESETS), parse_names(parser, args.precisions, dtypes)
    # The FLOP counter's global module hooks make torch.compile warn that they fire twice; they count once.
    warnings.filterwarnings("ignore", message=r"Using `torch.compile\(module\)` when there are global hooks")
    if args.threads is not None:
        th.set_num_threads(args.threads)
    device = th.device(args.device)
    sync = th.cuda.synchronize if device.type == "cuda" else (lambda: None)
    data = synthetic_dataset()
    peaks = {p: matmul_peak(device, args.seconds / 2, sync, dtypes[p]) for p in precisions}
    print(f"device {device}, torch threads {th.get_num_threads()}")
    for precision, peak in peaks.items():
        print(f"{precision} matmul 2048^3: {peak:.1f} GFLOP/s")
    print(
        f"\neach rate the median of {args.repeats} interleaved repeats of {args.seconds:g} s, each against its "
        "precision's matmul peak measured right after it"
    )
    print(
        f"{'preset':<10} {'precision':<9} {'compile':>7} {'encoder upd/s':>13} {'CQL upd/s':>10} {'CQL GFLOP/upd':>14}"
        f" {'CQL GFLOP/s':>12} {'row peak':>9} {'of peak':>8} {'compile s':>9} {'faults/upd':>10}"
    )
    for name in presets:
        preset = PRESETS[name]
        rows = [
            Row(data, device, sync, precision, compiled, preset)
            for precision in precisions
            for compiled in ((False, True) if args.compile else (False,))
        ]
        # The machine's speed drifts over a run: the rows take turns, so that a slow spell is shared.
        for _ in range(args.repeats):
            for row in rows:
                row.measure(args.seconds, dtypes[row.precision])
        for row in rows:
            print(
                f"{name:<10} {row.precision:<9} {'yes' if row.compiled else 'no':>7} {row.median('encoder'):>13.0f} "
                f"{row.median('cql'):>10.1f} {row.flops / 1e9:>14.3f} {row.median('achieved'):>12.1f} "
                f"{row.median('peak'):>9.1f} {row.median('fraction'):>8.0%} "
                f"{row.warm_up if row.compiled else float('nan'):>9.1f} {row.median('faults'):>10.0f}"
            )
        base = {row.precision: row for row in rows if not row.compiled}
        if {"float32", "bfloat16"} <= base.keys():
            ratios = {
                part: statistics.median(
                    b / f for b, f in zip(getattr(base["bfloat16"], part), getattr(base["float32"], part), strict=True)
                )
                for part in ("cql", "encoder")
            }
            print(
                f"{name:<10} bfloat16 / float32, the median of the repeats' ratios: CQL {ratios['cql']:.2f}x, "
                f"encoder {ratios['encoder']:.2f}x"
            )
    if args.main_only:
        return
    paper = PRESETS["paper"]
    rows = paper["batch_size"] * (1 + 3 * paper["learner_kwargs"]["cql_n_actions"])
    print(f"\nthe paper-size critic's matmuls alone ({rows} rows, forward and backward products, nothing else):")
    for precision in precisions:
        ceiling = critic_matmul_ceiling(device, args.seconds / 2, sync, dtypes[precision], rows, 17 + 2 + 6, 256, 3)
        row_peak = matmul_peak(device, 1.0, sync, dtypes[precision])
        print(f"  {precision:<9} {ceiling:>8.1f} GFLOP/s, {ceiling / row_peak:.0%} of the 2048^3 peak {row_peak:.1f}")
    learner_rates(data, device, args.seconds, sync, precisions)
    method_encoder_rates(data, device, args.seconds, sync)


if __name__ == "__main__":
    main()
