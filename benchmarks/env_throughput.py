"""Steps per second of each DORA env against its bare v5 env, side by side in one run.

Both go through ``gymnasium.make`` (same time limit and checker wrappers), take the same pre-drawn random
actions and reset on termination, so the difference is the cost of NonStationaryDynamics.

    python benchmarks/env_throughput.py [--steps 20000] [--change-every 50] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import nonstationary_envs


def steps_per_second(env_id: str, steps: int, repeats: int, **kwargs) -> float:
    env = gym.make(env_id, **kwargs)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, *env.action_space.shape)).astype(np.float32)
    best = 0.0
    for _ in range(repeats):  # best of n: the least disturbed run by the rest of the machine
        env.reset(seed=0)
        start = time.perf_counter()
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        best = max(best, steps / (time.perf_counter() - start))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--change-every", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"{'env':<24} {'base':<26} {'bare sps':>10} {'wrapped sps':>12} {'overhead':>9}")
    for env_id, family in nonstationary_envs.FAMILIES.items():
        if not env_id.startswith("Dora"):
            continue
        bare = steps_per_second(family["base_env_id"], args.steps, args.repeats)
        wrapped = steps_per_second(
            env_id, args.steps, args.repeats, split="nonstationary", change_every=args.change_every
        )
        print(f"{env_id:<24} {family['base_env_id']:<26} {bare:>10.0f} {wrapped:>12.0f} {1 - wrapped / bare:>8.1%}")


if __name__ == "__main__":
    main()
