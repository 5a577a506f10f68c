"""DoraPolicy: the context encoder, a squashed-Gaussian actor on ``[s, z]`` and twin critics on ``[s, z, a]``.

``predict`` follows sb3-contrib RecurrentPPO's contract: ``state`` carries the last H tokens of the online
window (and the action taken last), ``episode_start`` clears them. The online window is built exactly as the
offline one (paper, Algorithm 2): zero-initialised, the first token ``(s_0, 0)``, then ``(s_{t+1}, a_t)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial
from itertools import pairwise
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.utils import is_vectorized_observation
from torch import nn
from torch.nn import functional as F

from sb3_dora import kernels
from sb3_dora.encoders.base import ContextEncoder, resolve_encoder_class
from sb3_dora.encoders.dora import DoraEncoder
from sb3_dora.ensemble import EnsembleLinear
from sb3_dora.kernels.fused_critic import fused_relu_network
from sb3_dora.offline import check_observations

#: Bounds of the actor's log standard deviation (as SB3's SAC; OfflineRL-Kit's CQL, which the DORA authors ran,
#: uses -5 as the lower bound: ``policy_kwargs=dict(log_std_min=-5)``).
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
#: ``state`` of :meth:`DoraPolicy.predict`: (windows ``(n_envs, H, token_dim)``, last actions ``(n_envs, act_dim)``).
DoraState = tuple[np.ndarray, np.ndarray]


def _hidden_layers(
    sizes: list[int], linear: Callable[[int, int], nn.Module], activation_fn: type[nn.Module]
) -> list[nn.Module]:
    """``linear(sizes[i], sizes[i + 1])`` followed by an activation, for each pair of successive sizes."""
    layers: list[nn.Module] = []
    for fan_in, fan_out in pairwise(sizes):
        layers += [linear(fan_in, fan_out), activation_fn()]
    return layers


class EnsembleCritic(nn.Module):
    """Twin (or more) Q-networks fused into one batched network, so both critics cost one matmul per layer.

    With ReLU activations, the forward and backward passes run as one autograd function that gives the same values
    as the layers of :attr:`net` (:func:`~sb3_dora.kernels.fused_critic.fused_relu_network`, a CPU speed-up:
    ``SB3_DORA_KERNELS_OFF=fused_critic`` turns it off); ``net`` itself stays the network's definition (and its
    state dict's), and EDAC's second-order penalty calls it directly.

    :param in_dim: size of ``[s, z, a]``
    :param net_arch: hidden layer sizes
    :param n_critics: number of Q-networks
    :param activation_fn: activation between layers
    """

    def __init__(self, in_dim: int, net_arch: list[int], n_critics: int = 2, activation_fn: type[nn.Module] = nn.ReLU):
        super().__init__()
        self.n_critics = n_critics
        self.fused_relu = activation_fn is nn.ReLU
        layers = _hidden_layers([in_dim, *net_arch], partial(EnsembleLinear, n_critics), activation_fn)
        self.net = nn.Sequential(*layers, EnsembleLinear(n_critics, [in_dim, *net_arch][-1], 1))

    def forward(self, x: th.Tensor) -> th.Tensor:
        """:param x: ``[s, z, a]`` of shape ``(B, in_dim)``. :return: Q-values of shape ``(n_critics, B)``."""
        x = x.unsqueeze(0).expand(self.n_critics, -1, -1)
        if self.fused_relu and kernels.enabled("fused_critic"):
            q = fused_relu_network(x, [layer for layer in self.net if isinstance(layer, EnsembleLinear)])
        else:
            q = self.net(x)
        # float32 out whatever the precision of the matmuls (autocast): the losses are computed in float32
        return q.squeeze(-1).float()


class SquashedGaussianActor(nn.Module):
    """``pi(a | s, z)``: a Gaussian in the pre-tanh space, squashed by tanh into ``[-1, 1]``.

    :param in_dim: size of ``[s, z]``
    :param act_dim: size of the action
    :param net_arch: hidden layer sizes
    :param activation_fn: activation between layers
    :param log_std_min: lower bound of the log standard deviation
    """

    def __init__(
        self,
        in_dim: int,
        act_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        log_std_min: float = LOG_STD_MIN,
    ):
        super().__init__()
        self.log_std_min = float(log_std_min)
        self.latent = nn.Sequential(*_hidden_layers([in_dim, *net_arch], nn.Linear, activation_fn))
        last = [in_dim, *net_arch][-1]
        self.mu = nn.Linear(last, act_dim)
        self.log_std = nn.Linear(last, act_dim)

    def distribution(self, features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """:return: mean and standard deviation of the pre-tanh Gaussian."""
        latent = self.latent(features)
        # float32 out whatever the precision of the matmuls (autocast): log-probabilities are computed in float32
        mean, log_std = self.mu(latent).float(), self.log_std(latent).float()
        return mean, log_std.clamp(self.log_std_min, LOG_STD_MAX).exp()

    def forward(self, features: th.Tensor, deterministic: bool = True) -> th.Tensor:
        """:return: an action in ``[-1, 1]``: ``tanh(mean)`` if deterministic, else a sample."""
        mean, std = self.distribution(features)
        return th.tanh(mean if deterministic else mean + std * th.randn_like(mean))

    def sample(self, features: th.Tensor, n: int | None = None) -> tuple[th.Tensor, th.Tensor]:
        """Reparameterised samples and their log-probabilities.

        The network runs once per state however many actions are drawn: ``n`` samples share one forward pass.

        :param features: ``[s, z]`` of shape ``(B, in_dim)``
        :param n: number of samples per state, or None for one
        :return: actions ``(B, act_dim)`` or ``(n, B, act_dim)``, and log-probabilities ``(B,)`` or ``(n, B)``
        """
        return self.sample_from(*self.distribution(features), n)

    @staticmethod
    def sample_from(mean: th.Tensor, std: th.Tensor, n: int | None = None) -> tuple[th.Tensor, th.Tensor]:
        """:meth:`sample` from the pre-tanh Gaussian of :meth:`distribution`: what lets one forward pass over
        several batches (CQL's no-grad passes at ``s`` and ``s'``) draw each its own samples.

        :return: actions ``(B, act_dim)`` or ``(n, B, act_dim)``, and log-probabilities ``(B,)`` or ``(n, B)``
        """
        shape = mean.shape if n is None else (n, *mean.shape)
        noise = th.randn(shape, device=mean.device, dtype=mean.dtype)
        pre_tanh = mean + std * noise
        gaussian_log_prob = (-0.5 * noise.square() - std.log() - 0.5 * math.log(2 * math.pi)).sum(-1)
        # log |d tanh(u) / du| = 2 (log 2 - u - softplus(-2u)), the numerically stable form (as in SB3)
        log_det = (2.0 * (math.log(2.0) - pre_tanh - F.softplus(-2.0 * pre_tanh))).sum(-1)
        return th.tanh(pre_tanh), gaussian_log_prob - log_det


class DoraPolicy(BasePolicy):
    """The DORA policy: context encoder, contextual actor, contextual twin critics and their target.

    :param observation_space: the env's observation space (a Box)
    :param action_space: the env's action space (a bounded Box)
    :param history_len: ``H``, tokens in a window
    :param latent_dim: size of ``z``
    :param net_arch: hidden sizes of the actor and the critics, a list for both or
        ``dict(pi=[...], qf=[...])`` (default: three layers of 256, as OfflineRL-Kit's CQL)
    :param activation_fn: activation of the actor and the critics
    :param n_critics: number of Q-networks (the minimum is used)
    :param context_encoder_class: a :class:`~sb3_dora.encoders.ContextEncoder` subclass, or its name
        (``"EscpEncoder"``) as YAML configs write it: the name of a class defined in the process
        (:func:`~sb3_dora.encoders.base.resolve_encoder_class`; nothing is imported from a name)
    :param context_encoder_kwargs: its keyword arguments besides the spaces, ``history_len`` and ``latent_dim``
    :param log_std_min: lower bound of the actor's log standard deviation (default -20 as SB3's SAC;
        OfflineRL-Kit, which the DORA authors ran: -5)
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        history_len: int = 8,
        latent_dim: int = 2,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        n_critics: int = 2,
        context_encoder_class: type[ContextEncoder] | str = DoraEncoder,
        context_encoder_kwargs: dict[str, Any] | None = None,
        log_std_min: float = LOG_STD_MIN,
    ) -> None:
        super().__init__(observation_space, action_space, squash_output=True)
        context_encoder_class = resolve_encoder_class(context_encoder_class)
        if net_arch is None:
            net_arch = [256, 256, 256]
        pi_arch, qf_arch = (net_arch["pi"], net_arch["qf"]) if isinstance(net_arch, dict) else (net_arch, net_arch)
        self.history_len = int(history_len)
        self.latent_dim = int(latent_dim)
        self.net_arch = net_arch
        self.activation_fn = activation_fn
        self.n_critics = int(n_critics)
        self.context_encoder_class = context_encoder_class
        self.context_encoder_kwargs = dict(context_encoder_kwargs or {})
        self.log_std_min = float(log_std_min)
        self.obs_dim = int(np.prod(observation_space.shape))
        self.act_dim = get_action_dim(action_space)

        self.context_encoder = context_encoder_class(
            observation_space,
            action_space,
            history_len=history_len,
            latent_dim=latent_dim,
            **self.context_encoder_kwargs,
        )
        self.actor = SquashedGaussianActor(self.obs_dim + latent_dim, self.act_dim, pi_arch, activation_fn, log_std_min)
        critic_in = self.obs_dim + latent_dim + self.act_dim
        self.critic = EnsembleCritic(critic_in, qf_arch, n_critics, activation_fn)
        self.critic_target = EnsembleCritic(critic_in, qf_arch, n_critics, activation_fn)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return dict(
            observation_space=self.observation_space,
            action_space=self.action_space,
            history_len=self.history_len,
            latent_dim=self.latent_dim,
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            n_critics=self.n_critics,
            context_encoder_class=self.context_encoder_class,
            context_encoder_kwargs=self.context_encoder_kwargs,
            log_std_min=self.log_std_min,
        )

    def set_training_mode(self, mode: bool) -> None:
        self.context_encoder.train(mode)
        self.actor.train(mode)
        self.critic.train(mode)
        self.training = mode

    def forward(self, obs: th.Tensor, windows: th.Tensor, deterministic: bool = True) -> th.Tensor:
        """:return: actions in ``[-1, 1]`` for observations and their windows."""
        return self._predict_with_windows(obs, windows, deterministic)

    def _predict_with_windows(self, obs: th.Tensor, windows: th.Tensor, deterministic: bool) -> th.Tensor:
        z = self.context_encoder(windows)
        return self.actor(th.cat([obs, z], dim=-1), deterministic=deterministic)

    def _predict(self, observation: th.Tensor, deterministic: bool = False) -> th.Tensor:
        raise NotImplementedError("DoraPolicy needs the window of past transitions: call predict(obs, state, ...).")

    def initial_state(self, n_envs: int) -> DoraState:
        """:return: the empty state of ``n_envs`` episodes (zero windows, zero last actions)."""
        return (
            np.zeros((n_envs, self.history_len, self.obs_dim + self.act_dim), dtype=np.float32),
            np.zeros((n_envs, self.act_dim), dtype=np.float32),
        )

    def update_windows(
        self, observation: np.ndarray, state: DoraState | None, episode_start: np.ndarray | None
    ) -> np.ndarray:
        """Append the token ``(s_t, a_{t-1})`` to each env's window, clearing the windows of new episodes.

        :param observation: ``(n_envs, obs_dim)``
        :param state: the previous state, or None at the start
        :param episode_start: ``(n_envs,)`` true where a new episode begins
        :return: the windows ending at ``s_t``, ``(n_envs, H, token_dim)``
        """
        n_envs = len(observation)
        if state is None:
            windows, last_actions = self.initial_state(n_envs)
        else:
            windows, last_actions = (np.array(part, dtype=np.float32) for part in state)
            expected = ((n_envs, self.history_len, self.obs_dim + self.act_dim), (n_envs, self.act_dim))
            if (windows.shape, last_actions.shape) != expected:
                raise ValueError(
                    f"state must be the (windows, last_actions) returned by the previous predict, of shapes "
                    f"{expected}; got {(windows.shape, last_actions.shape)}. Pass state=None to start anew."
                )
        if episode_start is not None:
            starts = np.asarray(episode_start, dtype=bool).reshape(n_envs)
            windows[starts] = 0.0
            last_actions[starts] = 0.0
        windows = np.roll(windows, -1, axis=1)
        windows[:, -1] = np.concatenate([observation, last_actions], axis=-1)
        return windows

    def predict_with_latent(self, observation: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Act with a given z instead of the window's (the general OMRL setting: z inferred from a context
        episode and held fixed).

        :param observation: ``(n_envs, obs_dim)``
        :param z: ``(n_envs, latent_dim)``
        :return: the deterministic actions ``tanh(mean)``, in the action space's bounds
        """
        self.set_training_mode(False)
        obs = th.as_tensor(np.asarray(observation, dtype=np.float32).reshape(-1, self.obs_dim), device=self.device)
        with th.no_grad():
            scaled = self.actor(th.cat([obs, th.as_tensor(z, device=self.device, dtype=th.float32)], dim=-1))
        return self.unscale_action(scaled.cpu().numpy()).astype(np.float32)

    def predict(
        self,
        observation: np.ndarray,
        state: DoraState | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, DoraState]:
        """Act from the current observation and the window of the last H transitions (Algorithm 2).

        :param observation: one observation ``(obs_dim,)`` or a VecEnv batch ``(n_envs, obs_dim)``
        :param state: the state returned by the previous call, or None at the start of every episode
        :param episode_start: ``(n_envs,)`` true where an episode starts (its window is cleared)
        :param deterministic: ``tanh`` of the mean if true, else a sample
        :return: the actions (in the action space's bounds) and the next state
        :raises ValueError: for an observation of the wrong shape or not finite, ``episode_start`` of another batch
            size, or a state from elsewhere; the state passed in is left as it was
        """
        self.set_training_mode(False)
        observation = np.asarray(observation)
        vectorized = is_vectorized_observation(observation, self.observation_space)  # raises on a wrong shape
        obs = observation.reshape(-1, self.obs_dim).astype(np.float32)
        episode_start = check_observations(obs, episode_start)  # before anything enters the window
        windows = self.update_windows(obs, state, episode_start)
        with th.no_grad():
            scaled = self._predict_with_windows(
                th.as_tensor(obs, device=self.device), th.as_tensor(windows, device=self.device), deterministic
            )
        actions = self.unscale_action(scaled.cpu().numpy()).astype(np.float32)
        next_state = (windows, actions.reshape(len(obs), self.act_dim).copy())
        if not vectorized:
            actions = actions.squeeze(axis=0)
        return actions, next_state
