"""What every offline learner shares: the z-labelled batch it takes, what it may use of the algorithm that hosts
it (:class:`LearnerHost`), and the SAC actor and entropy steps.

An offline learner trains DORA's actor ``pi(a | s, z)`` and critics ``Q(s, z, a)`` from transitions that the
frozen encoder has labelled with ``z_t`` and ``z_{t+1}``. Each learner (``cql``, ``edac``, ``combo``) is one
module whose update reads top to bottom as its paper's; they differ in the critic's loss, and all three keep
SAC's actor loss and automatic entropy coefficient, which live here once. A learner sees DORA only as a
:class:`LearnerHost`: no learner module imports :mod:`sb3_dora.dora`, which imports the learners.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Iterable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np
import torch as th
from torch import nn

if TYPE_CHECKING:
    from stable_baselines3.common.logger import Logger

    from sb3_dora.data.dataset import MultiTaskDataset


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


# ------------------------------------------------------------------------------------------------ the host


class LearnerActor(Protocol):
    """What a learner calls of the actor ``pi(a | s, z)`` (:class:`~sb3_dora.dora.policies.SquashedGaussianActor`):
    the tanh-squashed Gaussian on ``[s, z]``."""

    def distribution(self, features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """:return: the Gaussian's mean and standard deviation before the tanh, each ``(B, |A|)``"""

    def sample(self, features: th.Tensor, n: int | None = None) -> tuple[th.Tensor, th.Tensor]:
        """:return: actions ``(B, |A|)`` (or ``(n, B, |A|)``) and their log-probabilities ``(B,)`` (or ``(n, B)``)"""

    def sample_from(self, mean: th.Tensor, std: th.Tensor, n: int | None = None) -> tuple[th.Tensor, th.Tensor]:
        """:return: as :meth:`sample`, from a Gaussian that :meth:`distribution` gave"""


class LearnerPolicy(Protocol):
    """The networks a learner trains, as the host's policy holds them (:class:`~sb3_dora.dora.policies.DoraPolicy`).

    ``critic`` and ``critic_target`` are the fused ensembles ``Q_k(s, z, a)``: input ``(B, obs + latent + |A|)``,
    output ``(n_critics, B)`` in float32; their layers are ``critic.net`` (EDAC's second-order penalty runs them).
    """

    @property
    def actor(self) -> LearnerActor: ...

    @property
    def critic(self) -> nn.Module: ...

    @property
    def critic_target(self) -> nn.Module: ...

    @property
    def n_critics(self) -> int: ...

    @property
    def obs_dim(self) -> int: ...

    @property
    def act_dim(self) -> int: ...


class LearnerHost(Protocol):
    """Everything an offline learner may use of the algorithm that hosts it (:class:`~sb3_dora.DORA`), and nothing
    more: the learners are written against this protocol, not against DORA, so that they import nothing of
    :mod:`sb3_dora.dora` and another algorithm could host them.

    The networks and their training:

    - ``policy``: the actor and the critics (:class:`LearnerPolicy`);
    - ``critics()``: the critic and its target as an update calls them (compiled with ``torch_compile``);
    - ``actor_optimizer``, ``critic_optimizer``, ``ent_coef_optimizer``; ``log_ent_coef``, the entropy
      coefficient's logarithm; ``resolved_target_entropy``, its target (``-|A|`` for ``target_entropy="auto"``);
    - ``gamma`` (discount), ``tau`` (the target critics' Polyak rate), ``latent_dim`` (the size of ``z``).

    The data and the run:

    - ``dataset``: the offline data (COMBO reads its family's ``env_id`` and its size);
    - ``critic_context(labels, idx, key)``: the ``z`` the critics see for labelled transitions ``idx``;
    - ``autocast()``: the mixed-precision context of the forward passes; ``device``; ``rng``, the numpy generator
      of every draw of the training (a checkpoint carries its state); ``logger``; ``num_timesteps``, the offline
      steps done;
    - ``pop_learner_setup_state()``: what a checkpoint written during the learner's :meth:`OfflineLearner.setup`
      carried (:meth:`OfflineLearner.setup_state`), once, or None.

    What a learner builds of its own (COMBO's dynamics) it keeps itself and names in
    :meth:`OfflineLearner.modules`; the host saves and loads those with its own networks.
    """

    @property
    def policy(self) -> LearnerPolicy: ...

    def critics(self) -> tuple[Callable[[th.Tensor], th.Tensor], Callable[[th.Tensor], th.Tensor]]: ...

    @property
    def actor_optimizer(self) -> th.optim.Optimizer: ...

    @property
    def critic_optimizer(self) -> th.optim.Optimizer: ...

    @property
    def ent_coef_optimizer(self) -> th.optim.Optimizer: ...

    @property
    def log_ent_coef(self) -> th.Tensor: ...

    @property
    def resolved_target_entropy(self) -> float: ...

    @property
    def gamma(self) -> float: ...

    @property
    def tau(self) -> float: ...

    @property
    def latent_dim(self) -> int: ...

    @property
    def dataset(self) -> MultiTaskDataset | None: ...

    def critic_context(self, labels: dict[str, th.Tensor], idx: th.Tensor, key: str) -> th.Tensor: ...

    def autocast(self) -> AbstractContextManager: ...

    @property
    def device(self) -> th.device: ...

    @property
    def rng(self) -> np.random.Generator: ...

    @property
    def logger(self) -> Logger: ...

    @property
    def num_timesteps(self) -> int: ...

    def pop_learner_setup_state(self) -> dict[str, Any] | None: ...


# ------------------------------------------------------------------------------------------------ learners


