"""Another library's CQL on the same machine: d3rlpy's ``CQL`` updates per second at the paper's sizes, against
which ``benchmarks/dora_updates.py``'s CQL rows can be read.

d3rlpy is not a dependency of sb3-dora; run this in an environment that has it (``pip install d3rlpy``, its
own torch). The data are synthetic transitions with the dimensions of DORA's CQL stage on HalfCheetah: the
observation is ``[s, z]`` (17 + 2), the action 6-D; the networks are the paper's (actor and twin critics 3x256),
batch 256, 10 sampled actions per kind. d3rlpy's CQL keeps its Lagrangian ``alpha`` and its temperature
optimiser (two more small steps than DORA's CQL, which holds the penalty's weight fixed). Its FLOPs per update
are counted as ``dora_updates.py`` counts DORA's, with ``torch.utils.flop_counter``.

    python benchmarks/reference_cql.py [--seconds 10] [--threads N] [--compile]
"""

from __future__ import annotations

import argparse
import time

import d3rlpy
import numpy as np
import torch as th
from torch.utils.flop_counter import FlopCounterMode


def matmul_peak(seconds: float) -> float:
    """GFLOP/s of a float32 2048^3 matmul, as ``dora_updates.py`` measures it (restated here: this script runs where
    d3rlpy is installed, not necessarily sb3-dora)."""
    a, b = th.randn(2048, 2048), th.randn(2048, 2048)
    a @ b
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        a @ b
        n += 1
    return n / (time.perf_counter() - start) * 2 * 2048**3 / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--compile", action="store_true", help="also time d3rlpy's compile_graph=True")
    args = parser.parse_args()
    if args.threads is not None:
        th.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    n, obs_dim, act_dim = 50_000, 17 + 2, 6
    terminals = np.zeros(n)
    terminals[999::1000] = 1.0
    dataset = d3rlpy.dataset.MDPDataset(
        observations=rng.normal(size=(n, obs_dim)).astype(np.float32),
        actions=rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        rewards=rng.normal(size=n).astype(np.float32),
        terminals=terminals,
    )
    peak = matmul_peak(args.seconds / 2)
    print(f"d3rlpy {d3rlpy.__version__}, torch {th.__version__}, threads {th.get_num_threads()}")
    print(f"float32 matmul 2048^3: {peak:.1f} GFLOP/s")
    print(f"{'compile':>7} {'CQL upd/s':>10} {'GFLOP/upd':>10} {'GFLOP/s':>8} {'of peak':>8}")
    for compiled in (False, True) if args.compile else (False,):
        net = d3rlpy.models.VectorEncoderFactory(hidden_units=[256, 256, 256])
        cql = d3rlpy.algos.CQLConfig(
            batch_size=256,
            n_action_samples=10,
            n_critics=2,
            actor_encoder_factory=net,
            critic_encoder_factory=net,
            compile_graph=compiled,
        ).create(device="cpu:0")
        cql.build_with_dataset(dataset)
        buffer = dataset  # an MDPDataset is a replay buffer

        def step(cql=cql, buffer=buffer) -> None:
            cql.update(buffer.sample_transition_batch(256))

        for _ in range(3):  # warm-up (and the compilation)
            step()
        counter = FlopCounterMode(display=False)
        with counter:
            step()
        flops = counter.get_total_flops()
        count, start = 0, time.perf_counter()
        while time.perf_counter() - start < args.seconds:
            step()
            count += 1
        rate = count / (time.perf_counter() - start)
        row_peak = matmul_peak(1.0)
        print(
            f"{'yes' if compiled else 'no':>7} {rate:>10.1f} {flops / 1e9:>10.2f} {flops * rate / 1e9:>8.1f} "
            f"{flops * rate / 1e9 / row_peak:>8.0%}"
        )


if __name__ == "__main__":
    main()
