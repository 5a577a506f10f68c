"""PromptDTPolicy: a prompt-conditioned decision transformer, and the online history its ``predict`` keeps.

The model (mxu34/prompt-dt's ``PromptDecisionTransformer``, built from ``torch.nn`` transformer layers): each step
is three tokens, return-to-go, state and action, each a linear embedding plus a learned timestep embedding; the
prompt's steps are tokens of the same layout with embeddings of their own, prepended to the sequence; a causal
pre-norm transformer (GPT-2's layout: 3 layers, 1 head, width 128, inner 512, ReLU, dropout 0.1; on a CPU in
training the dropouts are :mod:`~sb3_dora.kernels.dropout`'s, 0.100006, and the layers
:class:`~sb3_dora.kernels.transformer.CpuTransformerEncoderLayer`'s) reads them, and the
action of step t is predicted (tanh) from the output at step t's state token.

``predict`` follows sb3-contrib RecurrentPPO's contract: ``state`` holds each episode's last steps (states,
actions, returns-to-go, timesteps), from which the sequence (the last ``context_len`` steps) and the prompt (the
``prompt_len`` steps before the current one: the agent's own recent history, as no trajectory may be collected
before the test) are cut. SB3's ``predict`` receives no reward, so the return-to-go is decremented by a reward
model ``r(s, a, s')`` trained on the same data (the reward function is the same in every task).
"""

from __future__ import annotations

from itertools import pairwise
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.utils import is_vectorized_observation
from torch import nn

from sb3_dora.kernels.dropout import CpuDropout
from sb3_dora.kernels.transformer import CpuTransformerEncoderLayer
from sb3_dora.offline import check_observations

#: ``state`` of :meth:`PromptDTPolicy.predict`: (states ``(n, L, obs)``, actions ``(n, L, |A|)``, returns-to-go
#: ``(n, L)``, timesteps ``(n, L)``, steps held ``(n,)``), ``L = max(context_len, prompt_len + 1)``.
PromptDTState = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


class Steps(dict):
    """A batch of step sequences: ``returns_to_go`` ``(B, T)``, ``states`` ``(B, T, obs)``, ``actions``
    ``(B, T, |A|)``, ``timesteps`` ``(B, T)`` (long), ``mask`` ``(B, T)`` (bool: a real step, not padding)."""


class PromptDecisionTransformer(nn.Module):
    """The causal transformer over (return-to-go, state, action) tokens with a prepended prompt.

    :param obs_dim: size of a state
    :param act_dim: size of an action
    :param hidden: token width (reference: 128)
    :param n_layers: transformer layers (3)
    :param n_heads: attention heads (1)
    :param inner: width of each layer's feed-forward part (512)
    :param dropout: dropout of the embeddings and layers (0.1)
    :param max_timestep: timesteps embedded (episodes are at most this long)
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: int = 128,
        n_layers: int = 3,
        n_heads: int = 1,
        inner: int = 512,
        dropout: float = 0.1,
        max_timestep: int = 1000,
    ) -> None:
        super().__init__()
        self.n_heads, self.max_timestep = int(n_heads), int(max_timestep)

        def embeddings() -> nn.ModuleDict:
            return nn.ModuleDict(
                {
                    "return": nn.Linear(1, hidden),
                    "state": nn.Linear(obs_dim, hidden),
                    "action": nn.Linear(act_dim, hidden),
                    "timestep": nn.Embedding(max_timestep, hidden),
                }
            )

        self.embed, self.prompt_embed = embeddings(), embeddings()
        self.embed_ln = nn.LayerNorm(hidden)
        self.embed_dropout = CpuDropout(dropout)
        layer = CpuTransformerEncoderLayer(
            hidden, n_heads, inner, dropout, activation="relu", batch_first=True, norm_first=True
        )
        # The layer's own dropouts drew most of a CPU training step's time (CpuDropout's docstring); on a CPU in
        # training, the feed-forward block's dropout and the attention weights' run in CpuTransformerEncoderLayer.
        layer.dropout, layer.dropout1, layer.dropout2 = CpuDropout(dropout), CpuDropout(dropout), CpuDropout(dropout)
        self.blocks = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
        self.final_ln = nn.LayerNorm(hidden)
        self.predict_action = nn.Sequential(nn.Linear(hidden, act_dim), nn.Tanh())

    def _tokens(self, embed: nn.ModuleDict, steps: Steps) -> th.Tensor:
        """:return: ``(B, 3T, hidden)``: R_1, s_1, a_1, R_2, ..., each with its timestep's embedding."""
        time = embed["timestep"](steps["timesteps"].clamp(0, self.max_timestep - 1))
        tokens = [
            embed["return"](steps["returns_to_go"].unsqueeze(-1)) + time,
            embed["state"](steps["states"]) + time,
            embed["action"](steps["actions"]) + time,
        ]
        batch, length = steps["states"].shape[:2]
        return th.stack(tokens, dim=2).reshape(batch, 3 * length, -1)

    def forward(self, prompt: Steps, sequence: Steps) -> th.Tensor:
        """:return: the predicted action ``(B, T, |A|)`` at each step of ``sequence`` (in ``[-1, 1]``)."""
        x = th.cat([self._tokens(self.prompt_embed, prompt), self._tokens(self.embed, sequence)], dim=1)
        x = self.embed_dropout(self.embed_ln(x))
        valid = th.cat([prompt["mask"], sequence["mask"]], dim=1).repeat_interleave(3, dim=1)  # (B, L)
        length = x.shape[1]
        causal = th.ones(length, length, dtype=th.bool, device=x.device).tril()
        # A token sees the real tokens before it, and itself (so that a padding token's row is never empty).
        allowed = (causal & valid[:, None, :]) | th.eye(length, dtype=th.bool, device=x.device)
        mask = ~allowed.repeat_interleave(self.n_heads, dim=0)  # True: not attended
        h = self.final_ln(self.blocks(x, mask=mask))
        state_tokens = h[:, 3 * prompt["states"].shape[1] :][:, 1::3]
        return self.predict_action(state_tokens).float()