class OfflineLearner(abc.ABC):
    """The offline RL stage of DORA: one gradient step on a labelled batch.

    A learner holds its own hyperparameters (``DORA(learner_kwargs=...)``; unknown ones are refused) and the modules
    it builds (:meth:`modules`); the networks, optimizers and the hyperparameters every learner shares (``gamma``,
    ``tau``) are its host's, passed to each method as a :class:`LearnerHost`.
    """

    #: the name ``DORA(learner=...)`` takes
    name: ClassVar[str]

    def policy_kwargs(self) -> dict[str, Any]:
        """:return: entries of the policy's keyword arguments the learner needs (EDAC: ``n_critics``)."""
        return {}

    def init_networks(self, host: LearnerHost) -> None:  # noqa: B027  (optional: most learners keep the defaults)
        """Initialise the host's freshly built networks as the learner's reference does, and build the learner's own
        modules (:meth:`modules`; default: nothing). A loaded model's saved weights then replace them."""

    def modules(self) -> dict[str, nn.Module]:
        """
        :return: the modules :meth:`init_networks` built, which the learner owns and a save must carry, by the name
            the save gives them (COMBO: ``{"dynamics": ...}``; the host reads them as its attributes of that name,
            ``model.dynamics``). Default: none.
        """
        return {}

    def setup(
        self, host: LearnerHost, labels: dict[str, th.Tensor], *, after_step: Callable[[str], None] | None = None
    ) -> bool:
        """Prepare the offline stage once the data are labelled, before its first step (COMBO trains its
        dynamics model here, once per model).

        A long setup calls ``after_step`` after each of its gradient steps (the host's checkpointer: it may write a
        checkpoint, whose :meth:`setup_state` it then carries, or stop the training on Ctrl-C), and a model
        loaded from such a checkpoint gives that state back through ``host.pop_learner_setup_state()``.

        :param host: the algorithm that hosts the learner
        :param labels: every labelled transition (``observations``, ``actions``, ``z``, ...)
        :param after_step: called with where the setup stands, after each gradient step, or None
        :return: whether it did work worth a checkpoint
        """
        return False

    def setup_state(self) -> dict[str, Any] | None:
        """
        :return: while :meth:`setup` runs its ``after_step``, what a checkpoint written then must carry to go on from
            there (COMBO: the dynamics fit's progress); None otherwise (default: always).
        """
        return None

    @abc.abstractmethod
    def update(self, host: LearnerHost, batch: Batch) -> dict[str, th.Tensor]:
        """One gradient step of every network the learner trains.

        :param host: the algorithm that hosts the learner (networks, optimizers, shared hyperparameters)
        :param batch: the labelled transitions
        :return: the step's logs (0-d tensors, not read back: see ``DORA._accumulate``)
        """


def actor_and_entropy_step(
    host: LearnerHost, batch: Batch, critic: Callable[[th.Tensor], th.Tensor], max_ent_coef: float | None = None
) -> dict[str, th.Tensor]:
    """SAC's actor step, then its automatic entropy coefficient step.

    Actor: minimise ``E[alpha * log pi(a|s,z) - min_k Q_k(s,z,a)]``, ``a ~ pi``, the critics held fixed (their
    parameters are frozen during the backward pass, so no gradient of theirs is computed). Entropy coefficient:
    drive the policy's entropy towards the target ``-|A|``.

    :param host: the algorithm that hosts the learner
    :param batch: the labelled transitions
    :param critic: the critic as the step calls it (compiled or not: ``host.critics()[0]``)
    :param max_ent_coef: an upper bound of ``alpha`` in the actor loss (OfflineRL-Kit's EDAC: 1.0), or None
    :return: ``actor_loss``, ``ent_coef``, ``ent_coef_loss``
    """
    policy = host.policy
    ent_coef = host.log_ent_coef.detach().exp()
    if max_ent_coef is not None:
        ent_coef = ent_coef.clamp(max=max_ent_coef)
    policy.critic.requires_grad_(False)
    with host.autocast():  # forward passes only: the networks return float32, the losses are float32
        pi_actions, pi_log_prob = policy.actor.sample(batch.actor_in)
        q_pi = critic(th.cat([batch.critic_in, pi_actions], dim=-1)).min(dim=0).values
    policy.critic.requires_grad_(True)
    actor_loss = (ent_coef * pi_log_prob - q_pi).mean()
    host.actor_optimizer.zero_grad(set_to_none=True)
    actor_loss.backward()
    host.actor_optimizer.step()

    ent_coef_loss = -(host.log_ent_coef * (pi_log_prob.detach() + host.resolved_target_entropy)).mean()
    host.ent_coef_optimizer.zero_grad(set_to_none=True)
    ent_coef_loss.backward()
    host.ent_coef_optimizer.step()
    return {"actor_loss": actor_loss.detach(), "ent_coef": ent_coef.squeeze(), "ent_coef_loss": ent_coef_loss.detach()}


def critic_step(host: LearnerHost, critic_loss: th.Tensor) -> None:
    """One optimizer step of the critics on their loss, then the target critics' Polyak update (rate ``tau``)."""
    host.critic_optimizer.zero_grad(set_to_none=True)
    critic_loss.backward()
    host.critic_optimizer.step()
    polyak_update(host.policy.critic.parameters(), host.policy.critic_target.parameters(), host.tau)


@th.no_grad()
def polyak_update(params: Iterable[th.Tensor], target_params: Iterable[th.Tensor], tau: float) -> None:
    """SB3's ``polyak_update``, ``target <- (1 - tau) target + tau param``, as one foreach ``lerp`` over all the
    tensors instead of five operations per tensor (the same update up to rounding)."""
    params, target_params = list(params), list(target_params)
    if len(params) != len(target_params):
        raise ValueError(f"polyak_update: {len(params)} parameters against {len(target_params)} target parameters")
    th._foreach_lerp_(target_params, params, tau)
