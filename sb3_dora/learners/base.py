"""What every offline learner shares: the z-labelled batch it takes, and the SAC actor and entropy steps.

An offline learner trains DORA's actor ``pi(a | s, z)`` and critics ``Q(s, z, a)`` from transitions that the
frozen encoder has labelled with ``z_t`` and ``z_{t+1}``. Each learner (``cql``, ``edac``, ``combo``) is one
module whose update reads top to bottom as its paper's; they differ in the critic's loss, and all three keep
SAC's actor loss and automatic entropy coefficient, which live here once.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import torch as th

if TYPE_CHECKING:
    from sb3_dora.dora.dora import DORA


@dataclass
class Batch:
    """A batch of ``B`` z-labelled transitions, as every learner's update takes it.

    :param actor_in: ``[s, z_t]`` ``(B, obs + latent)``: the actor's input
    :param next_actor_in: ``[s', z_{t+1}]``
    :param critic_in: ``[s, z]`` of the critics (the transition's ``z_t``, or the authors' noisy task mean)
    :param next_critic_in: ``[s', z']`` of the target critics
    :param actions: the data's actions, scaled to ``[-1, 1]`` ``(B, |A|)``
    :param rewards: ``(B,)``
    :param not_done: ``1 - terminated`` ``(B,)``
    """

    actor_in: th.Tensor
    next_actor_in: th.Tensor
    critic_in: th.Tensor
    next_critic_in: th.Tensor
    actions: th.Tensor
    rewards: th.Tensor
    not_done: th.Tensor

    def __len__(self) -> int:
        return self.actions.shape[0]

    @staticmethod
    def concat(first: Batch, second: Batch) -> Batch:
        """:return: the transitions of both batches, ``first``'s first."""
        return Batch(
            **{name: th.cat([getattr(first, name), getattr(second, name)]) for name in Batch.__dataclass_fields__}
        )


class OfflineLearner(abc.ABC):
    """The offline RL stage of DORA: one gradient step on a labelled batch.

    A learner holds its own hyperparameters; the networks, optimizers and the shared hyperparameters (``gamma``,
    ``tau``, the CQL penalty's) are DORA's, passed to :meth:`update` as the model.

    :param kwargs: the learner's hyperparameters (``DORA(learner_kwargs=...)``); unknown ones are refused
    """

    #: the name ``DORA(learner=...)`` takes
    name: ClassVar[str]

    def policy_kwargs(self) -> dict[str, Any]:
        """:return: entries of the policy's keyword arguments the learner needs (EDAC: ``n_critics``)."""
        return {}

    def init_networks(self, model: DORA) -> None:  # noqa: B027  (optional: most learners keep the defaults)
        """Initialise the freshly built networks as the learner's reference does, and build the learner's own
        modules as attributes of the model (default: nothing). A loaded model's saved weights then replace them."""

    def saved_modules(self) -> list[str]:
        """:return: attributes of the model that :meth:`init_networks` built and a save must carry (COMBO's
        ``dynamics``)."""
        return []

    def setup(
        self, model: DORA, labels: dict[str, th.Tensor], *, after_step: Callable[[str], None] | None = None
    ) -> bool:
        """Prepare the offline stage once the data are labelled, before its first step (COMBO trains its
        dynamics model here, once per model).

        A long setup calls ``after_step`` after each of its gradient steps (DORA's checkpointer: it may write a
        checkpoint, whose :meth:`setup_state` it then carries, or stop the training on Ctrl-C), and a model
        loaded from such a checkpoint finds that state in ``model._learner_setup_state`` to go on from.

        :param after_step: called with where the setup stands, after each gradient step, or None
        :return: whether it did work worth a checkpoint
        """
        return False

    def setup_state(self, model: DORA) -> dict[str, Any] | None:
        """:return: while :meth:`setup` runs its ``after_step``, what a checkpoint written then must carry to go
        on from there (COMBO: the dynamics fit's progress); None otherwise (default: always)."""
        return None

    @abc.abstractmethod
    def update(self, model: DORA, batch: Batch) -> dict[str, th.Tensor]:
        """One gradient step of every network the learner trains.

        :param model: the DORA model (networks, optimizers, shared hyperparameters)
        :param batch: the labelled transitions
        :return: the step's logs (0-d tensors, not read back: see ``DORA._accumulate``)
        """


def actor_and_entropy_step(
    model: DORA, batch: Batch, critic: Any, max_ent_coef: float | None = None
) -> dict[str, th.Tensor]:
    """SAC's actor step, then its automatic entropy coefficient step.

    Actor: minimise ``E[alpha * log pi(a|s,z) - min_k Q_k(s,z,a)]``, ``a ~ pi``, the critics held fixed (their
    parameters are frozen during the backward pass, so no gradient of theirs is computed). Entropy coefficient:
    drive the policy's entropy towards the target ``-|A|``.

    :param model: the DORA model
    :param batch: the labelled transitions
    :param critic: the critic as the step calls it (compiled or not)
    :param max_ent_coef: an upper bound of ``alpha`` in the actor loss (OfflineRL-Kit's EDAC: 1.0), or None
    :return: ``actor_loss``, ``ent_coef``, ``ent_coef_loss``
    """
    policy = model.policy
    ent_coef = model.log_ent_coef.detach().exp()
    if max_ent_coef is not None:
        ent_coef = ent_coef.clamp(max=max_ent_coef)
    policy.critic.requires_grad_(False)
    with model._autocast():  # forward passes only: the networks return float32, the losses are float32
        pi_actions, pi_log_prob = policy.actor.sample(batch.actor_in)
        q_pi = critic(th.cat([batch.critic_in, pi_actions], dim=-1)).min(dim=0).values
    policy.critic.requires_grad_(True)
    actor_loss = (ent_coef * pi_log_prob - q_pi).mean()
    model.actor_optimizer.zero_grad(set_to_none=True)
    actor_loss.backward()
    model.actor_optimizer.step()

    ent_coef_loss = -(model.log_ent_coef * (pi_log_prob.detach() + model._target_entropy)).mean()
    model.ent_coef_optimizer.zero_grad(set_to_none=True)
    ent_coef_loss.backward()
    model.ent_coef_optimizer.step()
    return {"actor_loss": actor_loss.detach(), "ent_coef": ent_coef.squeeze(), "ent_coef_loss": ent_coef_loss.detach()}


def critic_step(model: DORA, critic_loss: th.Tensor) -> None:
    """One optimizer step of the critics on their loss, then the target critics' Polyak update (rate ``tau``)."""
    model.critic_optimizer.zero_grad(set_to_none=True)
    critic_loss.backward()
    model.critic_optimizer.step()
    polyak_update(model.policy.critic.parameters(), model.policy.critic_target.parameters(), model.tau)


@th.no_grad()
def polyak_update(params: Iterable[th.Tensor], target_params: Iterable[th.Tensor], tau: float) -> None:
    """SB3's ``polyak_update``, ``target <- (1 - tau) target + tau param``, as one foreach ``lerp`` over all the
    tensors instead of five operations per tensor (the same update up to rounding)."""
    params, target_params = list(params), list(target_params)
    if len(params) != len(target_params):
        raise ValueError(f"polyak_update: {len(params)} parameters against {len(target_params)} target parameters")
    th._foreach_lerp_(target_params, params, tau)
