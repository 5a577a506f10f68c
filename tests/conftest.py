"""Shared fixtures: tiny datasets made by the tests themselves."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from sb3_dora.data.storage import TaskDataset, build_meta

#: A SAC config small enough to collect a few hundred transitions in seconds.
TINY_SAC_YAML = """
DoraPendulumGravity-v0:
  n_timesteps: 300
  policy: 'MlpPolicy'
  learning_starts: 100
  batch_size: 32
  buffer_size: 1000
  policy_kwargs:
    net_arch: [32, 32]
"""

OBS_SPACE = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
ACT_SPACE = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)


def synthetic_arrays(episode_lengths: list[int], finished: list[bool], base: float = 0.0) -> dict[str, np.ndarray]:
    """Transitions whose values name their position: s_t = (base + t, base + 100 + t), a_t = -(base + t + 1).

    Within an episode s'_t = s_{t+1}; an episode's last next state is s_t + 0.5.
    """
    n = sum(episode_lengths)
    t = np.arange(n, dtype=np.float64) + base
    ends = np.cumsum(episode_lengths) - 1
    terminated = np.zeros(n, dtype=bool)
    terminated[[e for e, f in zip(ends, finished, strict=True) if f]] = True
    next_t = t + 1
    next_t[ends] = t[ends] + 0.5
    return {
        "observations": np.stack([t, t + 100], axis=1),
        "actions": (-(t + 1))[:, None].astype(np.float32),
        "rewards": np.ones(n, dtype=np.float32),
        "next_observations": np.stack([next_t, next_t + 100], axis=1),
        "terminated": terminated,
        "truncated": np.zeros(n, dtype=bool),
    }


def synthetic_task(
    index: int,
    episode_lengths: list[int],
    finished: list[bool],
    env_id: str = "DoraPendulumGravity-v0",
    base: float = 0.0,
) -> TaskDataset:
    """A task dataset built in memory from :func:`synthetic_arrays`."""
    arrays = synthetic_arrays(episode_lengths, finished, base)
    task = {
        "index": index,
        "split": "train",
        "log_scale": 0.1 * index,
        "multiplier": 1.5 ** (0.1 * index),
        "parameter": "gravity",
    }
    meta = build_meta(
        arrays,
        env_id,
        {"split": "train", "task": index},
        task,
        OBS_SPACE,
        ACT_SPACE,
        {"algorithm": "synthetic", "seed": 0, "n_transitions": len(arrays["rewards"])},
    )
    return TaskDataset(arrays=arrays, meta=meta)


@pytest.fixture(scope="session")
def tiny_sac_config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("config") / "sac.yml"
    path.write_text(TINY_SAC_YAML)
    return path


#: Collection checkpoints often enough for a task of 300 SAC steps: at steps 40, 80, ..., 280.
CHECKPOINT_EVERY_40 = {"every_steps": 40, "every_minutes": None}


@contextmanager
def acting_at_env_step(
    monkeypatch: pytest.MonkeyPatch, step: int, act: Callable[[], None], recorder: type | None = None
) -> Iterator[list[int]]:
    """Within the block, the collection's ``step``-th env step calls ``act`` first (a crash, a signal).

    :param recorder: the recorder class whose steps count, default the per-task design's
    :return: the list of the env steps taken so far, one entry each
    """
    from sb3_dora.data.collect import TransitionRecorder

    recorder = recorder or TransitionRecorder
    original, calls = recorder.step, []

    def acting(self, action):
        calls.append(1)
        if len(calls) == step:
            act()
        return original(self, action)

    monkeypatch.setattr(recorder, "step", acting)
    try:
        yield calls
    finally:
        monkeypatch.setattr(recorder, "step", original)


def collect_until_a_step_fails(out: Path, config: Path, step: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Collect Pendulum-gravity's task 0 with a checkpoint every 40 SAC steps until its ``step``-th env step crashes
    it."""
    from sb3_dora.data.collect import collect

    def crash() -> None:
        raise RuntimeError("simulated crash")

    with acting_at_env_step(monkeypatch, step, crash), pytest.raises(RuntimeError, match="simulated crash"):
        collect(
            "DoraPendulumGravity-v0", out, tasks=[0], config=config, progress_bar=False, checkpoint=CHECKPOINT_EVERY_40
        )


@pytest.fixture(scope="session")
def collected(tmp_path_factory: pytest.TempPathFactory, tiny_sac_config: Path) -> Path:
    """Two Pendulum-gravity tasks of 300 SAC transitions each, in Minari storage."""
    from sb3_dora.data.collect import collect

    out = tmp_path_factory.mktemp("collected")
    collect("DoraPendulumGravity-v0", out, tasks=[0, 1], config=tiny_sac_config, progress_bar=False)
    return out


