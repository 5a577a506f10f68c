"""Mixed precision inside a module's forward pass: the dtype autocast gives a matmul, and autocast switched off
for the parts that run in their own dtype (hand-cast fused passes, float32 output layers)."""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext

import torch as th


def compute_dtype(x: th.Tensor) -> th.dtype:
    """The dtype a matmul on ``x`` runs in: autocast's where it is on for ``x``'s device, else ``x``'s."""
    device = x.device.type
    if th.amp.is_autocast_available(device) and th.is_autocast_enabled(device):
        return th.get_autocast_dtype(device)
    return x.dtype


def autocast_off(device_type: str) -> AbstractContextManager:
    """A region where autocast is off on ``device_type`` (nothing to switch off where it has no autocast)."""
    return th.autocast(device_type, enabled=False) if th.amp.is_autocast_available(device_type) else nullcontext()
