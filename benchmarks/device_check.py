"""Every method of the registry trained briefly on a device in both precisions, saved, loaded on the CPU and asked
for actions: the first thing to run on a GPU, since the tests run on CPUs only.

Each method of ``zoo_configs/dora.yml``'s registry is built as ``sb3-dora run`` builds it, with the settings of
``--preset`` (default ``quickstart``) for Cheetah-gravity, on synthetic data of Cheetah's sizes made here (4 tasks
x 2,000 transitions in episodes of 250 steps). Then, for each precision:

- it trains on ``--device`` (default ``cuda`` when there is one): ``--encoder-steps`` encoder steps and
  ``--steps`` offline steps (Prompt-DT: ``--steps`` steps; COMBO's dynamics and CORRO's CVAE for one epoch);
- it is saved, loaded on the CPU, and both copies act along the same 4 steps of 8 parallel envs (observations
  drawn from the data; the oracle's task parameter 0). The greatest difference between their actions is
  printed: float32 weights on two devices (predictions are float32 in either precision), so it should be far
  below the tolerance, 1e-3.

A row that fails prints the error's last line and the script goes on; the exit status is 1 if any failed. The
seconds are those of the whole row (model, training with its warm-up, save, load), not a throughput: for that,
``dora_updates.py`` and ``cql_phases.py``.

    python benchmarks/device_check.py [--device cuda] [--methods dora,escp,...] [--precisions float32,bfloat16]
        [--encoder-steps 20] [--steps 20] [--preset quickstart]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np
import torch as th
from dora_updates import parse_names, synthetic_dataset

from sb3_dora import DORA
from sb3_dora.pipeline import load_methods, merge, method_algorithm, method_settings, resolve_settings

#: Largest difference allowed between the device's and the CPU's actions.
TOLERANCE = 1e-3


def act(model, observations: np.ndarray) -> np.ndarray:
    """The actions of ``model`` along the sequence ``observations`` ``(T, n_envs, obs_dim)``, from a fresh state."""
    state, actions = None, []
    starts = np.ones(observations.shape[1], dtype=bool)
    for obs in observations:
        action, state = model.predict(obs, state, episode_start=starts, deterministic=True)
        starts = np.zeros_like(starts)
        actions.append(action)
    return np.stack(actions)


def check(algorithm: type, kwargs: dict, data, steps: int, folder: Path, sync) -> tuple[float, float]:
    """Train, save, load on the CPU and compare actions.

    :return: the largest action difference and the row's seconds
    """
    start = time.perf_counter()
    model = algorithm(dataset=data, seed=0, **kwargs)
    model.learn(steps)
    sync()
    path = folder / "model.zip"
    model.save(path)
    loaded = algorithm.load(path, device="cpu")
    # 4 steps of 8 parallel envs, the observations as the model sees them (the oracle's hold the task parameter)
    rows = np.random.default_rng(0).integers(len(data), size=(4, 8))
    observations = data.observations[rows].astype(np.float32)
    extra = model.observation_space.shape[0] - observations.shape[-1]
    observations = np.concatenate([observations, np.zeros((4, 8, extra), np.float32)], axis=-1)
    difference = float(np.abs(act(model, observations) - act(loaded, observations)).max())
    return difference, time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if th.cuda.is_available() else "cpu")
    parser.add_argument("--preset", default="quickstart")
    parser.add_argument("--methods", default=None, help="comma-separated registry methods (default: all)")
    parser.add_argument("--precisions", default="float32,bfloat16", help="comma-separated: float32, bfloat16")
    parser.add_argument("--encoder-steps", type=int, default=20)
    parser.add_argument("--steps", type=int, default=20)
    args = parser.parse_args()
    precisions = parse_names(parser, args.precisions, {"float32": None, "bfloat16": None})
    known = dict.fromkeys(load_methods())
    methods = parse_names(parser, args.methods, known) if args.methods else list(known)
    settings = resolve_settings(env_id="DoraCheetahGravity-v0", preset=args.preset, methods=methods)
    device = th.device(args.device)
    sync = th.cuda.synchronize if device.type == "cuda" else (lambda: None)
    name = th.cuda.get_device_name(device) if device.type == "cuda" else device.type
    print(f"torch {th.__version__}, device {device} ({name}), preset {args.preset}")
    data = synthetic_dataset(n_tasks=4, n=2000, episode_len=250)

    failed = 0
    print(f"{'method':<16} {'precision':<9} {'seconds':>8} {'max |action difference|':>24}  result")
    with tempfile.TemporaryDirectory() as tmp:
        for method in methods:
            base = method_settings(settings, method)
            base.pop("n_timesteps", None)
            algorithm = method_algorithm(settings, method)
            if algorithm is DORA:
                base = merge(base, {"encoder_steps": args.encoder_steps})
                if base.get("learner") == "combo":
                    base = merge(base, {"learner_kwargs": {"dynamics_max_epochs": 1}})
                if base["policy_kwargs"].get("context_encoder_class") == "CorroEncoder":
                    base = merge(base, {"policy_kwargs": {"context_encoder_kwargs": {"cvae_epochs": 1}}})
            for precision in precisions:
                kwargs = merge(base, {"device": str(device), "precision": precision, "verbose": 0})
                try:
                    difference, seconds = check(algorithm, kwargs, data, args.steps, Path(tmp), sync)
                except Exception as error:  # a report of every method, whatever fails
                    failed += 1
                    where = traceback.extract_tb(error.__traceback__)[-1]
                    print(f"{method:<16} {precision:<9} {'':>8} {'':>24}  FAILED {type(error).__name__}: {error}")
                    print(f"{'':<16} at {where.filename}:{where.lineno}")
                    continue
                result = "ok" if difference <= TOLERANCE else f"FAILED: above {TOLERANCE:g}"
                failed += difference > TOLERANCE
                print(f"{method:<16} {precision:<9} {seconds:>8.1f} {difference:>24.2e}  {result}")
    print(f"\n{failed} failed" if failed else "\nall ok")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
