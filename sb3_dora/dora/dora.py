"""DORA: debiased offline representation learning for fast online adaptation (ICML 2024), as an SB3 algorithm.

Training is offline and in two stages (paper, Algorithm 1):

1. the context encoder is trained for ``encoder_steps`` on H-windows (a task drawn uniformly, then a window
   uniformly within it) with its representation loss, ``L_dist + beta * L_debias`` for :class:`DoraEncoder`;
2. the encoder is frozen, every transition is labelled once with ``z_t`` (window ending at ``s_t``) and
   ``z_{t+1}`` (window ending at ``s_{t+1}``) in one batched pass, and ``total_timesteps`` gradient steps of
   the offline learner train the actor on ``[s, z]`` and the critics on ``[s, z, a]``: contextual CQL by
   default (the paper's), each learner one module of :mod:`sb3_dora.learners` (``DORA(learner=...)``).

Why one module of this length: the class is SB3's contract (constructor, ``learn``, ``save``/``load``, the
checkpoints' state) for both stages, plus the translation of earlier argument forms; its maths lives in the
encoders and the learners.
"""

from __future__ import annotations

import inspect
import io
import math
import os
import warnings
from collections.abc import Callable, Iterable, Mapping
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.utils import configure_logger
from tqdm.auto import tqdm

from sb3_dora.checkpoint import CHECKPOINT_EVERY_MINUTES, CHECKPOINT_EVERY_STEPS, Checkpointer, on_cpu
from sb3_dora.config import check_number, move_arguments
from sb3_dora.data.dataset import MultiTaskDataset
from sb3_dora.dora.policies import DoraPolicy, DoraState
from sb3_dora.encoders.base import resolve_encoder_class
from sb3_dora.encoders.dora import DoraEncoder
from sb3_dora.kernels.optim import fused_adam
from sb3_dora.learners import MOVED_LEARNER_ARGUMENTS, Batch, make_learner, upgrade_learner_arguments
from sb3_dora.offline import OfflineAlgorithm, check_precision, upload

SelfDORA = TypeVar("SelfDORA", bound="DORA")

#: Transitions labelled with z per batched encoder pass (bounded memory for large datasets).
LABEL_CHUNK = 8192
#: The DORA authors' encoder buffer holds this many transitions before the first encoder step.
AUTHORS_BUFFER_START = 20_000


