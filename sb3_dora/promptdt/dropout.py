"""Dropout whose mask costs a quarter of the random draws on a CPU: Prompt-DT's transformer spends most of a
training step drawing dropout masks there.

On a CPU, ``torch.nn.functional.dropout`` draws its mask with ``bernoulli_``, one draw from the generator per
element: 38-52 ms for the ``(160, 84, 512)`` activations of Prompt-DT's feed-forward layers at the reference's
sizes, where the matmuls around them take a few ms. The generator is the cost, not the arithmetic. One 64-bit
draw (``random_`` on ``int64``) holds four 16-bit integers; each has 15 random bits once its top bit is
cleared, and each becomes one element's keep bit by comparing it with ``round(p * 2**15)``. That takes a
quarter of the draws: 10.5 ms for that mask.

Where it differs from ``nn.Dropout``: the drop probability is ``round(p * 32768) / 32768``, within ``1 / 65536``
of ``p`` (0.1 becomes 0.100006), and the masks come from another sequence of the same seeded generator. Off a
CPU (a GPU's dropout is one fused kernel) and in evaluation it is ``nn.Dropout``.
"""

from __future__ import annotations

import math

import torch as th
from torch import nn

#: The keep bits' resolution: 15 random bits per element.
LEVELS = 1 << 15


def keep_mask(shape: th.Size | tuple[int, ...], p: float, device: th.device | str = "cpu") -> th.Tensor:
    """A boolean mask of ``shape`` whose elements are True with probability ``1 - round(p * 2**15) / 2**15``,
    independently, from the default generator of ``device``.

    :param shape: the mask's shape
    :param p: the drop probability, in ``[0, 1]``
    :param device: where the mask is drawn
    """
    threshold = round(p * LEVELS)
    if threshold >= LEVELS:  # p = 1 (and 2**15 would not fit the 16-bit comparison)
        return th.zeros(shape, dtype=th.bool, device=device)
    n = math.prod(shape)
    bits = th.empty((n + 3) // 4, dtype=th.int64, device=device).random_()  # 63 random bits in each
    sixteen = bits.view(th.int16)[:n].view(shape)
    # Each 16-bit quarter's low 15 bits are random (the top quarter's sign bit is always 0, the others' are
    # random): keep those 15, as a value uniform in [0, 2**15).
    return sixteen.bitwise_and_(LEVELS - 1) >= threshold


class CpuDropout(nn.Dropout):
    """``nn.Dropout`` with :func:`keep_mask` on CPU tensors in training: the same scaling (kept elements times
    ``1 / (1 - p)``), four times fewer random draws (see the module docstring for how it differs).

    :param p: the drop probability
    """

    def forward(self, x: th.Tensor) -> th.Tensor:
        if not self.training or self.p == 0 or x.device.type != "cpu":
            return super().forward(x)
        if self.p == 1:
            return x.mul_(0) if self.inplace else x * 0
        # As ATen's CPU dropout: times the mask in x's dtype (converted once: a boolean factor would be converted
        # again in the backward pass), then times the scale as a scalar (in bfloat16 a scale tensor would be
        # rounded to 1.109375 before it multiplies).
        keep = keep_mask(x.shape, self.p, x.device).to(x.dtype)
        return (x.mul_(keep) if self.inplace else x.mul(keep)).mul_(1.0 / (1.0 - self.p))
