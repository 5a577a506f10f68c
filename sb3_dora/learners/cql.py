"""Contextual CQL, DORA's offline learner: OfflineRL-Kit's CQL(H) on ``[s, z]``, read top to bottom.

Where it differs from OfflineRL-Kit:

- the CQL penalty's logsumexp runs over all ``3 * cql_n_actions`` sampled actions of each state (random, current
  policy at ``s``, current policy at ``s'``); OfflineRL-Kit's, as the DORA authors ran it, covers 3 values
  (``DORA(authors_cql_logsumexp=True)`` reproduces it);
- the twin critics are one fused network (a batched matmul per layer) and the ``cql_n_actions`` policy samples
  share one actor forward pass per state: the same maths, fewer passes;
- the critics' parameters are frozen during the actor's backward pass (OfflineRL-Kit computes and discards
  those gradients);
- the updated actor's no-grad passes (the penalty's samples at ``s`` and ``s'``, the backup's ``a'``) are one
  forward pass over ``s`` and ``s'`` together, each sample drawn independently as in OfflineRL-Kit's three
  calls.

The hyperparameters are DORA's own arguments (``cql_weight``, ``cql_temperature``, ``cql_n_actions``, ``gamma``,
``tau``), as before the learners were separate; COMBO's conservative term reuses :func:`cql_penalty`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, ClassVar

import torch as th

from sb3_dora.learners.base import Batch, OfflineLearner, actor_and_entropy_step, critic_step

if TYPE_CHECKING:
    from sb3_dora.dora.dora import DORA


def soft_maximum(model: DORA, q_sampled: th.Tensor, sampled_log_density: th.Tensor, n_act: int) -> th.Tensor:
    """CQL(H)'s soft maximum of Q over the sampled actions: ``T * logsumexp_a (Q(s, a) - log density(a)) / T``.

    :param q_sampled: ``(n_critics, 3n, B)``: Q of the ``3n`` sampled actions (random, pi(s), pi(s'))
    :param sampled_log_density: ``(3n, B)``: each sampled action's log-density (importance weight)
    :param n_act: ``n``, actions sampled per kind
    :return: ``(n_critics, B)``
    """
    weighted = (q_sampled - sampled_log_density) / model.cql_temperature
    if model.authors_cql_logsumexp:  # the authors' variant: over the 3 kinds only, then the mean over samples
        return model.cql_temperature * th.logsumexp(weighted.view(q_sampled.shape[0], 3, n_act, -1), dim=1).mean(dim=1)
    return model.cql_temperature * th.logsumexp(weighted, dim=1)


def cql_penalty(
    model: DORA, q_all: th.Tensor, sampled_log_density: th.Tensor, n_act: int
) -> tuple[th.Tensor, th.Tensor]:
    """CQL(H)'s conservative term: the soft maximum of Q at each state minus Q of its data action.

    :param q_all: ``(n_critics, 1 + 3n, B)``: Q of the data action, then of the ``3n`` sampled actions
    :param sampled_log_density: ``(3n, B)``: each sampled action's log-density (importance weight)
    :param n_act: ``n``, actions sampled per kind
    :return: the penalty per critic ``(n_critics,)`` and Q of the data actions ``(n_critics, B)``
    """
    q_data = q_all[:, 0]
    return (soft_maximum(model, q_all[:, 1:], sampled_log_density, n_act) - q_data).mean(dim=-1), q_data


def sampled_actions(model: DORA, batch: Batch, n_act: int) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """The actions of the CQL penalty, each with its log-density for importance weighting: uniform on
    ``[-1, 1]^|A|``, and ``n_act`` samples of the (updated) policy at ``s`` and at ``s'``; and one more sample at
    ``s'``, the backup's ``a'`` (:func:`deterministic_target`).

    The actor runs once over ``s`` and ``s'`` together; each draws its own independent samples from its Gaussian.

    :return: actions ``(3n, B, |A|)``, their log-densities ``(3n, B)`` and ``a'`` ``(B, |A|)`` (no gradient)
    """
    policy, n, act_dim = model.policy, len(batch), batch.actions.shape[-1]
    with th.no_grad(), model._autocast():
        random_actions = th.rand(n_act, n, act_dim, device=model.device) * 2 - 1
        random_log_density = th.full((n_act, n), act_dim * math.log(0.5), device=model.device)
        mean, std = policy.actor.distribution(th.cat([batch.actor_in, batch.next_actor_in]))
        current_actions, current_log_prob = policy.actor.sample_from(mean[:n], std[:n], n_act)
        next_state_actions, next_state_log_prob = policy.actor.sample_from(mean[n:], std[n:], n_act + 1)
    return (
        th.cat([random_actions, current_actions, next_state_actions[1:]]),
        th.cat([random_log_density, current_log_prob, next_state_log_prob[1:]]),
        next_state_actions[0],
    )


def deterministic_target(model: DORA, critic_target: Any, batch: Batch, next_actions: th.Tensor) -> th.Tensor:
    """The deterministic backup ``y = r + gamma (1 - d) min_k Q'_k(s', z', a')``, no entropy term (no gradient).

    :param next_actions: ``a' ~ pi(.|s', z')`` (:func:`sampled_actions`)
    """
    with th.no_grad(), model._autocast():
        next_q = critic_target(th.cat([batch.next_critic_in, next_actions], dim=-1)).min(dim=0).values
        return batch.rewards + model.gamma * batch.not_done * next_q


def data_and_sampled_q(model: DORA, critic: Any, batch: Batch, sampled: th.Tensor) -> th.Tensor:
    """Q of the data action and of the ``3n`` sampled actions (:func:`sampled_actions`), all at ``(s, z)``, in one
    fused pass of the critics.

    :param sampled: the sampled actions ``(3n, B, |A|)``
    :return: ``q_all`` ``(n_critics, 1 + 3n, B)`` (the data action first)
    """
    all_actions = th.cat([batch.actions.unsqueeze(0), sampled])  # (1 + 3n, B, |A|)
    ctx = batch.critic_in.unsqueeze(0).expand(all_actions.shape[0], -1, -1)
    with model._autocast():
        q_all = critic(th.cat([ctx, all_actions], dim=-1).reshape(-1, ctx.shape[-1] + all_actions.shape[-1]))
    return q_all.view(model.policy.n_critics, all_actions.shape[0], len(batch))


class CQL(OfflineLearner):
    """Contextual CQL(H) with SAC's actor and a deterministic backup (no entropy term in the target)."""

    name: ClassVar[str] = "cql"

    def update(self, model: DORA, batch: Batch) -> dict[str, th.Tensor]:
        n_act = model.cql_n_actions
        critic, critic_target = model._critics()
        logs = actor_and_entropy_step(model, batch, critic)
        sampled, sampled_log_density, next_actions = sampled_actions(model, batch, n_act)
        target_q = deterministic_target(model, critic_target, batch, next_actions)
        q_all = data_and_sampled_q(model, critic, batch, sampled)
        penalty, q_data = cql_penalty(model, q_all, sampled_log_density, n_act)
        td_loss = (q_data - target_q).square().mean(dim=-1).sum()
        critic_loss = td_loss + model.cql_weight * penalty.sum()
        critic_step(model, critic_loss)

        return {
            "actor_loss": logs["actor_loss"],
            "critic_loss": critic_loss.detach(),
            "td_loss": td_loss.detach(),
            "cql_penalty": penalty.detach().mean(),
            "ent_coef": logs["ent_coef"],
            "ent_coef_loss": logs["ent_coef_loss"],
            "q_data": q_data.detach().mean(),
        }
