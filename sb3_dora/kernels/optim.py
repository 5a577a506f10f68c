"""The optimizers' construction: Adam and AdamW with their fused kernels where the device has them."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch as th

from sb3_dora import kernels


def fused_adam(
    parameters: Iterable[th.Tensor] | Iterable[dict[str, Any]],
    device: th.device | str,
    optimizer_class: type[th.optim.Adam] | type[th.optim.AdamW] = th.optim.Adam,
    **kwargs: Any,
) -> th.optim.Optimizer:
    """``optimizer_class(parameters, **kwargs)`` with ``fused=True`` on CPUs and CUDA, which have the fused kernel:
    one pass over each parameter instead of a dozen (``benchmarks/critic_kernels.py`` times both). The same update
    up to rounding, and the same state dict. ``SB3_DORA_KERNELS_OFF=fused_adam`` gives torch's default
    (``foreach``) implementation.

    :param parameters: the parameters to optimise, or their groups (dicts, as torch's optimizers take them)
    :param device: where they are
    :param optimizer_class: ``torch.optim.Adam`` or ``torch.optim.AdamW``
    :param kwargs: the optimizer's other arguments (``lr``, ``weight_decay``, ...)
    """
    fused = th.device(device).type in ("cpu", "cuda") and kernels.enabled("fused_adam")
    return optimizer_class(parameters, fused=fused, **kwargs)