class DORA(OfflineAlgorithm):
    """DORA, trained offline from one dataset per training task.

    Where the hyperparameters live: the representation loss's (``beta``, ``distortion_alpha``, ``ema_lambda``,
    ``latent_std``) are DORA's own arguments, the paper's names as the configs write them (the ``dora-nodebias``
    method is ``beta: 0.0``), and DORA hands them to its encoder when that is a
    :class:`~sb3_dora.encoders.DoraEncoder` (or a subclass); ``context_encoder_kwargs`` does not hold them. They
    are not kept in ``context_encoder_kwargs`` because a config's shared settings reach every method, and the
    baselines' encoders (ESCP, FOCAL, CORRO, none) take none of them: as DORA's arguments they reach only the
    encoder that has them. The offline learner's hyperparameters are its ``learner_kwargs``, CQL's included
    (``cql_weight``, ``cql_temperature``, ``cql_n_actions``, ``authors_cql_logsumexp``): a learner is built from
    them alone, and uses of DORA only what :class:`~sb3_dora.learners.base.LearnerHost` names.

    Earlier forms still load and train on: a zip saved when CQL's four were DORA's attributes is translated on
    :meth:`load`; DORA still takes ``cql_*=...`` and ``context_encoder_kwargs`` holding ``beta``, ``alpha``,
    ``ema_lambda`` or ``latent_std``, with a ``DeprecationWarning``, and refuses a value given in both places that
    differs; :func:`upgrade_dora_arguments` does the same for a dict of arguments (a config, a run's settings).

    :param policy: ``"MlpPolicy"`` or a :class:`DoraPolicy` subclass
    :param env: optional: only its spaces are used (they must match the dataset's), and it is the default env of
        evaluation callbacks
    :param dataset: a folder written by ``sb3-dora collect``, or a :class:`~sb3_dora.data.MultiTaskDataset`
        (not needed to load a saved model or to predict)
    :param history_len: ``H``, transitions in the context window (paper: 8)
    :param latent_dim: size of ``z`` (paper: 2)
    :param beta: weight of the debias loss (paper Table 4: 0.2 for Cheetah- and Hopper-gravity, else 1.0)
    :param distortion_alpha: kernel width ``alpha`` of the distortion loss (not given by the paper)
    :param ema_lambda: rate ``lambda`` of the moving-average task representations (not given by the paper)
    :param latent_std: fixed standard deviation of ``p_phi(z | tau)`` (scales the debias KL)
    :param encoder_lr: Adam learning rate of the encoder (paper: 3e-4)
    :param encoder_batch_size: windows per encoder step (paper: 256)
    :param encoder_steps: encoder gradient steps, run once by the first ``learn`` (paper: 2,000,000; 400,000
        for Pendulum-gravity)
    :param actor_lr: Adam learning rate of the actor (OfflineRL-Kit CQL: 1e-4)
    :param critic_lr: Adam learning rate of the critics (3e-4)
    :param ent_coef_lr: Adam learning rate of the entropy coefficient (1e-4)
    :param batch_size: transitions per CQL step (256)
    :param gamma: discount factor (0.99)
    :param tau: soft update rate of the target critics (0.005)
    :param cql_weight: deprecated, CQL's: ``learner_kwargs=dict(cql_weight=...)`` (:class:`~sb3_dora.learners.CQL`)
    :param cql_temperature: deprecated, CQL's: ``learner_kwargs=dict(cql_temperature=...)``
    :param cql_n_actions: deprecated, CQL's: ``learner_kwargs=dict(cql_n_actions=...)``
    :param target_entropy: target of the automatic entropy coefficient, ``"auto"`` for ``-|A|``
    :param critic_task_mean_noise: the authors' code variant (off by default, None): condition the critics on
        the per-task mean ``z`` plus Gaussian noise of this standard deviation (authors: 0.005) instead of the
        transition's own ``z``
    :param encoder_max_grad_norm: clip the encoder's gradient norm at this value before each step (None: no
        clipping; the authors' code: 1.0)
    :param authors_growing_buffer: the authors' code variant (off by default): at encoder step ``k`` the windows
        are drawn uniformly from the first ``20,000 + k`` transitions of
        :meth:`~sb3_dora.data.MultiTaskDataset.replay_order` (whole episodes, round-robin over the tasks): their
        encoder buffer starts with 20,000 transitions and receives one more per update
    :param authors_cql_logsumexp: deprecated, CQL's: ``learner_kwargs=dict(authors_cql_logsumexp=True)``
    :param checkpoint_every_steps: with ``learn(checkpoint_path=...)``, gradient steps between two checkpoints
        (None: none by count)
    :param checkpoint_every_minutes: with ``learn(checkpoint_path=...)``, minutes between two checkpoints
        (None: none by time)
    :param learner: the offline learner of stage 2, a name of :data:`sb3_dora.learners.LEARNERS`: ``"cql"``
        (the paper's, default), ``"edac"`` or ``"combo"`` (its Table 7)
    :param learner_kwargs: the learner's own hyperparameters: see :class:`~sb3_dora.learners.CQL` (``cql_weight``,
        ``cql_temperature``, ``cql_n_actions``, ``authors_cql_logsumexp``), :class:`~sb3_dora.learners.EDAC` and
        :class:`~sb3_dora.learners.COMBO`
    :param precision: ``"float32"`` or ``"bfloat16"``: mixed precision of both training stages on CPU and CUDA
        (``torch.autocast``): the matmul-heavy forward passes (and so their backward passes) in bfloat16; the
        master weights, optimizer states, losses, logsumexp, log-probabilities, task means and targets in
        float32. Prediction and the labelling of the data always run in float32, and a saved model is float32.
        bfloat16 on a device without a bfloat16 matmul in hardware (a CPU without AMX or AVX-512 BF16, a GPU
        below compute capability 8.0) is emulated and slower: a ``UserWarning`` says so.
    :param torch_compile: ``torch.compile`` the critics' forward passes in the CQL stage, where it spends most of
        its time (fused elementwise kernels around the matmuls; compiling costs tens of seconds at the first
        steps, see docs/performance.md for when it pays). Prediction is never compiled.
    :param observe_task: train and act on observations with the true task parameter ``u`` appended (the
        ``oracle`` reference row, with ``latent_dim=0`` and :class:`~sb3_dora.encoders.NoContextEncoder`): the
        dataset's observations get their task's ``u``, and evaluation makes its envs with ``observe_task=True``
    :param policy_kwargs: keyword arguments of the policy: ``net_arch``, ``activation_fn``, ``n_critics``,
        ``context_encoder_class``, ``context_encoder_kwargs`` (a DoraEncoder's without the four above)
    :param tensorboard_log: folder of TensorBoard logs, or None
    :param verbose: 0 silent, 1 info
    :param seed: seed of torch, numpy and the dataset sampling
    :param device: ``"auto"`` uses a GPU when there is one
    :param _init_setup_model: build the networks now (False when loading)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": DoraPolicy}
    policy: DoraPolicy

    def __init__(
        self,
        policy: str | type[DoraPolicy] = "MlpPolicy",
        env: GymEnv | str | None = None,
        dataset: str | os.PathLike | MultiTaskDataset | None = None,
        history_len: int = 8,
        latent_dim: int = 2,
        beta: float = 1.0,
        distortion_alpha: float = 0.1,
        ema_lambda: float = 0.1,
        latent_std: float = 0.5,
        encoder_lr: float = 3e-4,
        encoder_batch_size: int = 256,
        encoder_steps: int = 2_000_000,
        actor_lr: float = 1e-4,
        critic_lr: float = 3e-4,
        ent_coef_lr: float = 1e-4,
        batch_size: int = 256,
        gamma: float = 0.99,
        tau: float = 0.005,
        cql_weight: float | None = None,
        cql_temperature: float | None = None,
        cql_n_actions: int | None = None,
        target_entropy: str | float = "auto",
        critic_task_mean_noise: float | None = None,
        encoder_max_grad_norm: float | None = None,
        authors_growing_buffer: bool = False,
        authors_cql_logsumexp: bool | None = None,
        observe_task: bool = False,
        learner: str = "cql",
        learner_kwargs: dict[str, Any] | None = None,
        precision: str = "float32",
        torch_compile: bool = False,
        checkpoint_every_steps: int | None = CHECKPOINT_EVERY_STEPS,
        checkpoint_every_minutes: float | None = CHECKPOINT_EVERY_MINUTES,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        # The earlier forms (see the class docstring), translated first: the policy_kwargs that SB3 stores, and
        # the learner_kwargs, are today's.
        former = dict(
            cql_weight=cql_weight,
            cql_temperature=cql_temperature,
            cql_n_actions=cql_n_actions,
            authors_cql_logsumexp=authors_cql_logsumexp,
        )
        learner_kwargs = upgrade_learner_arguments(
            {
                "learner": learner,
                "learner_kwargs": learner_kwargs,
                **{k: v for k, v in former.items() if v is not None},
            },
            stacklevel=2,
        ).get("learner_kwargs")
        encoder = dict(beta=beta, distortion_alpha=distortion_alpha, ema_lambda=ema_lambda, latent_std=latent_std)
        defaults = inspect.signature(DORA.__init__).parameters
        # A value left at its default counts as not given: the encoder's then wins, as it always did.
        given = {k: v for k, v in encoder.items() if v != defaults[k].default}
        upgraded = upgrade_encoder_arguments({**given, "policy_kwargs": policy_kwargs}, stacklevel=2)
        policy_kwargs = upgraded["policy_kwargs"]
        beta, distortion_alpha, ema_lambda, latent_std = (upgraded.get(k, v) for k, v in encoder.items())
        super().__init__(
            policy,
            env,
            learning_rate=critic_lr,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            supported_action_spaces=(spaces.Box,),
        )
        _check_hyperparameters(
            history_len=history_len,
            latent_dim=latent_dim,
            encoder_batch_size=encoder_batch_size,
            encoder_steps=encoder_steps,
            batch_size=batch_size,
            beta=beta,
            distortion_alpha=distortion_alpha,
            ema_lambda=ema_lambda,
            latent_std=latent_std,
            encoder_lr=encoder_lr,
            actor_lr=actor_lr,
            critic_lr=critic_lr,
            ent_coef_lr=ent_coef_lr,
            gamma=gamma,
            tau=tau,
        )
        self.history_len = int(history_len)
        self.latent_dim = int(latent_dim)
        self.beta = beta
        self.distortion_alpha = distortion_alpha
        self.ema_lambda = ema_lambda
        self.latent_std = latent_std
        self.encoder_lr = encoder_lr
        self.encoder_batch_size = int(encoder_batch_size)
        self.encoder_steps = int(encoder_steps)
        self.actor_lr = actor_lr
        self.critic_lr = critic_lr
        self.ent_coef_lr = ent_coef_lr
        self.batch_size = int(batch_size)
        self.gamma = gamma
        self.tau = tau
        self.target_entropy = target_entropy
        self.critic_task_mean_noise = critic_task_mean_noise
        self.encoder_max_grad_norm = encoder_max_grad_norm
        self.authors_growing_buffer = bool(authors_growing_buffer)
        self.observe_task = bool(observe_task)
        self.learner = learner
        self.learner_kwargs = dict(learner_kwargs or {})
        self._learner = make_learner(self.learner, self.learner_kwargs)  # bad names fail here, before any work
        check_precision(precision, self.device)
        self.precision = precision
        self.torch_compile = bool(torch_compile)
        self._compiled_critics: tuple[Any, Any] | None = None
        self.checkpoint_every_steps = checkpoint_every_steps
        self.checkpoint_every_minutes = checkpoint_every_minutes
        self.encoder_trained = False
        self.encoder_steps_done = 0
        # Training state that a save carries (see save): the logged sums since the last dump, the dumps made,
        # and, in a loaded model only, the random states and the encoder stage's buffers to restore.
        self._init_training_state()
        self._encoder_state: dict[str, Any] | None = None
        self._encoder_setup_state: dict[str, Any] | None = None  # a checkpoint's unfinished encoder setup_data
        self._learner_setup_state: dict[str, Any] | None = None  # a checkpoint's unfinished learner setup
        self.dataset: MultiTaskDataset | None = None
        self._labels: dict[str, th.Tensor] | None = None
        if not _init_setup_model:
            return  # DORA.load fills in the rest
        if dataset is not None:
            self.set_dataset(dataset)
        elif self.env is None:
            raise ValueError("DORA needs a dataset (a folder written by `sb3-dora collect`) or at least an env.")
        self._setup_model()

    # ----------------------------------------------------------------------------------------------- setup

    def set_dataset(self, dataset: str | os.PathLike | MultiTaskDataset) -> None:
        """Attach the offline data (also after :meth:`load`, to train further).

        :param dataset: a collected folder, a family's Minari namespace (``"sb3-dora/cheetah-gravity"``) or a
            :class:`MultiTaskDataset`
        :raises ValueError: if its spaces differ from the env's or the model's
        """
        if isinstance(dataset, MultiTaskDataset):
            if (dataset.history_len, dataset.observe_task) != (self.history_len, self.observe_task):
                dataset = MultiTaskDataset(dataset.tasks, self.history_len, observe_task=self.observe_task)
        else:
            dataset = MultiTaskDataset.load(dataset, history_len=self.history_len, observe_task=self.observe_task)
        for name in ("observation_space", "action_space"):
            ours = getattr(self, name, None)
            theirs = getattr(dataset, name)
            if ours is not None and ours != theirs:
                source = "env" if self.env is not None else "model"
                raise ValueError(
                    f"The dataset's {name} {theirs} differs from the {source}'s {ours}: the data come from "
                    f"{dataset.env_id}; use an env and data of the same family."
                )
        self.observation_space = dataset.observation_space
        self.action_space = dataset.action_space
        self.dataset = dataset
        self._labels = None

    def _upgrade_saved_arguments(self) -> None:
        """Translate the attributes of a model saved in an earlier form (:meth:`load` sets them before
        :meth:`_setup_model`): CQL's hyperparameters as DORA's own attributes move into ``learner_kwargs``, and a
        DoraEncoder's ``beta``, ``alpha``, ``ema_lambda``, ``latent_std`` in ``context_encoder_kwargs`` become
        DORA's (there they won over DORA's own, so they do here). Silent: the file is what it is, and the next
        save writes today's form."""
        moved = {key: self.__dict__.pop(key) for key in MOVED_LEARNER_ARGUMENTS if key in self.__dict__}
        if moved:
            given = {"learner": self.learner, "learner_kwargs": self.learner_kwargs, **moved}
            self.learner_kwargs = dict(upgrade_learner_arguments(given, warn=False).get("learner_kwargs") or {})
        upgraded = upgrade_encoder_arguments({"policy_kwargs": self.policy_kwargs}, warn=False)
        self.policy_kwargs = upgraded.pop("policy_kwargs")
        for key, value in upgraded.items():  # only the encoder's values: none of DORA's own was passed
            setattr(self, key, value)

    def _setup_model(self) -> None:
        self._upgrade_saved_arguments()
        self._compiled_critics = None  # compiled again around the new networks
        self._learner = make_learner(self.learner, self.learner_kwargs)
        self.set_random_seed(self.seed)
        self._rng = np.random.default_rng(self.seed)
        policy_kwargs = dict(self.policy_kwargs)
        encoder_class = resolve_encoder_class(policy_kwargs.get("context_encoder_class", DoraEncoder))
        if issubclass(encoder_class, DoraEncoder):
            # DORA's own hyperparameters reach its encoder (context_encoder_kwargs never holds them: __init__ and
            # _upgrade_saved_arguments moved any there to DORA's).
            encoder_kwargs = dict(policy_kwargs.get("context_encoder_kwargs") or {})
            encoder_kwargs.update({name: getattr(self, own) for own, name in ENCODER_ARGUMENTS.items()})
            policy_kwargs["context_encoder_kwargs"] = encoder_kwargs
        for key, value in self._learner.policy_kwargs().items():  # EDAC's ensemble size
            if key in policy_kwargs and policy_kwargs[key] != value:
                raise ValueError(
                    f"policy_kwargs {key}={policy_kwargs[key]!r} contradicts learner {self.learner!r}'s {value!r}: "
                    f"set it in learner_kwargs only."
                )
            policy_kwargs[key] = value
        self.policy = self.policy_class(
            self.observation_space,
            self.action_space,
            history_len=self.history_len,
            latent_dim=self.latent_dim,
            **policy_kwargs,
        ).to(self.device)
        self._learner.init_networks(self)  # a loaded model's weights then replace these
        if self.encoder_trained:  # a loaded model: its encoder stays frozen
            self.policy.context_encoder.requires_grad_(False)
        encoder_parameters = list(self.policy.context_encoder.parameters())
        # An encoder without parameters (no context) has nothing to optimise.
        self.encoder_optimizer = self._adam(encoder_parameters, self.encoder_lr) if encoder_parameters else None
        self.actor_optimizer = self._adam(self.policy.actor.parameters(), self.actor_lr)
        self.critic_optimizer = self._adam(self.policy.critic.parameters(), self.critic_lr)
        self.log_ent_coef = th.zeros(1, device=self.device, requires_grad=True)
        self.ent_coef_optimizer = self._adam([self.log_ent_coef], self.ent_coef_lr)
        act_dim = int(np.prod(self.action_space.shape))
        self._target_entropy = -float(act_dim) if self.target_entropy == "auto" else float(self.target_entropy)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "dataset", "_labels", "_rng", "_compiled_critics", "_learner"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        optimizers = ["actor_optimizer", "critic_optimizer", "ent_coef_optimizer"]
        if self.encoder_optimizer is not None:
            optimizers.insert(0, "encoder_optimizer")
        return ["policy", *self._learner.modules(), *optimizers], ["log_ent_coef"]

    def __getattr__(self, name: str) -> Any:
        # Called only when the ordinary lookup fails. The learner's own modules (COMBO's dynamics) read as the
        # model's attributes of their names: SB3's save and load find them so (as ``dynamics.pth``, the file a
        # model held when the modules were its attributes), and so does ``model.dynamics``.
        learner = self.__dict__.get("_learner")
        if learner is not None and not name.startswith("__"):
            modules = learner.modules()
            if name in modules:
                return modules[name]
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    # --------------------------------------------------------------------- what a learner uses (LearnerHost)

    def autocast(self) -> AbstractContextManager:
        """The mixed-precision context of the training's forward passes: bfloat16 matmuls with
        ``precision="bfloat16"``, else float32 (see ``precision``)."""
        return self._autocast()

    @property
    def rng(self) -> np.random.Generator:
        """The numpy generator of every draw of the training (batches, windows, COMBO's rollouts and fit); a save
        carries its state."""
        return self._rng

    @property
    def resolved_target_entropy(self) -> float:
        """The target of the automatic entropy coefficient: ``-|A|`` for ``target_entropy="auto"``."""
        return self._target_entropy

    def critics(self) -> tuple[Any, Any]:
        """The critic and its target as the offline step calls them: compiled with ``torch_compile`` (once)."""
        if self._compiled_critics is None:
            critic, target = self.policy.critic, self.policy.critic_target
            self._compiled_critics = (
                (th.compile(critic), th.compile(target)) if self.torch_compile else (critic, target)
            )
        return self._compiled_critics

    def critic_context(self, labels: dict[str, th.Tensor], idx: th.Tensor, key: str) -> th.Tensor:
        """The ``z`` the critics see for the labelled transitions ``idx``: ``labels[key][idx]`` (``key`` ``"z"`` or
        ``"z_next"``), or with ``critic_task_mean_noise`` their task's mean ``z`` plus Gaussian noise."""
        if self.critic_task_mean_noise is None:
            return labels[key][idx]
        mean = labels["task_mean_z"][labels["task_ids"][idx]]
        return mean + self.critic_task_mean_noise * th.randn_like(mean)

    def pop_learner_setup_state(self) -> dict[str, Any] | None:
        """
        :return: what the checkpoint this model was loaded from carried of the learner's unfinished setup
            (COMBO's dynamics fit), once: later calls return None
        """
        state, self._learner_setup_state = self._learner_setup_state, None
        return state

    # -------------------------------------------------------------------------------------------- learning

    def learn(
        self: SelfDORA,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "DORA",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        checkpoint_path: str | os.PathLike | None = None,
        on_checkpoint: Callable[[Path], None] | None = None,
    ) -> SelfDORA:
        """Train the encoder (once, ``encoder_steps``), freeze it, label the data, then run CQL.

        A model loaded from a checkpoint (or any saved model) goes on exactly where it was saved: an unfinished
        encoder stage resumes at its step, an unfinished fit before a stage (CORRO's CVAE, COMBO's dynamics) at
        its step, and ``learn(remaining, reset_num_timesteps=False)`` runs the CQL steps that remain (SB3's
        convention: ``total_timesteps`` more steps), with the random states, optimizers and logged sums as they
        were; on CPU the result equals an uninterrupted training's bit for bit.

        :param total_timesteps: CQL gradient steps (``num_timesteps`` counts them)
        :param callback: SB3 callback(s), called after every CQL gradient step
        :param log_interval: gradient steps between two dumps of the logged losses
        :param tb_log_name: the TensorBoard run's name
        :param reset_num_timesteps: start the step count at zero
        :param progress_bar: show progress bars for both stages
        :param checkpoint_path: write checkpoints of both stages to this ``.zip`` every
            ``checkpoint_every_steps`` gradient steps (the fits' before a stage included) or
            ``checkpoint_every_minutes``, at the end of the encoder stage, and on Ctrl-C or SIGTERM, which then stop
            the training (:mod:`sb3_dora.checkpoint`)
        :param on_checkpoint: called with the checkpoint's path after each checkpoint is written
        :return: the trained model
        :raises ValueError: without a dataset; FloatingPointError when a loss becomes NaN or infinite;
            :class:`~sb3_dora.checkpoint.TrainingInterrupted` after Ctrl-C or SIGTERM with a checkpoint path
        """
        if self.dataset is None:
            raise ValueError("No dataset: pass dataset= to DORA(...) or call model.set_dataset(path) first.")
        total_timesteps, callback = self._setup_offline_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        self._restore_random_state()
        checkpointer = self._checkpointer(checkpoint_path, on_checkpoint)
        with checkpointer if checkpointer is not None else nullcontext():
            callback.on_training_start(locals(), globals())
            if not self.encoder_trained:
                self.train_encoder(
                    self.encoder_steps, log_interval=log_interval, progress_bar=progress_bar, _checkpointer=checkpointer
                )
                if checkpointer is not None:
                    checkpointer.write()  # the encoder stage's result, kept on its own
            if self._labels is None:
                self._labels = self._label_transitions()
            after_step = None if checkpointer is None else checkpointer.after_step
            if self._learner.setup(self, self._labels, after_step=after_step) and checkpointer is not None:
                checkpointer.write()  # e.g. COMBO's trained dynamics: never trained twice
            while self.num_timesteps < total_timesteps:
                logs = self._offline_step(self._labels)
                self.num_timesteps += 1
                self._n_updates += 1
                self._accumulate(logs)
                callback.update_locals(locals())
                if not callback.on_step():
                    break
                if log_interval > 0 and self.num_timesteps % log_interval == 0:
                    self._dump("train")
                if checkpointer is not None:
                    checkpointer.after_step(f"{self._stage()[0]} step {self.num_timesteps}")
            if self._log_count:
                self._dump("train")
        callback.on_training_end()
        return self

    def _stage(self) -> tuple[str, int]:
        if self.encoder_trained:
            return self.learner.upper(), self.num_timesteps
        return "encoder", self.encoder_steps_done

    def train_encoder(
        self,
        steps: int,
        log_interval: int = 1000,
        progress_bar: bool = False,
        _checkpointer: Checkpointer | None = None,
    ) -> None:
        """Stage 1: train the context encoder with its representation loss up to ``steps`` steps, then freeze it.

        The encoder's :meth:`~sb3_dora.encoders.ContextEncoder.setup_data` runs first (CORRO fits its generative
        model there); an encoder that is not ``trainable`` (no context) runs no step. A model saved during this
        stage goes on from ``encoder_steps_done`` with the encoder's training state as it was.

        :param steps: the stage's gradient steps in all (``encoder_steps_done`` of them may be done already)
        :param log_interval: steps between two dumps of the encoder losses (``encoder/...``)
        :param progress_bar: show a progress bar
        """
        dataset = self.dataset
        if dataset is None:
            raise ValueError("No dataset: pass dataset= to DORA(...) or call model.set_dataset(path) first.")
        if not hasattr(self, "_logger"):  # called on its own, outside learn
            self._logger = configure_logger(self.verbose, self.tensorboard_log, "DORA", True)
        self._retain_freed_memory()
        self._restore_random_state()
        encoder = self.policy.context_encoder
        if not encoder.trainable:
            steps = 0
        encoder.train(True)
        encoder.setup_tasks(dataset.n_tasks)
        if self._encoder_state is not None:  # resuming the stage: its buffers (and CORRO's CVAE) as they were
            encoder.load_training_state(self._encoder_state)
            self._encoder_state = None
        elif self.encoder_steps_done < steps:
            resume, self._encoder_setup_state = self._encoder_setup_state, None  # a checkpoint's, if any
            if "after_step" in inspect.signature(encoder.setup_data).parameters:
                after_step = None if _checkpointer is None else _checkpointer.after_step
                encoder.setup_data(dataset, after_step=after_step, resume=resume)
            else:  # a custom encoder's setup_data(dataset): run whole, without checkpoints inside it
                encoder.setup_data(dataset)
        first = self.encoder_steps_done + 1
        bar = tqdm(total=steps, initial=first - 1, desc="encoder", unit="step", disable=not progress_bar)
        for step in range(first, steps + 1):
            buffer_size = AUTHORS_BUFFER_START + step if self.authors_growing_buffer else None
            windows, task_ids = dataset.sample_windows(self.encoder_batch_size, self._rng, buffer_size=buffer_size)
            with self._autocast():  # the encoders return z in float32: their losses are float32
                loss, logs = encoder.representation_loss(upload(windows, self.device), upload(task_ids, self.device))
            self.encoder_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if self.encoder_max_grad_norm is not None:
                th.nn.utils.clip_grad_norm_(encoder.parameters(), self.encoder_max_grad_norm)
            self.encoder_optimizer.step()
            self.encoder_steps_done = step
            self._accumulate({"loss": loss.detach(), **logs})
            bar.update(1)
            if (log_interval > 0 and step % log_interval == 0) or step == steps:
                self._dump("encoder", step=step)
            if _checkpointer is not None and step < steps:
                _checkpointer.after_step(f"encoder step {step}")
        bar.close()
        encoder.train(False)
        encoder.requires_grad_(False)
        self.encoder_trained = True
        self._labels = None

    # ------------------------------------------------------------------------------------- training state

    def save(
        self,
        path: str | os.PathLike | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """Save the model as an SB3 zip, with the state that lets a loaded copy train on exactly as this one would
        (random states, the encoder stage's buffers while it runs, the progress of a fit before a stage while it
        runs: CORRO's CVAE, COMBO's dynamics; the logged sums): every save is a checkpoint.

        :param path: the file (or buffer) to write
        :param exclude: attributes not to save
        :param include: attributes to save although excluded by default
        """
        # A loaded model that has not trained yet keeps the states it was loaded with, and saves them again.
        pending = self._encoder_state, self._encoder_setup_state, self._learner_setup_state
        if not self.encoder_trained and self.encoder_steps_done > 0 and self._encoder_state is None:
            self._encoder_state = on_cpu(self.policy.context_encoder.training_state())
        encoder_setup, learner_setup = (
            self.policy.context_encoder.setup_data_progress(),
            self._learner.setup_state(),
        )
        if encoder_setup is not None:  # saved during the encoder's setup_data (CORRO's CVAE fit)
            self._encoder_setup_state = on_cpu(encoder_setup)
        if learner_setup is not None:  # saved during the learner's setup (COMBO's dynamics fit)
            self._learner_setup_state = on_cpu(learner_setup)
        try:
            super().save(path, exclude, include)
        finally:  # the live model keeps its own state; only a loaded copy restores it
            self._encoder_state, self._encoder_setup_state, self._learner_setup_state = pending

    @th.no_grad()
    def _label_transitions(self) -> dict[str, th.Tensor]:
        """Label every transition with ``z_t`` and ``z_{t+1}`` in batched passes of the frozen encoder."""
        data = self.dataset
        encoder = self.policy.context_encoder
        device = self.device
        z, z_next = [], []
        for start in range(0, len(data), LABEL_CHUNK):
            t = np.arange(start, min(start + LABEL_CHUNK, len(data)))
            z.append(encoder(th.as_tensor(data.windows(t), device=device)))
            z_next.append(encoder(th.as_tensor(data.next_windows(t), device=device)))
        labels = {
            "observations": th.as_tensor(data.observations, device=device),
            "actions": th.as_tensor(self.policy.scale_action(data.actions), device=device, dtype=th.float32),
            "rewards": th.as_tensor(data.rewards, device=device),
            "next_observations": th.as_tensor(data.next_observations, device=device),
            "terminated": th.as_tensor(data.terminated, device=device, dtype=th.float32),
            "z": th.cat(z),
            "z_next": th.cat(z_next),
            "task_ids": th.as_tensor(data.task_ids, device=device),
        }
        if self.critic_task_mean_noise is not None:
            counts = th.bincount(labels["task_ids"], minlength=data.n_tasks).clamp(min=1)[:, None]
            labels["task_mean_z"] = (
                th.zeros(data.n_tasks, self.latent_dim, device=device).index_add_(0, labels["task_ids"], labels["z"])
                / counts
            )
        return labels

    def _adam(self, parameters: Iterable[th.Tensor], lr: float) -> th.optim.Adam:
        """Adam with its fused kernel where the device has one (:func:`~sb3_dora.kernels.optim.fused_adam`)."""
        return fused_adam(parameters, self.device, lr=lr)

    def _sample_batch(self, labels: dict[str, th.Tensor], n: int | None = None) -> Batch:
        """``n`` (default ``batch_size``) labelled transitions drawn uniformly from all tasks' data."""
        size = self.batch_size if n is None else n
        idx = upload(self._rng.integers(len(self.dataset), size=size), self.device)
        obs, next_obs = labels["observations"][idx], labels["next_observations"][idx]
        actor_in = th.cat([obs, labels["z"][idx]], dim=-1)  # [s, z]
        next_actor_in = th.cat([next_obs, labels["z_next"][idx]], dim=-1)  # [s', z']
        if self.critic_task_mean_noise is None:  # the critics see the actor's [s, z]: the same tensors
            critic_in, next_critic_in = actor_in, next_actor_in
        else:
            critic_in = th.cat([obs, self.critic_context(labels, idx, "z")], dim=-1)
            next_critic_in = th.cat([next_obs, self.critic_context(labels, idx, "z_next")], dim=-1)
        return Batch(
            actor_in=actor_in,
            next_actor_in=next_actor_in,
            critic_in=critic_in,
            next_critic_in=next_critic_in,
            actions=labels["actions"][idx],
            rewards=labels["rewards"][idx],
            not_done=1.0 - labels["terminated"][idx],
        )

    def _offline_step(self, labels: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
        """Stage 2: one gradient step of the offline learner on a batch of labelled transitions."""
        return self._learner.update(self, self._sample_batch(labels))

    # ------------------------------------------------------------------------------------------ prediction

    def predict(
        self,
        observation: np.ndarray,
        state: DoraState | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, DoraState]:
        """Act online from the current observation and the last H transitions (no gradient steps, no
        pre-collected context), with sb3-contrib RecurrentPPO's contract.

        :param observation: one observation or a VecEnv batch
        :param state: the state returned by the previous call (None at the start)
        :param episode_start: true where an episode starts (its window is cleared)
        :param deterministic: ``tanh`` of the mean (default, as the paper evaluates) or a sample
        :return: the actions and the next state
        """
        return self.policy.predict(observation, state, episode_start, deterministic)


#: What DORA's numeric hyperparameters may be: (smallest, whether the smallest is allowed, largest, integer).
_HYPERPARAMETER_RANGES: dict[str, tuple[float, bool, float, bool]] = {
    "history_len": (1, True, math.inf, True),
    "latent_dim": (0, True, math.inf, True),
    "encoder_batch_size": (1, True, math.inf, True),
    "encoder_steps": (0, True, math.inf, True),
    "batch_size": (1, True, math.inf, True),
    "beta": (0, True, math.inf, False),
    "distortion_alpha": (0, False, math.inf, False),
    "ema_lambda": (0, False, 1, False),
    "latent_std": (0, False, math.inf, False),
    "encoder_lr": (0, False, math.inf, False),
    "actor_lr": (0, False, math.inf, False),
    "critic_lr": (0, False, math.inf, False),
    "ent_coef_lr": (0, False, math.inf, False),
    "gamma": (0, True, 1, False),
    "tau": (0, False, 1, False),
}


def _check_hyperparameters(**values: Any) -> None:
    """Refuse a hyperparameter outside its range before anything is built (a negative ``latent_dim`` would
    otherwise reach torch as "negative dimension").

    :raises ValueError: naming the argument, its value and the range it must lie in
    """
    for name, value in values.items():
        low, closed, high, integer = _HYPERPARAMETER_RANGES[name]
        check_number(f"DORA({name}={value!r})", name, value, low, closed, high, integer)


#: DORA's arguments that are its encoder's hyperparameters -> the :class:`DoraEncoder` argument each one sets.
ENCODER_ARGUMENTS: dict[str, str] = {
    "beta": "beta",
    "distortion_alpha": "alpha",
    "ema_lambda": "ema_lambda",
    "latent_std": "latent_std",
}


def _is_dora_encoder(spec: Any) -> bool:
    """:return: whether a ``context_encoder_class`` entry (a class, or its name as configs write it) is a
    :class:`DoraEncoder`; False for one that cannot be resolved here (the policy names the problem later)."""
    try:
        return issubclass(resolve_encoder_class(spec), DoraEncoder)
    except (TypeError, ValueError):
        return False


def upgrade_encoder_arguments(kwargs: Mapping[str, Any], *, warn: bool = True, stacklevel: int = 1) -> dict[str, Any]:
    """DORA keyword arguments whose ``policy_kwargs.context_encoder_kwargs`` set a DoraEncoder's ``beta``,
    ``alpha``, ``ema_lambda`` or ``latent_std`` (an earlier form), with those moved to DORA's own ``beta``,
    ``distortion_alpha``, ``ema_lambda``, ``latent_std``: the one place of the encoder's hyperparameters (see
    :class:`DORA`). For another encoder class they are that encoder's own, and stay.

    :param kwargs: DORA's keyword arguments, or a part of them (one layer of a config)
    :param warn: emit a ``DeprecationWarning`` naming what moved
    :param stacklevel: the warning's, counted from the caller of this function (1: the line that calls it)
    :return: the arguments (a new dict; ``policy_kwargs`` a new dict too when something moved)
    :raises ValueError: when ``kwargs`` holds DORA's argument too, with another value
    """
    upgraded = dict(kwargs)
    policy_kwargs = dict(upgraded.get("policy_kwargs") or {})
    encoder_kwargs = dict(policy_kwargs.get("context_encoder_kwargs") or {})
    found = [own for own, name in ENCODER_ARGUMENTS.items() if name in encoder_kwargs]
    if not found or not _is_dora_encoder(policy_kwargs.get("context_encoder_class", DoraEncoder)):
        return upgraded
    move_arguments(
        {own: encoder_kwargs.pop(ENCODER_ARGUMENTS[own]) for own in found},
        upgraded,
        lambda own, value, today: (
            f"DORA got {own}={today!r} and context_encoder_kwargs {ENCODER_ARGUMENTS[own]}="
            f"{value!r}: the encoder's hyperparameters are DORA's own arguments; remove {ENCODER_ARGUMENTS[own]} from "
            "context_encoder_kwargs."
        ),
    )
    if encoder_kwargs:
        policy_kwargs["context_encoder_kwargs"] = encoder_kwargs
    else:
        policy_kwargs.pop("context_encoder_kwargs")
    upgraded["policy_kwargs"] = policy_kwargs
    if warn:
        moved = ", ".join(f"{ENCODER_ARGUMENTS[own]} -> {own}={upgraded[own]!r}" for own in found)
        warnings.warn(
            f"A DoraEncoder's {', '.join(ENCODER_ARGUMENTS[own] for own in found)} in context_encoder_kwargs is "
            f"deprecated: the encoder's hyperparameters are DORA's own arguments ({moved}); give them to DORA (in a "
            "YAML config: beside policy_kwargs, not inside it).",
            DeprecationWarning,
            stacklevel=stacklevel + 1,
        )
    return upgraded


def upgrade_dora_arguments(
    kwargs: Mapping[str, Any], *, learner: str | None = None, warn: bool = True, stacklevel: int = 1
) -> dict[str, Any]:
    """DORA keyword arguments of an earlier form (a config, a run folder's settings), in today's: CQL's
    hyperparameters moved into ``learner_kwargs`` (:func:`sb3_dora.learners.upgrade_learner_arguments`), a
    DoraEncoder's out of ``context_encoder_kwargs`` (:func:`upgrade_encoder_arguments`). Today's form comes back
    unchanged (as a new dict).

    :param kwargs: DORA's keyword arguments, or a part of them (one layer of a config)
    :param learner: the learner they are for, when ``kwargs`` does not name it (default ``kwargs["learner"]``,
        else ``cql``)
    :param warn: emit a ``DeprecationWarning`` naming what moved
    :param stacklevel: the warning's, counted from the caller of this function (1: the line that calls it)
    :raises ValueError: for a value given in both forms that differs
    """
    upgraded = upgrade_learner_arguments(kwargs, learner=learner, warn=warn, stacklevel=stacklevel + 1)
    return upgrade_encoder_arguments(upgraded, warn=warn, stacklevel=stacklevel + 1)
