"""Contextual CQL, DORA's offline learner: OfflineRL-Kit's CQL(H) on ``[s, z]``, read top to bottom.

Where it differs from OfflineRL-Kit:

- the CQL penalty's logsumexp runs over all ``3 * cql_n_actions`` sampled actions of each state (random, current
  policy at ``s``, current policy at ``s'``); OfflineRL-Kit's, as the DORA authors ran it, covers 3 values
  (``learner_kwargs=dict(authors_cql_logsumexp=True)`` reproduces it);
- the twin critics are one fused network (a batched matmul per layer) and the ``cql_n_actions`` policy samples
  share one actor forward pass per state: the same maths, fewer passes;
- the critics' parameters are frozen during the actor's backward pass (OfflineRL-Kit computes and discards
  those gradients);
- the updated actor's no-grad passes (the penalty's samples at ``s`` and ``s'``, the backup's ``a'``) are one
  forward pass over ``s`` and ``s'`` together, each sample drawn independently as in OfflineRL-Kit's three
  calls.

The hyperparameters are the learner's own (``DORA(learner_kwargs=dict(cql_weight=..., cql_temperature=...,
cql_n_actions=..., authors_cql_logsumexp=...))``; DORA took them as its own arguments before, and still translates
them: :func:`sb3_dora.learners.upgrade_learner_arguments`), ``gamma`` and ``tau`` the host's; COMBO's
conservative term takes the same four and reuses :func:`soft_maximum`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np
import torch as th

from sb3_dora.config import check_number
from sb3_dora.learners.base import Batch, LearnerHost, OfflineLearner, actor_and_entropy_step, critic_step

#: The hyperparameters of the CQL(H) conservative term, which CQL and COMBO take in their ``learner_kwargs``
#: (before, DORA's own arguments of these names), with their defaults (OfflineRL-Kit's CQL).
CQL_DEFAULTS: dict[str, Any] = {
    "cql_weight": 5.0,
    "cql_temperature": 1.0,
    "cql_n_actions": 10,
    "authors_cql_logsumexp": False,
}


def check_cql_arguments(
    cql_weight: float, cql_temperature: float, cql_n_actions: int, authors_cql_logsumexp: bool
) -> tuple[float, float, int, bool]:
    """Refuse a hyperparameter of the conservative term outside its range, before anything is built.

    :return: the four, as float, float, int and bool
    :raises ValueError: naming the argument, its value and the range it must lie in
    """

    def number(name: str, value: Any, low: float, closed: bool, integer: bool) -> None:
        check_number(f"learner_kwargs {name}={value!r}", name, value, low, closed, integer=integer)

    number("cql_weight", cql_weight, 0, True, False)
    number("cql_temperature", cql_temperature, 0, False, False)
    number("cql_n_actions", cql_n_actions, 1, True, True)
    if not isinstance(authors_cql_logsumexp, (bool, np.bool_)):
        raise ValueError(f"learner_kwargs authors_cql_logsumexp={authors_cql_logsumexp!r}: give true or false.")
    return float(cql_weight), float(cql_temperature), int(cql_n_actions), bool(authors_cql_logsumexp)


def soft_maximum(
    q_sampled: th.Tensor,
    sampled_log_density: th.Tensor,
    n_act: int,
    temperature: float = 1.0,
    authors_logsumexp: bool = False,
) -> th.Tensor:
    """CQL(H)'s soft maximum of Q over the sampled actions: ``T * logsumexp_a (Q(s, a) - log density(a)) / T``.

    :param q_sampled: ``(n_critics, 3n, B)``: Q of the ``3n`` sampled actions (random, pi(s), pi(s'))
    :param sampled_log_density: ``(3n, B)``: each sampled action's log-density (importance weight)
    :param n_act: ``n``, actions sampled per kind
    :param temperature: ``T`` (``cql_temperature``)
    :param authors_logsumexp: the authors' variant (``authors_cql_logsumexp``): the logsumexp over the 3 kinds
        for each sample index, then the mean over the samples
    :return: ``(n_critics, B)``
    """
    weighted = (q_sampled - sampled_log_density) / temperature
    if authors_logsumexp:
        return temperature * th.logsumexp(weighted.view(q_sampled.shape[0], 3, n_act, -1), dim=1).mean(dim=1)
    return temperature * th.logsumexp(weighted, dim=1)


def cql_penalty(
    q_all: th.Tensor,
    sampled_log_density: th.Tensor,
    n_act: int,
    temperature: float = 1.0,
    authors_logsumexp: bool = False,
) -> tuple[th.Tensor, th.Tensor]:
    """CQL(H)'s conservative term: the soft maximum of Q at each state minus Q of its data action.

    :param q_all: ``(n_critics, 1 + 3n, B)``: Q of the data action, then of the ``3n`` sampled actions
    :param sampled_log_density: ``(3n, B)``: each sampled action's log-density (importance weight)
    :param n_act: ``n``, actions sampled per kind
    :param temperature: ``T`` of the soft maximum (:func:`soft_maximum`)
    :param authors_logsumexp: the authors' soft maximum (:func:`soft_maximum`)
    :return: the penalty per critic ``(n_critics,)`` and Q of the data actions ``(n_critics, B)``
    """
    q_data = q_all[:, 0]
    soft_max = soft_maximum(q_all[:, 1:], sampled_log_density, n_act, temperature, authors_logsumexp)
    return (soft_max - q_data).mean(dim=-1), q_data


def sampled_actions(host: LearnerHost, batch: Batch, n_act: int) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """The actions of the CQL penalty, each with its log-density for importance weighting: uniform on
    ``[-1, 1]^|A|``, and ``n_act`` samples of the (updated) policy at ``s`` and at ``s'``; and one more sample at
    ``s'``, the backup's ``a'`` (:func:`deterministic_target`).

    The actor runs once over ``s`` and ``s'`` together; each draws its own independent samples from its Gaussian.

    :return: actions ``(3n, B, |A|)``, their log-densities ``(3n, B)`` and ``a'`` ``(B, |A|)`` (no gradient)
    """
    policy, n, act_dim = host.policy, len(batch), batch.actions.shape[-1]
    with th.no_grad(), host.autocast():
        random_actions = th.rand(n_act, n, act_dim, device=host.device) * 2 - 1
        random_log_density = th.full((n_act, n), act_dim * math.log(0.5), device=host.device)
        mean, std = policy.actor.distribution(th.cat([batch.actor_in, batch.next_actor_in]))
        current_actions, current_log_prob = policy.actor.sample_from(mean[:n], std[:n], n_act)
        next_state_actions, next_state_log_prob = policy.actor.sample_from(mean[n:], std[n:], n_act + 1)
    return (
        th.cat([random_actions, current_actions, next_state_actions[1:]]),
        th.cat([random_log_density, current_log_prob, next_state_log_prob[1:]]),
        next_state_actions[0],
    )


def deterministic_target(
    host: LearnerHost, critic_target: Callable[[th.Tensor], th.Tensor], batch: Batch, next_actions: th.Tensor
) -> th.Tensor:
    """The deterministic backup ``y = r + gamma (1 - d) min_k Q'_k(s', z', a')``, no entropy term (no gradient).

    :param next_actions: ``a' ~ pi(.|s', z')`` (:func:`sampled_actions`)
    """
    with th.no_grad(), host.autocast():
        next_q = critic_target(th.cat([batch.next_critic_in, next_actions], dim=-1)).min(dim=0).values
        return batch.rewards + host.gamma * batch.not_done * next_q


def data_and_sampled_q(
    host: LearnerHost, critic: Callable[[th.Tensor], th.Tensor], batch: Batch, sampled: th.Tensor
) -> th.Tensor:
    """Q of the data action and of the ``3n`` sampled actions (:func:`sampled_actions`), all at ``(s, z)``, in one
    fused pass of the critics.

    :param sampled: the sampled actions ``(3n, B, |A|)``
    :return: ``q_all`` ``(n_critics, 1 + 3n, B)`` (the data action first)
    """
    all_actions = th.cat([batch.actions.unsqueeze(0), sampled])  # (1 + 3n, B, |A|)
    ctx = batch.critic_in.unsqueeze(0).expand(all_actions.shape[0], -1, -1)
    with host.autocast():
        q_all = critic(th.cat([ctx, all_actions], dim=-1).reshape(-1, ctx.shape[-1] + all_actions.shape[-1]))
    return q_all.view(host.policy.n_critics, all_actions.shape[0], len(batch))


class CQL(OfflineLearner):
    """Contextual CQL(H) with SAC's actor and a deterministic backup (no entropy term in the target).

    :param cql_weight: weight of the CQL penalty (5.0)
    :param cql_temperature: temperature ``T`` of its logsumexp (1.0)
    :param cql_n_actions: actions sampled per state and per kind (random, pi(s), pi(s')) (10)
    :param authors_cql_logsumexp: the authors' code variant (off by default), inherited from a bug of
        OfflineRL-Kit as they ran it: the logsumexp runs over the 3 kinds of sampled action for each sample index,
        then averages, instead of over all ``3 * cql_n_actions`` actions
    """

    name: ClassVar[str] = "cql"

    def __init__(
        self,
        cql_weight: float = CQL_DEFAULTS["cql_weight"],
        cql_temperature: float = CQL_DEFAULTS["cql_temperature"],
        cql_n_actions: int = CQL_DEFAULTS["cql_n_actions"],
        authors_cql_logsumexp: bool = CQL_DEFAULTS["authors_cql_logsumexp"],
    ) -> None:
        self.cql_weight, self.cql_temperature, self.cql_n_actions, self.authors_cql_logsumexp = check_cql_arguments(
            cql_weight, cql_temperature, cql_n_actions, authors_cql_logsumexp
        )

    def update(self, host: LearnerHost, batch: Batch) -> dict[str, th.Tensor]:
        n_act = self.cql_n_actions
        critic, critic_target = host.critics()
        logs = actor_and_entropy_step(host, batch, critic)
        sampled, sampled_log_density, next_actions = sampled_actions(host, batch, n_act)
        target_q = deterministic_target(host, critic_target, batch, next_actions)
        q_all = data_and_sampled_q(host, critic, batch, sampled)
        penalty, q_data = cql_penalty(
            q_all, sampled_log_density, n_act, self.cql_temperature, self.authors_cql_logsumexp
        )
        td_loss = (q_data - target_q).square().mean(dim=-1).sum()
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
        }
