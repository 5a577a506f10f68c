"""The fused critics' forward and backward passes: one autograd function in place of autograd's layer-by-layer graph.

Gain: see ``fused_critic`` in :data:`sb3_dora.kernels.KERNELS`. Off with ``SB3_DORA_KERNELS_OFF=fused_critic``:
:class:`~sb3_dora.dora.policies.EnsembleCritic` then runs its layers (``net``) through autograd.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch as th
from torch import nn

from sb3_dora.kernels.amp import autocast_off, compute_dtype
from sb3_dora.kernels.bits import relu_, relu_backward_


class EnsembleReLUNetwork(th.autograd.Function):
    """The fused critics' forward and backward passes, layer by layer as autograd would run them on ``baddbmm``
    and ``relu`` (the same kernels, so the same values bit for bit), with two changes that matter in bfloat16 on a
    CPU, where the elementwise passes over the ``(n, 7936, 256)`` activations cost as much as the matmuls:

    - ``relu`` runs in place on the matmul's output, on a CPU as an integer clamp (:func:`relu_`);
    - its backward, ``threshold_backward``, runs in place on the gradient (which this backward made), on a CPU on
      the integer views of the gradient and the saved output (:func:`relu_backward_`): the same bits, faster.

    Inputs are the network's input ``(n, B, in)`` then each layer's weight ``(n, in, out)`` and bias
    ``(n, 1, out)``, already in the compute dtype; the gradients go back in that dtype (autocast's casts return
    them in float32 to the master weights). First-order only: EDAC's second-order penalty uses the plain layers.
    """

    @staticmethod
    def forward(ctx: Any, x: th.Tensor, *params: th.Tensor) -> th.Tensor:
        weights, biases = params[0::2], params[1::2]
        inputs = [x]
        for i, (weight, bias) in enumerate(zip(weights, biases, strict=True)):
            out = th.baddbmm(bias, inputs[-1], weight)
            if i < len(weights) - 1:
                inputs.append(relu_(out))
        ctx.save_for_backward(*inputs, *weights)
        return out

    @staticmethod
    def backward(ctx: Any, grad: th.Tensor) -> tuple[th.Tensor | None, ...]:
        if th.is_grad_enabled():  # create_graph=True: these kernels are not differentiable again
            raise RuntimeError(
                "EnsembleCritic's fused pass gives first-order gradients only; for a gradient of its gradient "
                "call the plain layers, critic.net(x.expand(n_critics, -1, -1)), as EDAC's penalty does."
            )
        saved = ctx.saved_tensors
        n_layers = len(saved) // 2
        inputs, weights = saved[:n_layers], saved[n_layers:]
        needs = ctx.needs_input_grad
        grads: list[th.Tensor | None] = [None] * (1 + 2 * n_layers)
        for i in reversed(range(n_layers)):
            if i < n_layers - 1:  # through the relu that made the next layer's input
                grad = relu_backward_(grad, inputs[i + 1])  # grad: this backward's own
            if needs[1 + 2 * i]:
                grads[1 + 2 * i] = th.bmm(inputs[i].transpose(1, 2), grad)
            if needs[2 + 2 * i]:
                grads[2 + 2 * i] = grad.sum(1, keepdim=True)
            if i > 0 or needs[0]:
                grad = th.bmm(grad, weights[i].transpose(1, 2))
        grads[0] = grad if needs[0] else None
        return tuple(grads)


def fused_relu_network(x: th.Tensor, layers: Sequence[nn.Module]) -> th.Tensor:
    """The ensemble linear layers with a ReLU between two, as :class:`EnsembleReLUNetwork`, in the dtype autocast
    gives their matmuls (cast here, as autocast casts a ``baddbmm``'s arguments).

    :param x: the input ``(n, B, in)``
    :param layers: the layers, each with a ``weight`` ``(n, in, out)`` and a ``bias`` ``(n, 1, out)``
    :return: the last layer's output ``(n, B, out)``
    """
    dtype = compute_dtype(x)
    params = [p.to(dtype) for layer in layers for p in (layer.weight, layer.bias)]
    with autocast_off(x.device.type):
        return EnsembleReLUNetwork.apply(x.to(dtype), *params)
