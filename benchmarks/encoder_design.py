"""Encoder design choices measured where they matter: data whose behaviour policy differs in every task.

Each training task's data come from its own behaviour policy (a fixed random linear policy plus noise), so that
an encoder can tell the tasks apart by their actions alone. The encoders are then probed on windows from the
IID test tasks played by *uniformly random* actions, a policy none of them saw: a high linear-probe R^2 of the
log-parameter there means that z follows the dynamics, not the behaviour policy. The policy-bias ratio is the
spread of z across behaviour policies within one dynamics over the spread across dynamics (lower is better).

    python benchmarks/encoder_design.py [--env DoraPendulumGravity-v0] [--steps 1500] [--seeds 0,1]
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th

import nonstationary_envs
from sb3_dora import DORA
from sb3_dora.data import MultiTaskDataset
from sb3_dora.data.collect import record_rollouts
from sb3_dora.data.storage import TaskDataset, build_meta
from sb3_dora.diagnostics import linear_probe_r2, policy_bias_ratio

CONFIGS = {
    "no debias (beta=0)": dict(beta=0.0),
    "debias beta=1": dict(beta=1.0),
    "debias beta=1, detached prefix": dict(beta=1.0, context_encoder_kwargs=dict(detach_prefix=True)),
    "debias beta=10": dict(beta=10.0),
}


def linear_policy(env: gym.Env, seed: int):
    rng = np.random.default_rng(seed)
    weights = rng.normal(size=(env.action_space.shape[0], env.observation_space.shape[0]))
    bias = rng.uniform(-0.8, 0.8, env.action_space.shape[0])
    noise = np.random.default_rng(seed + 1)
    return lambda obs: np.tanh(weights @ obs * 0.3 + bias + 0.2 * noise.normal(size=bias.shape)).astype(np.float32)


def task_dataset(env_id: str, split: str, task: int, n: int, policy_seed: int | None, seed: int) -> TaskDataset:
    env = gym.make(env_id, split=split, task=task)
    policy = None if policy_seed is None else linear_policy(env, policy_seed)
    arrays = record_rollouts(env, n, policy=policy, seed=seed)
    info = nonstationary_envs.task_set(env_id, split)[task].to_dict()
    return TaskDataset(arrays, build_meta(arrays, env_id, {}, info, env.observation_space, env.action_space, {}))


def encode(model: DORA, data: MultiTaskDataset, min_history: int = 3) -> np.ndarray:
    t = np.flatnonzero(np.arange(len(data)) - data.episode_start >= min_history)
    with th.no_grad():
        return model.policy.context_encoder(th.as_tensor(data.windows(t))).numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="DoraPendulumGravity-v0")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--transitions", type=int, default=3000)
    parser.add_argument("--seeds", default="0,1")
    args = parser.parse_args()
    th.set_num_threads(1)
    train = MultiTaskDataset(
        [task_dataset(args.env, "train", k, args.transitions, policy_seed=10 * k, seed=k) for k in range(10)]
    )
    iid = [MultiTaskDataset([task_dataset(args.env, "iid", k, 300, None, seed=100 + k)]) for k in range(10)]
    # Policy-bias probe: 5 unseen dynamics, each played by two behaviour policies of the training data.
    bias_sets = [
        [MultiTaskDataset([task_dataset(args.env, "iid", k, 300, policy_seed=p, seed=200 + k)]) for p in (0, 10)]
        for k in range(5)
    ]
    print(
        f"{args.env}: 10 training tasks x {args.transitions} transitions, one behaviour policy per task; "
        f"{args.steps} encoder steps (batch 256, lr 1e-3)"
    )
    print(f"{'encoder':<34} {'seed':>4} {'IID R2 (random actions)':>24} {'policy-bias ratio':>18}")
    for name, config in CONFIGS.items():
        for seed in (int(s) for s in args.seeds.split(",")):
            kwargs = {k: v for k, v in config.items() if k != "context_encoder_kwargs"}
            policy_kwargs = {"net_arch": [32], "context_encoder_kwargs": config.get("context_encoder_kwargs", {})}
            model = DORA(
                dataset=train,
                encoder_steps=args.steps,
                encoder_lr=1e-3,
                seed=seed,
                device="cpu",
                policy_kwargs=policy_kwargs,
                **kwargs,
            )
            model.train_encoder(args.steps, log_interval=0)
            z = [encode(model, d) for d in iid]
            u = [np.full(len(zi), d.log_scales[0]) for zi, d in zip(z, iid, strict=True)]
            r2 = linear_probe_r2(np.concatenate(z), np.concatenate(u))
            points = pd.concat(
                [
                    pd.DataFrame(z, columns=[f"z_{d}" for d in range(z.shape[1])]).assign(task=k, policy=p)
                    for k, pair in enumerate(bias_sets)
                    for p, z in enumerate(encode(model, d) for d in pair)
                ]
            )
            print(f"{name:<34} {seed:>4} {r2:>24.3f} {policy_bias_ratio(points):>18.3f}", flush=True)


if __name__ == "__main__":
    main()
