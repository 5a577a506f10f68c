"""EDAC (An et al., 2021) as DORA's offline learner: SAC-N with the ensemble-gradient diversity penalty, on
``[s, z]`` (paper Table 7's "DORA(EDAC)"), with OfflineRL-Kit's defaults (``offlinerlkit/policy/model_free/
edac.py``, ``run_example/run_edac.py``), read top to bottom in :meth:`EDAC.update`.

- ``N`` critics in the fused ensemble (``n_critics``: 10 for HalfCheetah and Walker2d, 50 for Hopper in the
  reference), the target ``y = r + gamma (1 - d) (min_k Q'_k(s', z', a') - alpha log pi(a'|s', z'))``,
  ``a' ~ pi`` (the reference script's stochastic backup);
- critic loss ``sum_k mean_B (Q_k(s, z, a) - y)^2 + eta / (N - 1) * mean_B sum_{i != j} <g_i, g_j>``, with
  ``g_k = grad_a Q_k(s, z, a) / ||grad_a Q_k||`` at the data's actions (:func:`diversity_penalty`);
- SAC's actor loss and automatic ``alpha`` (target ``-|A|``), ``alpha`` clamped to at most 1 as the Kit does;
- the reference initialisation of the critics: hidden biases 0.1, the last layer's weights and bias
  ``U(-3e-3, 3e-3)``.

Where it differs from the reference: the ``N`` critics are one fused network (one batched matmul per layer), and
the Q-values of the TD loss come from the same forward pass as the diversity penalty's gradients (the reference
runs the ensemble twice on the same input).
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from torch import nn

from sb3_dora.learners.base import Batch, LearnerHost, OfflineLearner, actor_and_entropy_step, critic_step


def diversity_penalty(critic_net: nn.Module, critic_in: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """EDAC's ensemble-gradient diversity term, and the Q-values of the same pass.

    ``mean_B sum_{i != j} <g_i, g_j> / (N - 1)``, ``g_k`` the unit action-gradient of critic ``k`` at ``(s, z, a)``;
    differentiable (second order) so that minimising it spreads the critics' action-gradients apart.

    :param critic_net: the ensemble's layers, input ``(N, B, in)`` -> ``(N, B, 1)``
    :param critic_in: ``[s, z]`` ``(B, obs + latent)``
    :param actions: the data's actions ``(B, |A|)``
    :return: the penalty (0-d) and ``Q_k(s, z, a)`` ``(N, B)`` (float32)
    """
    n_critics = critic_net[-1].weight.shape[0]
    # One copy of the action per critic, so that each critic's gradient is its own.
    tiled_actions = actions.detach().unsqueeze(0).expand(n_critics, -1, -1).clone().requires_grad_(True)
    tiled_in = critic_in.unsqueeze(0).expand(n_critics, -1, -1)
    q = critic_net(th.cat([tiled_in, tiled_actions], dim=-1)).squeeze(-1).float()
    (grads,) = th.autograd.grad(q.sum(), tiled_actions, create_graph=True)  # (N, B, |A|)
    grads = grads.float()
    unit = grads / (grads.norm(dim=-1, keepdim=True) + 1e-10)
    unit = unit.transpose(0, 1)  # (B, N, |A|)
    cosines = unit @ unit.transpose(1, 2)  # (B, N, N)
    off_diagonal = cosines.sum(dim=(1, 2)) - cosines.diagonal(dim1=1, dim2=2).sum(dim=-1)
    return off_diagonal.mean() / (n_critics - 1), q


class EDAC(OfflineLearner):
    """SAC-N with the ensemble-gradient diversity penalty.

    :param n_critics: ``N``, critics in the ensemble (reference: 10 for HalfCheetah and Walker2d, 50 for Hopper)
    :param eta: weight of the diversity penalty (reference: 1.0)
    :param max_ent_coef: upper bound of ``alpha`` (OfflineRL-Kit: 1.0), None for none
    :param deterministic_backup: drop the entropy term from the target (reference script: False)
    """

    name: ClassVar[str] = "edac"

    def __init__(
        self,
        n_critics: int = 10,
        eta: float = 1.0,
        max_ent_coef: float | None = 1.0,
        deterministic_backup: bool = False,
    ) -> None:
        if int(n_critics) < 2:
            raise ValueError(f"EDAC needs at least 2 critics (the diversity penalty compares them), got {n_critics}.")
        self.n_critics = int(n_critics)
        self.eta = float(eta)
        self.max_ent_coef = max_ent_coef
        self.deterministic_backup = bool(deterministic_backup)

    def policy_kwargs(self) -> dict[str, Any]:
        return {"n_critics": self.n_critics}

    def init_networks(self, host: LearnerHost) -> None:
        layers = [m for m in host.policy.critic.net if hasattr(m, "weight")]
        with th.no_grad():
            for layer in layers[:-1]:
                layer.bias.fill_(0.1)
            layers[-1].weight.uniform_(-3e-3, 3e-3)
            layers[-1].bias.uniform_(-3e-3, 3e-3)
        host.policy.critic_target.load_state_dict(host.policy.critic.state_dict())

    def _ent_coef(self, host: LearnerHost) -> th.Tensor:
        ent_coef = host.log_ent_coef.detach().exp()
        return ent_coef if self.max_ent_coef is None else ent_coef.clamp(max=self.max_ent_coef)

    def update(self, host: LearnerHost, batch: Batch) -> dict[str, th.Tensor]:
        policy = host.policy
        critic, critic_target = host.critics()
        logs = actor_and_entropy_step(host, batch, critic, max_ent_coef=self.max_ent_coef)

        with th.no_grad(), host.autocast():
            # y = r + gamma (1 - d) (min_k Q'_k(s', z', a') - alpha log pi(a'|s', z')), alpha as just updated.
            next_actions, next_log_prob = policy.actor.sample(batch.next_actor_in)
            next_q = critic_target(th.cat([batch.next_critic_in, next_actions], dim=-1)).min(dim=0).values
            if not self.deterministic_backup:
                next_q = next_q - self._ent_coef(host) * next_log_prob
            target_q = batch.rewards + host.gamma * batch.not_done * next_q

        with host.autocast():
            diversity, q_data = diversity_penalty(policy.critic.net, batch.critic_in, batch.actions)
        td_loss = (q_data - target_q).square().mean(dim=-1).sum()
        critic_loss = td_loss + self.eta * diversity
        critic_step(host, critic_loss)

        return {
            "actor_loss": logs["actor_loss"],
            "critic_loss": critic_loss.detach(),
            "td_loss": td_loss.detach(),
            "diversity_penalty": diversity.detach(),
            "ent_coef": logs["ent_coef"],
            "ent_coef_loss": logs["ent_coef_loss"],
            "q_data": q_data.detach().mean(),
        }
