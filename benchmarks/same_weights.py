"""Does a change keep every method's training exactly as it was? Train each method on a fixed seed with two
checkouts, then compare every tensor of every saved model with ``torch.equal``.

    # with the checkout before the change (a `git worktree` of it) first on the path, then with this one:
    PYTHONPATH=/path/to/old-checkout python benchmarks/same_weights.py train --out /tmp/before
    python benchmarks/same_weights.py train --out /tmp/after
    python benchmarks/same_weights.py compare /tmp/before /tmp/after

``train`` runs ``sb3-dora run`` (collection included) on a preset of its own: Pendulum-gravity, two tasks of 300
SAC transitions, every method of the registry that this file's config names (DORA, its no-debias ablation, ESCP,
FOCAL, CORRO, cql, oracle, DORA with EDAC and with COMBO, Prompt-DT), one seed, a few dozen steps each: a
minute or two on a laptop CPU. ``compare`` prints one row per model and exits with 1 if any tensor differs; it
also compares the collected data's checksums.

``train --config FILE`` trains on a config of your own instead of this file's ``CONFIG``: one in the form the
older checkout reads, when a change moved an argument (the checkout before CQL's hyperparameters moved into
``learner_kwargs`` reads ``cql_n_actions: 2`` among the preset's ``dora`` entries, which today's code still takes).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import zipfile
from io import BytesIO
from pathlib import Path

import torch as th

CONFIG = """
DoraPendulumGravity-v0:
  n_timesteps: 1000
  policy: 'MlpPolicy'
  dataset: data/none
  beta: 1.0
  encoder_steps: 1000
methods:
  dora: {}
  dora-nodebias:
    beta: 0.0
  escp:
    policy_kwargs:
      context_encoder_class: EscpEncoder
  focal:
    latent_dim: 4
    policy_kwargs:
      context_encoder_class: FocalEncoder
  corro:
    latent_dim: 4
    policy_kwargs:
      context_encoder_class: CorroEncoder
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
  same-weights:
    env: DoraPendulumGravity-v0
    seeds: [0]
    methods:
      dora: {}
      dora-nodebias: {}
      escp: {}
      focal: {}
      corro:
        policy_kwargs:
          context_encoder_kwargs:
            cvae_epochs: 2
      cql: {}
      oracle: {}
      dora-edac: {}
      dora-combo: {}
      promptdt: {}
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
      n_timesteps: 30
      encoder_steps: 40
      encoder_batch_size: 32
      batch_size: 32
      learner_kwargs:
        cql_n_actions: 2
      device: cpu
      policy_kwargs:
        net_arch: [16]
    evaluate:
      protocols: [iid]
      n_episodes: 1
      max_episode_steps: 5
"""


def train(out: Path, config_text: str = CONFIG) -> None:
    out.mkdir(parents=True, exist_ok=True)
    config = out / "same_weights.yml"
    config.write_text(config_text)
    command = [sys.executable, "-m", "sb3_dora.cli", "run", "--out", str(out / "run"), "--preset", "same-weights"]
    command += ["--config", str(config), "--n-jobs", "1", "--no-progress"]
    subprocess.run(command, check=True, env={**os.environ, "PYTHONHASHSEED": "0"})


def _tensors(model: Path) -> dict[str, th.Tensor]:
    with zipfile.ZipFile(model) as archive:
        tensors = {}
        for name in archive.namelist():
            if name.endswith(".pth"):
                state = th.load(BytesIO(archive.read(name)), map_location="cpu", weights_only=True)
                tensors |= {f"{name}:{key}": value for key, value in state.items() if isinstance(value, th.Tensor)}
        return tensors


def _data_checksums(run: Path) -> dict[str, str]:
    return {meta.parent.name: json.loads(meta.read_text())["checksum"] for meta in sorted(run.glob("data/*/meta.json"))}


def compare(before: Path, after: Path) -> int:
    different = 0
    if _data_checksums(before / "run") != _data_checksums(after / "run"):
        print("the collected data differ")
        different += 1
    models = sorted((before / "run" / "models").glob("*/seed_*.zip"))
    print("| model | tensors | equal |\n|---|---|---|")
    for model in models:
        other = after / "run" / model.relative_to(before / "run")
        old, new = _tensors(model), _tensors(other) if other.is_file() else {}
        same = old.keys() == new.keys() and all(th.equal(old[key], new[key]) for key in old)
        different += not same
        print(f"| {model.parent.name}/{model.name} | {len(old)} | {'yes' if same else 'NO'} |")
    print(f"{len(models)} models, {different} different")
    return 1 if different or not models else 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    training = commands.add_parser("train")
    training.add_argument("--out", type=Path, required=True)
    training.add_argument("--config", type=Path, default=None, help="a config of your own (default: CONFIG)")
    both = commands.add_parser("compare")
    both.add_argument("before", type=Path)
    both.add_argument("after", type=Path)
    args = parser.parse_args()
    if args.command == "train":
        train(args.out, CONFIG if args.config is None else args.config.read_text())
        return 0
    return compare(args.before, args.after)


if __name__ == "__main__":
    sys.exit(main())
