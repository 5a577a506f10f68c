"""Prompt-DT (Xu et al., 2022), the paper's prompt-based baseline, as an SB3 algorithm on DORA's datasets.

Training (mxu34/prompt-dt's ``pdt_main.py``, ``prompt_utils.py``, with the DORA paper's data split): each task's
``n_prompt_trajectories`` (5) highest-return episodes are its prompt trajectories and are left out of training
(the paper: "the top 5 trajectories ... construct the task prompt; the remaining trajectories are used for
training"). Each step draws ``batch_size_per_task`` sequences of every task: an episode with probability
proportional to its length, a start uniformly in it, its next ``context_len`` steps (returns-to-go of the whole
episode, undiscounted), shorter ones padded in front; and for each a prompt, a ``prompt_len``-step segment of one
of the task's prompt trajectories. Loss: the MSE of the predicted actions on the real steps; AdamW (lr 1e-4,
weight decay 1e-4), linear warm-up over ``warmup_steps`` (10,000), gradient norm clipped at 0.25. States are
standardised with the data's mean and std, returns-to-go divided by ``return_scale``.

Test time (the paper does not say; this is our reading): no trajectory may be collected before
the test, so the prompt is the agent's own last ``prompt_len`` = 8 steps (the history length every method gets),
and the return-to-go starts at ``target_return``, by default the data's best episode return.

Where it differs from the reference: the reference takes its prompt from the end of a prompt trajectory, ours
from anywhere in it (at test time the prompt is the last steps before the current one, at any point of an
episode); its prompt is 5 steps, ours ``prompt_len`` = 8; a sequence cut by its episode's end holds the
episode's earlier steps in front instead of padding (online, the context is always the last ``K`` steps); and
since SB3's ``predict`` receives no reward, the
return-to-go falls by a reward model's estimate ``r(s, a, s')``, trained on the same data alongside the
transformer (MSE, Adam 1e-3), instead of the env's reward. On a CPU in training, every dropout (embeddings,
attention weights, layers) draws its mask with :mod:`sb3_dora.kernels.dropout` (a drop probability of
``round(0.1 * 2**15) / 2**15`` = 0.100006, from a quarter of the random draws, NumPy's generator seeded by
torch's) and applies it as an integer pass; the layers' training pass is
:class:`~sb3_dora.kernels.transformer.CpuTransformerEncoderLayer`'s (the same function, fewer passes over memory).
"""

from __future__ import annotations

import os
from contextlib import nullcontext
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback

import nonstationary_envs
from sb3_dora.checkpoint import CHECKPOINT_EVERY_MINUTES, CHECKPOINT_EVERY_STEPS
from sb3_dora.data.dataset import MultiTaskDataset
from sb3_dora.kernels.optim import fused_adam
from sb3_dora.offline import OfflineAlgorithm, check_precision, upload
from sb3_dora.promptdt.policies import PromptDTPolicy, PromptDTState, Steps

SelfPromptDT = TypeVar("SelfPromptDT", bound="PromptDT")


