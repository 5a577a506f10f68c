"""The pluggable context encoder ("debiased feature extractor"): windows of transitions -> task representation z."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

if TYPE_CHECKING:
    from sb3_dora.data.dataset import MultiTaskDataset


class ContextEncoder(nn.Module, ABC):
    """Map a batch of H-windows to task representations ``z`` and own the loss that trains the mapping.

    A window ending at ``s_t`` is a tensor of shape ``(batch, history_len, obs_dim + act_dim)`` whose tokens are
    ``concat(s_j, a_{j-1})`` for ``j = t-H+1 .. t`` (zero tokens before an episode's start, a zero action before
    its first state): see :class:`sb3_dora.data.MultiTaskDataset`. ``z`` is what the contextual policy sees.

    A subclass implements :meth:`forward` and :meth:`representation_loss`; DORA calls :meth:`setup_data` and
    :meth:`setup_tasks` once before training, then minimises ``representation_loss`` with Adam, then freezes the
    encoder. An encoder with ``trainable = False`` (no parameters, no loss) skips the encoder stage.

    :param observation_space: the env's observation space (a Box)
    :param action_space: the env's action space (a Box)
    :param history_len: ``H``, tokens per window
    :param latent_dim: size of ``z``
    """

    def __init__(
        self, observation_space: spaces.Box, action_space: spaces.Box, history_len: int = 8, latent_dim: int = 2
    ) -> None:
        super().__init__()
        self.observation_space = observation_space
        self.action_space = action_space
        self.obs_dim = int(np.prod(observation_space.shape))
        self.act_dim = int(np.prod(action_space.shape))
        self.token_dim = self.obs_dim + self.act_dim
        self.history_len = int(history_len)
        self.latent_dim = int(latent_dim)
        self.n_tasks = 0

    #: False for an encoder that is not trained (the encoder stage then runs no step).
    trainable: ClassVar[bool] = True

    def __init_subclass__(cls, **kwargs: Any) -> None:
        # Every encoder class defined in this process is known by name: configs name it, and a model that holds
        # it loads without unpickling anything else (sb3_dora.trust).
        super().__init_subclass__(**kwargs)
        _REGISTRY[(cls.__module__, cls.__qualname__)] = cls

    def setup_data(
        self,
        dataset: MultiTaskDataset,
        *,
        after_step: Callable[[str], None] | None = None,
        resume: dict[str, Any] | None = None,
    ) -> None:
        """Prepare anything the loss needs from the whole offline dataset (called once, before :meth:`setup_tasks`
        and the encoder's first step; a no-op by default). CORRO fits its generative model of ``s'`` here.

        A long setup calls ``after_step`` after each of its gradient steps (DORA's checkpointer), and while it runs
        :meth:`setup_data_progress` gives what a checkpoint must carry; DORA passes that back as ``resume`` to the
        setup of a model loaded from such a checkpoint. A subclass whose ``setup_data`` takes only ``dataset``
        still works: DORA then passes neither, and the setup runs whole again after an interruption.

        :param dataset: the training data
        :param after_step: called with where the setup stands after each of its gradient steps, or None
        :param resume: :meth:`setup_data_progress` of an interrupted setup, or None
        """

    def setup_data_progress(self) -> dict[str, Any] | None:
        """
        :return: while :meth:`setup_data` calls its ``after_step``, what lets it go on from there (a picklable mapping);
            otherwise None (default: always).
        """
        return None

    def training_state(self) -> dict[str, Any]:
        """What the encoder stage needs besides the parameters to go on exactly after a checkpoint: by default
        every buffer (persistent or not, e.g. the moving-average task means). A subclass with more training-only
        state (CORRO's CVAE) adds it.

        :return: a picklable mapping
        """
        return {"buffers": {name: buffer.detach().clone() for name, buffer in self.named_buffers()}}

    def load_training_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`training_state` returned (after :meth:`setup_tasks`).

        :param state: the mapping
        """
        for name, value in state["buffers"].items():
            module_name, _, buffer_name = name.rpartition(".")
            module = self.get_submodule(module_name) if module_name else self
            setattr(module, buffer_name, value.to(getattr(module, buffer_name).device))  # setup_tasks placed it

    def setup_tasks(self, n_tasks: int) -> None:
        """Prepare per-task training state (called once before the encoder is trained).

        :param n_tasks: the number of training tasks; task ids passed to the loss lie in ``[0, n_tasks)``
        """
        self.n_tasks = int(n_tasks)

    def check_windows(self, windows: th.Tensor) -> None:
        """:raises ValueError: if ``windows`` is not of shape ``(batch, history_len, token_dim)``."""
        if windows.dim() != 3 or tuple(windows.shape[1:]) != (self.history_len, self.token_dim):
            raise ValueError(
                f"Windows must have shape (batch, {self.history_len}, {self.token_dim}) = (batch, history_len, "
                f"obs_dim + act_dim), got {tuple(windows.shape)}."
            )

    @abstractmethod
    def forward(self, windows: th.Tensor) -> th.Tensor:
        """Encode windows.

        :param windows: shape ``(batch, history_len, obs_dim + act_dim)``
        :return: ``z`` of shape ``(batch, latent_dim)``
        """

    @abstractmethod
    def representation_loss(self, windows: th.Tensor, task_ids: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """The loss that trains the encoder on one batch.

        :param windows: shape ``(batch, history_len, obs_dim + act_dim)``
        :param task_ids: the task of each window, integers in ``[0, n_tasks)``, shape ``(batch,)``
        :return: the scalar loss to minimise and named detached scalars to log (``{"distortion_loss": ...}``)
        """


def window_transitions(windows: th.Tensor, obs_dim: int) -> tuple[th.Tensor, th.Tensor]:
    """The transitions ``(s_{j-1}, a_{j-1}, s_j)`` held by consecutive tokens of H-windows.

    Token ``j`` is ``concat(s_j, a_{j-1})``, so tokens ``j-1`` and ``j`` give one transition; an H-window holds
    ``H - 1`` of them (``s_{t-H}`` is not in the window). A transition is real when its first token is (left
    padding is all zeros, and once a token is real the rest of the window is).

    :param windows: shape ``(batch, H, obs_dim + act_dim)``
    :param obs_dim: size of the observation
    :return: transitions of shape ``(batch, H - 1, 2 * obs_dim + act_dim)`` and their mask ``(batch, H - 1)``
    """
    previous, current = windows[:, :-1], windows[:, 1:]
    transitions = th.cat([previous[..., :obs_dim], current[..., obs_dim:], current[..., :obs_dim]], dim=-1)
    return transitions, previous.abs().amax(-1) > 0


def masked_mean(values: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """The mean of ``values`` over dim 1 where ``mask`` is true; zero where no entry is.

    :param values: shape ``(batch, n, d)``
    :param mask: shape ``(batch, n)``
    :return: shape ``(batch, d)``
    """
    weights = mask.to(values.dtype).unsqueeze(-1)
    return (values * weights).sum(1) / weights.sum(1).clamp(min=1.0)


#: Every ContextEncoder subclass defined in this process, by (module, qualified name).
_REGISTRY: dict[tuple[str, str], type[ContextEncoder]] = {}


def registered_encoder(module: str, name: str) -> type[ContextEncoder] | None:
    """:return: the encoder class of that module and qualified name, if one has been defined in this process."""
    return _REGISTRY.get((module, name))


#: The environment variable through which ``--encoder`` reaches the processes of a run's jobs (they inherit it).
ENCODERS_VARIABLE = "SB3_DORA_ENCODERS"


def import_encoder(spec: str) -> type[ContextEncoder]:
    """Import an encoder class the user names explicitly (a command line's ``--encoder module:Class``), so that
    configs can then name it by its class name. The spec is added to :data:`ENCODERS_VARIABLE`, so that the
    processes the run starts import it too.

    :param spec: ``"package.module:Class"``
    :return: the class
    :raises ValueError: if ``spec`` is not of that form or names no ContextEncoder subclass
    """
    import importlib
    import os

    module_name, _, class_name = spec.partition(":")
    if not module_name or not class_name:
        raise ValueError(f"--encoder takes module:Class (e.g. my_package.encoders:MyEncoder), got {spec!r}.")
    try:
        found = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as error:
        raise ValueError(f"--encoder {spec}: {error}; give an importable module:Class.") from None
    if not (isinstance(found, type) and issubclass(found, ContextEncoder)):
        raise ValueError(f"--encoder {spec} is not a subclass of sb3_dora.encoders.ContextEncoder.")
    given = [s for s in os.environ.get(ENCODERS_VARIABLE, "").split(",") if s]
    if spec not in given:
        os.environ[ENCODERS_VARIABLE] = ",".join([*given, spec])
    return found


def _named(spec: str) -> set[type[ContextEncoder]]:
    return {cls for (module, qualname), cls in _REGISTRY.items() if spec in (qualname, f"{module}.{qualname}")}


def resolve_encoder_class(spec: str | type[ContextEncoder]) -> type[ContextEncoder]:
    """A context encoder class from itself or its name, as configs write it.

    A name is looked up among the encoder classes defined in this process (this package's, and those of modules
    the caller's code or ``--encoder module:Class`` imported); nothing is imported from a name, so that a config
    or a saved model cannot make the process import a module.

    :param spec: a class, or the name of a defined one (``"EscpEncoder"``, ``"MyEncoder"``)
    :return: the class
    :raises TypeError: if it is not a :class:`ContextEncoder` subclass; ValueError if the name is not known or
        names two classes
    """
    if isinstance(spec, str):
        import os

        # The package's own encoders are registered: importing this module ran sb3_dora/__init__, which imports
        # sb3_dora.encoders.
        found = _named(spec)
        if not found:  # a job's process: the encoders its command line named
            for given in filter(None, os.environ.get(ENCODERS_VARIABLE, "").split(",")):
                import_encoder(given)
            found = _named(spec)
        if len(found) != 1:
            known = sorted({qualname for _, qualname in _REGISTRY if "<locals>" not in qualname})
            problem = "is not a defined encoder class" if not found else "names several encoder classes"
            raise ValueError(
                f"Context encoder {spec!r} {problem} (known: {', '.join(known)}). A class of your own must be "
                "imported before it is named: pass it as a class, import its module in your code, or give "
                "`--encoder package.module:Class` on the command line; configs and saved models never import one."
            )
        spec = found.pop()
    if not (isinstance(spec, type) and issubclass(spec, ContextEncoder)):
        raise TypeError(
            f"context_encoder_class must be a subclass of sb3_dora.encoders.ContextEncoder, got {spec!r}: subclass "
            "ContextEncoder and implement forward and representation_loss."
        )
    return spec