#: Uniformly random behaviour (learning_starts = n_timesteps): the fastest data that still shows the dynamics.
RANDOM_SAC_YAML = """
DoraPendulumGravity-v0:
  n_timesteps: 1000
  policy: 'MlpPolicy'
  learning_starts: 1000
  policy_kwargs:
    net_arch: [16]
"""


@pytest.fixture(scope="session")
def random_collected(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four Pendulum-gravity training tasks of 1000 random-action transitions each, collected by `collect`."""
    from sb3_dora.data.collect import collect

    config = tmp_path_factory.mktemp("config") / "random.yml"
    config.write_text(RANDOM_SAC_YAML)
    out = tmp_path_factory.mktemp("random_collected")
    collect("DoraPendulumGravity-v0", out, tasks=[0, 1, 2, 3], config=config, storage="npz", progress_bar=False)
    return out


#: A DORA small enough to train in seconds on a CPU.
TINY_DORA = dict(
    encoder_steps=300,
    encoder_batch_size=128,
    encoder_lr=3e-3,
    batch_size=64,
    learner_kwargs=dict(cql_n_actions=4),
    policy_kwargs=dict(net_arch=[32, 32]),
    seed=0,
    device="cpu",
)


def tiny_dora(learner: str, learner_kwargs: dict, **changes) -> dict:
    """:data:`TINY_DORA` with another learner: of its CQL ``learner_kwargs`` those the learner also takes
    (COMBO's CQL penalty samples 4 actions too; EDAC takes none), then ``learner_kwargs``, then ``changes``."""
    from sb3_dora.learners import inherited_learner_kwargs

    inherited = inherited_learner_kwargs(TINY_DORA, learner)
    return {**TINY_DORA, "learner": learner, "learner_kwargs": {**inherited, **learner_kwargs}, **changes}


@pytest.fixture(scope="session")
def trained_dora(random_collected: Path):
    """A DORA trained on :func:`random_collected`: 300 encoder steps, then 50 CQL steps."""
    from sb3_dora import DORA

    return DORA(dataset=random_collected, **TINY_DORA).learn(50)


#: A DORA config of the test's own: the env's entry and a preset small enough for seconds on a CPU.
TINY_DORA_YAML = """
DoraPendulumGravity-v0:
  n_timesteps: 1000
  policy: 'MlpPolicy'
  dataset: data/none
  beta: 1.0
  encoder_steps: 1000
methods:
  dora: {}
  escp:
    policy_kwargs:
      context_encoder_class: EscpEncoder
  focal:
    latent_dim: 4
    policy_kwargs:
      context_encoder_class: FocalEncoder
      context_encoder_kwargs:
        net_arch: [8]
  cql:
    latent_dim: 0
    policy_kwargs:
      context_encoder_class: NoContextEncoder
  oracle:
    latent_dim: 0
    observe_task: true
    policy_kwargs:
      context_encoder_class: NoContextEncoder
  dora-edac:
    learner: edac
    learner_kwargs:
      n_critics: 3
  dora-combo:
    learner: combo
    learner_kwargs:
      rollout_batch_size: 32
      rollout_length: 2
      rollout_freq: 10
      dynamics_hidden: [16]
      dynamics_max_epochs: 2
  promptdt:
    algorithm: promptdt
    context_len: 5
    prompt_len: 3
    batch_size_per_task: 4
    warmup_steps: 5
    policy_kwargs:
      hidden: 16
      n_layers: 1
      inner: 32
      reward_net_arch: [16]
presets:
  tiny:
    env: DoraPendulumGravity-v0
    seeds: [0, 1]
    collect:
      tasks: [0, 9]
      transitions: 300
      sac:
        learning_starts: 100
        batch_size: 32
        buffer_size: 1000
        policy_kwargs:
          net_arch: [16]
    dora:
      n_timesteps: 20
      encoder_steps: 40
      encoder_batch_size: 32
      batch_size: 32
      cql_n_actions: 2
      device: cpu
      policy_kwargs:
        net_arch: [16]
    evaluate:
      protocols: [iid, ns10]
      n_episodes: 1
      max_episode_steps: 25
"""


@pytest.fixture(scope="session")
def tiny_config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("config") / "dora.yml"
    path.write_text(TINY_DORA_YAML)
    return path


@pytest.fixture(scope="module")
def finished_run(tiny_config: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder of the ``tiny`` preset, every stage done (trained, evaluated, reported): one per test module,
    since tests of a module may change it."""
    from sb3_dora import pipeline

    out = tmp_path_factory.mktemp("run")
    pipeline.run(out, preset="tiny", config=tiny_config, n_jobs=1, progress_bar=False)
    return out