class PromptDTPolicy(BasePolicy):
    """The prompt decision transformer, the reward model that follows the return-to-go online, and the data's
    normalisation (state mean and std, return scale, target return), all saved with the policy.

    :param observation_space: the envs' observation space
    :param action_space: the envs' action space (a Box)
    :param context_len: ``K``, steps of the sequence (reference: 20)
    :param prompt_len: ``H``, steps of the prompt (the paper's history length, 8)
    :param hidden: token width (128)
    :param n_layers: transformer layers (3)
    :param n_heads: attention heads (1)
    :param inner: feed-forward width (512)
    :param dropout: dropout (0.1)
    :param max_timestep: timesteps embedded (the envs' episode length)
    :param reward_net_arch: hidden layers of the reward model ``r(s, a, s')``
    :param lr_schedule: unused (SB3's policy signature); the algorithm builds the optimizers
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        context_len: int = 20,
        prompt_len: int = 8,
        hidden: int = 128,
        n_layers: int = 3,
        n_heads: int = 1,
        inner: int = 512,
        dropout: float = 0.1,
        max_timestep: int = 1000,
        reward_net_arch: list[int] | None = None,
        lr_schedule: Any = None,
    ) -> None:
        super().__init__(observation_space, action_space, squash_output=True)
        self.context_len, self.prompt_len = int(context_len), int(prompt_len)
        self.obs_dim = int(np.prod(observation_space.shape))
        self.act_dim = get_action_dim(action_space)
        self.model_kwargs = dict(
            hidden=hidden, n_layers=n_layers, n_heads=n_heads, inner=inner, dropout=dropout, max_timestep=max_timestep
        )
        self.reward_net_arch = list(reward_net_arch or [256, 256])
        self.transformer = PromptDecisionTransformer(self.obs_dim, self.act_dim, **self.model_kwargs)
        sizes = [2 * self.obs_dim + self.act_dim, *self.reward_net_arch]
        layers: list[nn.Module] = []
        for fan_in, fan_out in pairwise(sizes):
            layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
        self.reward_model = nn.Sequential(*layers, nn.Linear(sizes[-1], 1))
        self.register_buffer("state_mean", th.zeros(self.obs_dim))
        self.register_buffer("state_std", th.ones(self.obs_dim))
        self.register_buffer("return_scale", th.tensor(1.0))
        self.register_buffer("target_return", th.tensor(0.0))

    @property
    def history_len(self) -> int:
        """``L``: steps ``state`` keeps."""
        return max(self.context_len, self.prompt_len + 1)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            context_len=self.context_len,
            prompt_len=self.prompt_len,
            reward_net_arch=self.reward_net_arch,
            **self.model_kwargs,
        )
        return data

    def normalized(self, steps: Steps) -> Steps:
        """:return: ``steps`` with states standardised and returns-to-go divided by the return scale."""
        return Steps(
            steps,
            states=(steps["states"] - self.state_mean) / self.state_std,
            returns_to_go=steps["returns_to_go"] / self.return_scale,
        )

    def actions(self, prompt: Steps, sequence: Steps) -> th.Tensor:
        """:return: the predicted actions ``(B, T, |A|)`` in ``[-1, 1]`` from raw (unnormalised) steps."""
        return self.transformer(self.normalized(prompt), self.normalized(sequence))

    def reward(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """:return: the reward model's ``r(s, a, s')`` ``(B,)`` (actions in ``[-1, 1]``)."""
        inputs = th.cat(
            [(obs - self.state_mean) / self.state_std, actions, (next_obs - self.state_mean) / self.state_std], -1
        )
        return self.reward_model(inputs).squeeze(-1).float()

    def _predict(self, observation: th.Tensor, deterministic: bool = False) -> th.Tensor:
        raise NotImplementedError("PromptDTPolicy needs the episode's history: call predict(obs, state, ...).")

    def initial_state(self, n_envs: int) -> PromptDTState:
        """:return: the empty history of ``n_envs`` episodes."""
        length = self.history_len
        return (
            np.zeros((n_envs, length, self.obs_dim), dtype=np.float32),
            np.zeros((n_envs, length, self.act_dim), dtype=np.float32),
            np.zeros((n_envs, length), dtype=np.float32),
            np.zeros((n_envs, length), dtype=np.int64),
            np.zeros(n_envs, dtype=np.int64),
        )

    def predict(
        self,
        observation: np.ndarray,
        state: PromptDTState | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, PromptDTState]:
        """Act from the current observation and the episode's history (no trajectory collected beforehand).

        The return-to-go starts at ``target_return`` and falls by the reward model's estimate of each step's
        reward; the prompt is the ``prompt_len`` steps before the current one (fewer at an episode's start).

        :param observation: one observation or a VecEnv batch
        :param state: the state returned by the previous call (None at the start)
        :param episode_start: ``(n_envs,)`` true where an episode starts (its history is cleared)
        :param deterministic: unused: the transformer's action is deterministic
        :return: the actions (in the action space's bounds) and the next state
        :raises ValueError: for an observation of the wrong shape or not finite, ``episode_start`` of another batch
            size, or a state from elsewhere; the state passed in is left as it was
        """
        self.set_training_mode(False)
        observation = np.asarray(observation)
        vectorized = is_vectorized_observation(observation, self.observation_space)
        obs = observation.reshape(-1, self.obs_dim).astype(np.float32)
        episode_start = check_observations(obs, episode_start)  # before anything enters the history
        n = len(obs)
        if state is None:
            state = self.initial_state(n)
        states, actions, rtg, timesteps, held = (np.array(part) for part in state)
        if states.shape != (n, self.history_len, self.obs_dim) or held.shape != (n,):
            raise ValueError(
                "state must be the one returned by the previous predict of this policy for the same envs; pass "
                "state=None to start anew."
            )
        if episode_start is not None:
            held[episode_start] = 0
        going = held > 0
        next_rtg = np.full(n, float(self.target_return), dtype=np.float32)
        next_t = np.zeros(n, dtype=np.int64)
        if going.any():
            with th.no_grad():
                estimate = self.reward(
                    *(th.as_tensor(x[going], device=self.device) for x in (states[:, -1], actions[:, -1], obs))
                )
            next_rtg[going] = rtg[going, -1] - estimate.cpu().numpy()
            next_t[going] = timesteps[going, -1] + 1
        states, actions, rtg, timesteps = (np.roll(x, -1, axis=1) for x in (states, actions, rtg, timesteps))
        states[:, -1], actions[:, -1], rtg[:, -1], timesteps[:, -1] = obs, 0.0, next_rtg, next_t
        held = np.minimum(held + 1, self.history_len)
        positions = np.arange(self.history_len)
        real = positions[None, :] >= self.history_len - held[:, None]

        def cut(start: int, stop: int) -> Steps:
            parts = {"states": states, "actions": actions, "returns_to_go": rtg, "timesteps": timesteps}
            steps = {k: th.as_tensor(v[:, start:stop], device=self.device) for k, v in parts.items()}
            return Steps(steps, mask=th.as_tensor(real[:, start:stop], device=self.device))

        length = self.history_len
        with th.no_grad():
            scaled = self.actions(cut(length - 1 - self.prompt_len, length - 1), cut(length - self.context_len, length))
        scaled = scaled[:, -1].cpu().numpy()
        actions[:, -1] = scaled
        env_actions = self.unscale_action(scaled).astype(np.float32)
        if not vectorized:
            env_actions = env_actions.squeeze(axis=0)
        return env_actions, (states, actions, rtg, timesteps, held)