class _Episodes:
    """The episodes of a multi-task dataset as index arrays, with returns-to-go, split into prompt and training
    episodes per task."""

    def __init__(self, data: MultiTaskDataset, n_prompt: int) -> None:
        starts = np.flatnonzero(data.episode_start == np.arange(len(data)))
        ends = np.append(starts[1:], len(data))
        self.start, self.length = starts, ends - starts
        self.task = data.task_ids[starts]
        rewards = data.rewards.astype(np.float64)
        returns = np.add.reduceat(rewards, starts)
        # Returns-to-go: the reward sum from each step to its episode's end (suffix sums, minus the episode end's).
        suffix = np.append(np.cumsum(rewards[::-1])[::-1], 0.0)
        episode_of = np.searchsorted(starts, np.arange(len(data)), side="right") - 1
        self.returns_to_go = (suffix[:-1] - suffix[ends[episode_of]]).astype(np.float32)
        self.timestep = (np.arange(len(data)) - data.episode_start).astype(np.int64)
        # A task's last episode may be cut off by the end of its data: its return is not an episode's, so it is
        # never ranked among the prompts nor sets the best return (it still trains, as every transition does).
        finished = np.logical_or(data.terminated, data.truncated)[ends - 1]
        self.prompt, self.train = [], []
        for k in range(data.n_tasks):
            episodes = np.flatnonzero(self.task == k)
            ranked = episodes[finished[episodes]]
            if len(ranked) < n_prompt or len(episodes) <= n_prompt:
                raise ValueError(
                    f"Task {data.task_indices[k]} has {len(ranked)} finished episode(s) of {len(episodes)}: "
                    f"Prompt-DT takes its {n_prompt} best finished ones as prompts and trains on the others; "
                    "collect more transitions per task."
                )
            best = ranked[np.argsort(-returns[ranked], kind="stable")[:n_prompt]]
            self.prompt.append(best)
            self.train.append(np.setdiff1d(episodes, best))
        self.best_return = float(returns[finished].max())

    def segments(self, episodes: np.ndarray, ends: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
        """:return: transition indices ``(B, length)`` of the ``length`` steps ending at each episode's step
        ``ends`` (clipped at the episode's start), and which of them are real."""
        positions = ends[:, None] - length + 1 + np.arange(length)[None, :]
        real = positions >= 0
        return self.start[episodes][:, None] + np.maximum(positions, 0), real


class PromptDT(OfflineAlgorithm):
    """Prompt-DT, trained offline from one dataset per training task.

    :param policy: ``"MlpPolicy"`` or a :class:`PromptDTPolicy` subclass
    :param env: optional: only its spaces are used
    :param dataset: a folder written by ``sb3-dora collect``, or a :class:`~sb3_dora.data.MultiTaskDataset`
    :param context_len: ``K``, steps per training sequence and online context (reference: 20)
    :param prompt_len: ``H``, steps of a prompt (8, the paper's history length)
    :param n_prompt_trajectories: each task's best episodes kept as prompts, out of training (the paper: 5)
    :param batch_size_per_task: sequences per task per step (reference: 16)
    :param learning_rate: AdamW learning rate (1e-4)
    :param weight_decay: AdamW weight decay (1e-4)
    :param warmup_steps: steps of the learning rate's linear warm-up (10,000)
    :param max_grad_norm: gradient norm clipping (0.25)
    :param return_scale: returns-to-go are divided by it (None: the data's best episode return; the reference
        uses a fixed scale per env)
    :param target_return: the return-to-go an online episode starts with (None: the data's best episode return)
    :param reward_lr: Adam learning rate of the reward model
    :param reward_batch_size: transitions per reward-model step
    :param precision: ``"float32"`` or ``"bfloat16"`` (mixed precision of the forward passes; warned of where the
        device has no bfloat16 matmul in hardware, as DORA's)
    :param checkpoint_every_steps: with ``learn(checkpoint_path=...)``, steps between two checkpoints
    :param checkpoint_every_minutes: with ``learn(checkpoint_path=...)``, minutes between two checkpoints
    :param policy_kwargs: sizes of the model (``hidden``, ``n_layers``, ``n_heads``, ``inner``, ``dropout``,
        ``reward_net_arch``)
    :param tensorboard_log: folder of TensorBoard logs, or None
    :param verbose: 0 silent, 1 info
    :param seed: seed of torch, numpy and the batch sampling
    :param device: ``"auto"`` uses a GPU when there is one
    :param _init_setup_model: build the networks now (False when loading)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": PromptDTPolicy}
    policy: PromptDTPolicy
    #: Prompt-DT has no context encoder: no z, no encoder diagnostics.
    latent_dim: ClassVar[int] = 0
    observe_task: ClassVar[bool] = False

    def __init__(
        self,
        policy: str | type[PromptDTPolicy] = "MlpPolicy",
        env: GymEnv | str | None = None,
        dataset: str | os.PathLike | MultiTaskDataset | None = None,
        context_len: int = 20,
        prompt_len: int = 8,
        n_prompt_trajectories: int = 5,
        batch_size_per_task: int = 16,
        learning_rate: float = 1e-4,
        weight_decay: float = 1e-4,
        warmup_steps: int = 10_000,
        max_grad_norm: float = 0.25,
        return_scale: float | None = None,
        target_return: float | None = None,
        reward_lr: float = 1e-3,
        reward_batch_size: int = 256,
        precision: str = "float32",
        checkpoint_every_steps: int | None = CHECKPOINT_EVERY_STEPS,
        checkpoint_every_minutes: float | None = CHECKPOINT_EVERY_MINUTES,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            supported_action_spaces=(spaces.Box,),
        )
        check_precision(precision, self.device)
        self.context_len, self.prompt_len = int(context_len), int(prompt_len)
        self.history_len = self.prompt_len  # what the pipeline's evaluation asks of every method
        self.n_prompt_trajectories = int(n_prompt_trajectories)
        self.batch_size_per_task = int(batch_size_per_task)
        self.weight_decay, self.warmup_steps, self.max_grad_norm = weight_decay, int(warmup_steps), max_grad_norm
        self.return_scale, self.target_return = return_scale, target_return
        self.reward_lr, self.reward_batch_size = reward_lr, int(reward_batch_size)
        self.precision = precision
        self.checkpoint_every_steps = checkpoint_every_steps
        self.checkpoint_every_minutes = checkpoint_every_minutes
        self._init_training_state()
        self.dataset: MultiTaskDataset | None = None
        self._episodes: _Episodes | None = None
        if not _init_setup_model:
            return
        if dataset is not None:
            self.set_dataset(dataset)
        elif self.env is None:
            raise ValueError("PromptDT needs a dataset (a folder written by `sb3-dora collect`) or at least an env.")
        self._setup_model()

    def set_dataset(self, dataset: str | os.PathLike | MultiTaskDataset) -> None:
        """Attach the offline data (also after :meth:`load`, to train further).

        :raises ValueError: if its spaces differ from the model's, or a task has too few episodes
        """
        if not isinstance(dataset, MultiTaskDataset):
            dataset = MultiTaskDataset.load(dataset, history_len=self.prompt_len)
        for name in ("observation_space", "action_space"):
            ours = getattr(self, name, None)
            if ours is not None and ours != getattr(dataset, name):
                raise ValueError(f"The dataset's {name} {getattr(dataset, name)} differs from the model's {ours}.")
        self.observation_space, self.action_space = dataset.observation_space, dataset.action_space
        self.dataset = dataset
        self._episodes = _Episodes(dataset, self.n_prompt_trajectories)

    def _setup_model(self) -> None:
        self.set_random_seed(self.seed)
        self._rng = np.random.default_rng(self.seed)
        kwargs = {"max_timestep": nonstationary_envs.MAX_EPISODE_STEPS, **self.policy_kwargs}
        self.policy = self.policy_class(
            self.observation_space, self.action_space, self.context_len, self.prompt_len, **kwargs
        )
        self.policy = self.policy.to(self.device)
        if self._episodes is not None and self.num_timesteps == 0:  # a fresh model: the data's statistics
            data = self.dataset
            self.policy.state_mean.copy_(th.as_tensor(data.observations.mean(axis=0)))
            self.policy.state_std.copy_(th.as_tensor(data.observations.std(axis=0) + 1e-6))
            best = self._episodes.best_return
            self.policy.return_scale.fill_(float(self.return_scale or max(abs(best), 1.0)))
            self.policy.target_return.fill_(float(best if self.target_return is None else self.target_return))
        self.optimizer = fused_adam(
            self.policy.transformer.parameters(),
            self.device,
            th.optim.AdamW,
            lr=self.learning_rate,
            weight_decay=self.weight_decay,
        )
        # Linear warm-up, counted from the model's step (a loaded model's scheduler starts at its num_timesteps).
        warmup, done = max(self.warmup_steps, 1), self.num_timesteps
        self.lr_scheduler = th.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda step: min((step + done + 1) / warmup, 1.0)
        )
        self.reward_optimizer = fused_adam(self.policy.reward_model.parameters(), self.device, lr=self.reward_lr)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "dataset", "_episodes", "_rng", "lr_scheduler"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "optimizer", "reward_optimizer"], []

    # -------------------------------------------------------------------------------------------- learning

    def _batch(self) -> tuple[Steps, Steps, th.Tensor]:
        """:return: prompts and sequences of every task, and the sequences' real actions ``(B, K, |A|)``."""
        episodes, data, rng = self._episodes, self.dataset, self._rng
        seq_eps, seq_ends, prompt_eps, prompt_ends = [], [], [], []
        for train, prompt in zip(episodes.train, episodes.prompt, strict=True):
            lengths = episodes.length[train]
            chosen = rng.choice(train, size=self.batch_size_per_task, p=lengths / lengths.sum())
            starts = rng.integers(episodes.length[chosen])
            seq_eps.append(chosen)
            seq_ends.append(np.minimum(starts + self.context_len, episodes.length[chosen]) - 1)
            shown = rng.choice(prompt, size=self.batch_size_per_task)
            prompt_eps.append(shown)
            prompt_ends.append(rng.integers(episodes.length[shown]))

        def steps(eps: list[np.ndarray], ends: list[np.ndarray], length: int) -> Steps:
            idx, real = episodes.segments(np.concatenate(eps), np.concatenate(ends), length)
            actions = self.policy.scale_action(data.actions[idx]).astype(np.float32)
            parts = {
                "states": data.observations[idx],
                "actions": np.where(real[..., None], actions, 0.0).astype(np.float32),
                "returns_to_go": np.where(real, episodes.returns_to_go[idx], 0.0).astype(np.float32),
                "timesteps": np.where(real, episodes.timestep[idx], 0),
                "mask": real,
            }
            parts["states"] = np.where(real[..., None], parts["states"], 0.0).astype(np.float32)
            return Steps({k: upload(v, self.device) for k, v in parts.items()})

        sequence = steps(seq_eps, seq_ends, self.context_len)
        return steps(prompt_eps, prompt_ends, self.prompt_len), sequence, sequence["actions"]

    def _train_step(self) -> dict[str, th.Tensor]:
        """One gradient step of the transformer (action MSE) and one of the reward model."""
        self.policy.set_training_mode(True)
        prompt, sequence, target = self._batch()
        with self._autocast():
            predicted = self.policy.actions(prompt, sequence)
        real = sequence["mask"].unsqueeze(-1).float()
        action_loss = ((predicted - target).square() * real).sum() / (real.sum() * target.shape[-1])
        self.optimizer.zero_grad(set_to_none=True)
        action_loss.backward()
        th.nn.utils.clip_grad_norm_(self.policy.transformer.parameters(), self.max_grad_norm)
        self.optimizer.step()
        self.lr_scheduler.step()

        t = self._rng.integers(len(self.dataset), size=self.reward_batch_size)
        data = self.dataset
        batch = [
            upload(x, self.device)
            for x in (
                data.observations[t],
                self.policy.scale_action(data.actions[t]).astype(np.float32),
                data.next_observations[t],
            )
        ]
        with self._autocast():
            reward_loss = (self.policy.reward(*batch) - upload(data.rewards[t], self.device)).square().mean()
        self.reward_optimizer.zero_grad(set_to_none=True)
        reward_loss.backward()
        self.reward_optimizer.step()
        self.policy.set_training_mode(False)
        return {"action_loss": action_loss.detach(), "reward_loss": reward_loss.detach()}

    def learn(
        self: SelfPromptDT,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "PromptDT",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        checkpoint_path: str | os.PathLike | None = None,
        on_checkpoint: Any = None,
    ) -> SelfPromptDT:
        """Train for ``total_timesteps`` gradient steps (``num_timesteps`` counts them).

        A saved model (every save is a checkpoint) goes on where it was saved with
        ``learn(remaining, reset_num_timesteps=False)``.

        :param total_timesteps: gradient steps
        :param callback: SB3 callback(s), called after every step
        :param log_interval: steps between two dumps of the losses (``train/action_loss``, ``train/reward_loss``)
        :param tb_log_name: the TensorBoard run's name
        :param reset_num_timesteps: start the step count at zero
        :param progress_bar: show a progress bar
        :param checkpoint_path: write checkpoints to this ``.zip`` (see ``DORA.learn``)
        :param on_checkpoint: called with the checkpoint's path after each checkpoint is written
        :return: the trained model
        """
        if self.dataset is None:
            raise ValueError("No dataset: pass dataset= to PromptDT(...) or call model.set_dataset(path) first.")
        total_timesteps, callback = self._setup_offline_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        self._restore_random_state()
        checkpointer = self._checkpointer(checkpoint_path, on_checkpoint)
        with checkpointer if checkpointer is not None else nullcontext():
            callback.on_training_start(locals(), globals())
            while self.num_timesteps < total_timesteps:
                self._accumulate(self._train_step())
                self.num_timesteps += 1
                self._n_updates += 1
                callback.update_locals(locals())
                if not callback.on_step():
                    break
                if log_interval > 0 and self.num_timesteps % log_interval == 0:
                    self._dump("train")
                if checkpointer is not None:
                    checkpointer.after_step(f"Prompt-DT step {self.num_timesteps}")
            if self._log_count:
                self._dump("train")
        callback.on_training_end()
        return self

    def _stage(self) -> tuple[str, int]:
        return "Prompt-DT", self.num_timesteps

    def predict(
        self,
        observation: np.ndarray,
        state: PromptDTState | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, PromptDTState]:
        """Act online with sb3-contrib RecurrentPPO's contract (see :meth:`PromptDTPolicy.predict`)."""
        return self.policy.predict(observation, state, episode_start, deterministic)
