"""COMBO (Yu et al., 2021) as DORA's offline learner (paper Table 7's "DORA(COMBO)"): CQL on batches of real and
model-generated transitions, with OfflineRL-Kit's defaults (``offlinerlkit/policy/model_based/combo.py``,
``run_example/run_combo.py``), read top to bottom in :meth:`COMBO.update`.

- A z-conditioned dynamics ensemble (:class:`~sb3_dora.learners.dynamics.GaussianEnsemble`, 7 members, 5 elites)
  is trained once per model at the start of the offline stage, on every labelled transition ``(s, z, a) ->
  (s' - s, r)``, and saved with the model (a resumed training does not retrain it). With
  ``precision="bfloat16"`` its training loss's forward pass runs in autocast (the output layer and the holdout
  errors in float32); the rollouts run in float32.
- Every ``rollout_freq`` steps, ``rollout_length``-step rollouts of the current policy start from
  ``rollout_batch_size`` real states, each holding its start transition's ``z`` (the task does not change within
  a few steps, and a new ``z`` would need an imagined window), ended by the family's termination function
  (:mod:`sb3_dora.learners.termination`); the model buffer keeps the last ``model_retain_epochs`` rollouts.
- Each step's batch is ``real_ratio`` real transitions and the rest from the model buffer. The critics'
  loss: the Bellman error on the mixed batch (deterministic backup, as the CQL learner) plus ``cql_weight`` times
  the CQL(H) soft maximum over sampled actions at the mixed batch's states ("rho_s = mix") minus the mean Q of
  the real transitions (the same four hyperparameters as the CQL learner's, ``cql_weight``, ``cql_temperature``,
  ``cql_n_actions``, ``authors_cql_logsumexp``, with its defaults). The actor is SAC's on the mixed batch.
- The learner owns its dynamics ensemble (:meth:`COMBO.modules`): the host saves and loads it with its networks
  (as ``dynamics.pth`` in the zip) and shows it as ``model.dynamics``.

Where it differs from the reference: the dynamics take ``z`` (above); the soft maximum covers all
``3 * cql_n_actions`` sampled actions (the reference's, as the CQL learner's, covers 3 values:
``authors_cql_logsumexp=True``); the model buffer is not part of a checkpoint (hundreds of MB at the
reference's sizes): a resumed training refills it with a rollout at its first step, so COMBO's resume is exact
up to those rollouts, not bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import numpy as np
import torch as th
from torch import nn

from sb3_dora.learners.base import Batch, LearnerHost, OfflineLearner, actor_and_entropy_step, critic_step
from sb3_dora.learners.cql import (
    CQL_DEFAULTS,
    check_cql_arguments,
    data_and_sampled_q,
    deterministic_target,
    sampled_actions,
    soft_maximum,
)
from sb3_dora.learners.dynamics import GaussianEnsemble
from sb3_dora.learners.termination import termination_fn
from sb3_dora.offline import upload


class COMBO(OfflineLearner):
    """CQL on real and z-conditioned model rollouts.

    :param real_ratio: share of real transitions in each batch (reference: 0.5)
    :param rollout_freq: gradient steps between two rounds of rollouts (1000)
    :param rollout_batch_size: real start states per round (50,000)
    :param rollout_length: steps per rollout (5; the reference uses 1 for Walker2d)
    :param model_retain_epochs: rounds of rollouts the model buffer keeps (5)
    :param n_members: dynamics ensemble members (7)
    :param n_elites: members sampled from (5)
    :param dynamics_hidden: hidden layer sizes of each member (4 x 200)
    :param dynamics_weight_decays: L2 weight of each dynamics layer (None: the reference's 2.5e-5, 5e-5, 7.5e-5,
        7.5e-5, 1e-4 for 4 hidden layers, else evenly spaced from 2.5e-5 to 1e-4)
    :param dynamics_lr: Adam learning rate of the dynamics (1e-3)
    :param dynamics_batch_size: transitions per dynamics step (256)
    :param dynamics_max_epochs: an upper bound of the dynamics' epochs (None: until early stopping, as the
        reference)
    :param cql_weight: weight of the conservative term (the CQL learner's default, 5.0)
    :param cql_temperature: temperature of its soft maximum (1.0)
    :param cql_n_actions: actions sampled per state and per kind (random, pi(s), pi(s')) (10)
    :param authors_cql_logsumexp: the authors' soft maximum (:class:`~sb3_dora.learners.CQL`'s), off by default
    """

    name: ClassVar[str] = "combo"

    def __init__(
        self,
        real_ratio: float = 0.5,
        rollout_freq: int = 1000,
        rollout_batch_size: int = 50_000,
        rollout_length: int = 5,
        model_retain_epochs: int = 5,
        n_members: int = 7,
        n_elites: int = 5,
        dynamics_hidden: Sequence[int] = (200, 200, 200, 200),
        dynamics_weight_decays: Sequence[float] | None = None,
        dynamics_lr: float = 1e-3,
        dynamics_batch_size: int = 256,
        dynamics_max_epochs: int | None = None,
        cql_weight: float = CQL_DEFAULTS["cql_weight"],
        cql_temperature: float = CQL_DEFAULTS["cql_temperature"],
        cql_n_actions: int = CQL_DEFAULTS["cql_n_actions"],
        authors_cql_logsumexp: bool = CQL_DEFAULTS["authors_cql_logsumexp"],
    ) -> None:
        if not 0.0 < real_ratio <= 1.0:
            raise ValueError(f"real_ratio must be in (0, 1], got {real_ratio}.")
        for name, value in (("rollout_freq", rollout_freq), ("rollout_batch_size", rollout_batch_size)):
            if int(value) < 1:
                raise ValueError(f"{name} must be at least 1, got {value}.")
        self.real_ratio = float(real_ratio)
        self.rollout_freq = int(rollout_freq)
        self.rollout_batch_size = int(rollout_batch_size)
        self.rollout_length = int(rollout_length)
        self.model_retain_epochs = int(model_retain_epochs)
        self.n_members, self.n_elites = int(n_members), int(n_elites)
        self.dynamics_hidden = [int(h) for h in dynamics_hidden]
        if dynamics_weight_decays is None:
            n_layers = len(self.dynamics_hidden) + 1
            reference = [2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4]
            dynamics_weight_decays = reference if n_layers == 5 else np.linspace(2.5e-5, 1e-4, n_layers).tolist()
        self.dynamics_weight_decays = [float(w) for w in dynamics_weight_decays]
        self.dynamics_lr = float(dynamics_lr)
        self.dynamics_batch_size = int(dynamics_batch_size)
        self.dynamics_max_epochs = dynamics_max_epochs
        self.cql_weight, self.cql_temperature, self.cql_n_actions, self.authors_cql_logsumexp = check_cql_arguments(
            cql_weight, cql_temperature, cql_n_actions, authors_cql_logsumexp
        )
        self.dynamics: GaussianEnsemble | None = None  # built by init_networks, for the host's networks' sizes
        self._buffer: dict[str, th.Tensor] | None = None
        self._buffer_size = self._buffer_next = 0
        self._labels: dict[str, th.Tensor] | None = None

    # ----------------------------------------------------------------------------------------- dynamics

    def modules(self) -> dict[str, nn.Module]:
        return {} if self.dynamics is None else {"dynamics": self.dynamics}

    def init_networks(self, host: LearnerHost) -> None:
        obs_dim, act_dim = host.policy.obs_dim, host.policy.act_dim
        self.dynamics = GaussianEnsemble(
            obs_dim + host.latent_dim + act_dim,
            obs_dim + 1,
            self.n_members,
            self.n_elites,
            self.dynamics_hidden,
            self.dynamics_weight_decays,
        ).to(host.device)

    def _built(self) -> GaussianEnsemble:
        if self.dynamics is None:
            raise RuntimeError("COMBO's dynamics are built by init_networks(host), which its host calls first.")
        return self.dynamics

    def setup(
        self, host: LearnerHost, labels: dict[str, th.Tensor], *, after_step: Callable[[str], None] | None = None
    ) -> bool:
        dynamics = self._built()
        self._termination = termination_fn(host.dataset.env_id)
        self._labels = labels  # the rollouts' start states
        if bool(dynamics.trained):
            return False
        resume = host.pop_learner_setup_state()  # a checkpoint's fit, if any
        obs = labels["observations"].float()
        inputs = th.cat([obs, labels["z"], labels["actions"]], dim=-1)
        targets = th.cat([labels["next_observations"].float() - obs, labels["rewards"].float()[:, None]], dim=-1)
        result = dynamics.fit(
            inputs,
            targets,
            host.rng,
            batch_size=self.dynamics_batch_size,
            lr=self.dynamics_lr,
            max_epochs=self.dynamics_max_epochs,
            autocast=host.autocast,
            resume=resume,
            after_step=after_step,
        )
        host.logger.record("dynamics/epochs", result["epochs"])
        host.logger.record("dynamics/holdout_mse", result["holdout_mse"])
        return True

    def setup_state(self) -> dict[str, Any] | None:
        return None if self.dynamics is None else self.dynamics.fit_progress()

    # ----------------------------------------------------------------------------------------- rollouts

    def _add(self, rows: dict[str, th.Tensor]) -> None:
        """Append transitions to the model buffer, the oldest overwritten once it is full."""
        n = len(rows["actions"])
        capacity = self.rollout_batch_size * self.rollout_length * self.model_retain_epochs
        if self._buffer is None:
            self._buffer = {
                k: th.empty((capacity, *v.shape[1:]), dtype=v.dtype, device=v.device) for k, v in rows.items()
            }
        positions = (self._buffer_next + th.arange(n, device=rows["actions"].device)) % capacity
        for key, value in rows.items():
            self._buffer[key][positions] = value
        self._buffer_next = (self._buffer_next + n) % capacity
        self._buffer_size = min(self._buffer_size + n, capacity)

    @th.no_grad()
    def rollout(self, host: LearnerHost, labels: dict[str, th.Tensor]) -> int:
        """One round of model rollouts of the current policy from real states, z held at the start's.

        :return: the transitions added
        """
        dynamics = self._built()
        idx = upload(host.rng.integers(len(host.dataset), size=self.rollout_batch_size), host.device)
        obs, z = labels["observations"][idx].float(), labels["z"][idx]
        critic_z = host.critic_context(labels, idx, "z")
        added = 0
        for _ in range(self.rollout_length):
            actions = host.policy.actor.sample(th.cat([obs, z], dim=-1))[0]
            delta = dynamics.sample(th.cat([obs, z, actions], dim=-1))
            next_obs, rewards = obs + delta[:, :-1], delta[:, -1]
            terminated = self._termination(next_obs)
            rows = dict(observations=obs, z=z, critic_z=critic_z, actions=actions, rewards=rewards)
            self._add({**rows, "next_observations": next_obs, "terminated": terminated.float()})
            added += len(actions)
            alive = ~terminated
            if not bool(alive.any()):
                break
            obs, z, critic_z = next_obs[alive], z[alive], critic_z[alive]
        return added

    def _model_batch(self, host: LearnerHost, n: int) -> Batch:
        idx = upload(host.rng.integers(self._buffer_size, size=n), host.device)
        rows = {key: value[idx] for key, value in self._buffer.items()}
        return Batch(
            actor_in=th.cat([rows["observations"], rows["z"]], dim=-1),
            next_actor_in=th.cat([rows["next_observations"], rows["z"]], dim=-1),
            critic_in=th.cat([rows["observations"], rows["critic_z"]], dim=-1),
            next_critic_in=th.cat([rows["next_observations"], rows["critic_z"]], dim=-1),
            actions=rows["actions"],
            rewards=rows["rewards"],
            not_done=1.0 - rows["terminated"],
        )

    # ------------------------------------------------------------------------------------------- update

    def update(self, host: LearnerHost, batch: Batch) -> dict[str, th.Tensor]:
        """One COMBO step: ``batch`` holds real transitions, of which ``real_ratio * batch_size`` are kept and
        the rest of the batch comes from the model buffer."""
        n_act = self.cql_n_actions
        critic, critic_target = host.critics()
        if self._buffer is None or host.num_timesteps % self.rollout_freq == 0:
            self.rollout(host, self._labels)
        n_real = max(1, round(self.real_ratio * len(batch)))
        real = Batch(**{name: getattr(batch, name)[:n_real] for name in Batch.__dataclass_fields__})
        mixed = Batch.concat(real, self._model_batch(host, len(batch) - n_real)) if n_real < len(batch) else real
        logs = actor_and_entropy_step(host, mixed, critic)

        sampled, sampled_log_density, next_actions = sampled_actions(host, mixed, n_act)
        target_q = deterministic_target(host, critic_target, mixed, next_actions)  # on the mixed batch, as CQL's
        q_all = data_and_sampled_q(host, critic, mixed, sampled)
        q_data = q_all[:, 0]
        td_loss = (q_data - target_q).square().mean(dim=-1).sum()
        # Conservative term: soft maximum at the mixed states, minus Q of the real transitions only.
        soft_max = soft_maximum(
            q_all[:, 1:], sampled_log_density, n_act, self.cql_temperature, self.authors_cql_logsumexp
        )
        penalty = soft_max.mean(dim=-1) - q_data[:, :n_real].mean(dim=-1)
        critic_loss = td_loss + self.cql_weight * penalty.sum()
        critic_step(host, critic_loss)

        return {
            "actor_loss": logs["actor_loss"],
            "critic_loss": critic_loss.detach(),
            "td_loss": td_loss.detach(),
            "cql_penalty": penalty.detach().mean(),
            "ent_coef": logs["ent_coef"],
            "ent_coef_loss": logs["ent_coef_loss"],
            "q_data": q_data.detach().mean(),
            "model_reward": mixed.rewards[n_real:].mean() if n_real < len(mixed) else mixed.rewards.new_zeros(()),
        }
