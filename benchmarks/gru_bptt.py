"""Does the GRU encoder's update pay for autograd's bookkeeping? A hand-written backward against ``nn.GRU``.

``nn.GRU`` on a CPU runs each time step as a dozen small operations, each recorded by autograd. This script
writes the same one-layer GRU (PyTorch's equations and gate order) with the input projection of all time steps
as one ``linear`` and the recurrence as one autograd node whose backward pass is backpropagation through time
written out: about half the operations, none of them recorded. It checks that both give the same hidden states
and gradients (in float64), then times one update of the encoders' token layer and GRU at their sizes (batch
256, ``H = 8`` tokens of 23 features, 128 token units, 64 GRU units), in float32 and under bfloat16 autocast
(where the hand-written recurrence runs in float32 and the input projection in bfloat16). The variants take
turns; each figure is the median of the rounds, with the median of the rounds' speed against ``nn.GRU`` in
float32.

    python benchmarks/gru_bptt.py [--threads N] [--rounds 20]

Not used by the library: it measured no gain (docs/performance.md, "The encoder"), so the encoders keep ``nn.GRU``.
"""

from __future__ import annotations

import argparse
import statistics
from typing import Any

import torch as th
from critic_kernels import per_call_ms
from torch import nn
from torch.nn import functional as F


class _GruRecurrence(th.autograd.Function):
    """The hidden states ``h_1 .. h_T`` (``h_0 = 0``) from the input projections ``gi_t = W_ih x_t + b_ih``:

    ``r = sigmoid(gi_r + W_hr h + b_hr)``, ``z = sigmoid(gi_z + W_hz h + b_hz)``,
    ``n = tanh(gi_n + r * (W_hn h + b_hn))``, ``h' = n + z * (h - n)`` (``= (1 - z) n + z h``).

    Inputs, time-major: ``gi`` ``(T, B, 3H)``, ``weight_hh`` ``(3H, H)``, ``bias_hh`` ``(3H,)``, all of one dtype.
    Output ``(T, B, H)``.
    First-order only.
    """

    @staticmethod
    def forward(ctx: Any, gi: th.Tensor, weight_hh: th.Tensor, bias_hh: th.Tensor) -> th.Tensor:
        steps, batch, three_h = gi.shape
        hidden = three_h // 3
        out = gi.new_empty(steps + 1, batch, hidden)  # h_0 = 0, then h_1 .. h_T
        out[0] = 0
        gh = gi.new_empty(steps, batch, three_h)  # W_hh h_{t-1} + b_hh
        rz = gi.new_empty(steps, batch, 2 * hidden)  # the gates r, z
        n = gi.new_empty(steps, batch, hidden)
        weight_hh_t = weight_hh.t()
        for t in range(steps):
            th.addmm(bias_hh, out[t], weight_hh_t, out=gh[t])
            th.add(gi[t, :, : 2 * hidden], gh[t, :, : 2 * hidden], out=rz[t]).sigmoid_()
            th.addcmul(gi[t, :, 2 * hidden :], rz[t, :, :hidden], gh[t, :, 2 * hidden :], out=n[t]).tanh_()
            th.addcmul(n[t], rz[t, :, hidden:], out[t] - n[t], out=out[t + 1])
        ctx.save_for_backward(out, gh, rz, n, weight_hh)
        return out[1:]

    @staticmethod
    def backward(ctx: Any, grad_out: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        if th.is_grad_enabled():
            raise RuntimeError("The GRU recurrence gives first-order gradients only (create_graph=True is refused).")
        out, gh, rz, n, weight_hh = ctx.saved_tensors
        steps, batch, hidden = grad_out.shape
        grad_gh = grad_out.new_empty(steps, batch, 3 * hidden)
        grad_n = grad_out.new_empty(steps, batch, hidden)  # then the gradient of tanh's argument
        grad_rz = grad_out.new_empty(batch, 2 * hidden)
        grad_h = grad_out[steps - 1].clone()
        for t in reversed(range(steps)):
            if t < steps - 1:
                grad_h += grad_out[t]  # from h_t's own output, besides from h_{t+1}
            r, z = rz[t, :, :hidden], rz[t, :, hidden:]
            # h_t = n + z (h_{t-1} - n)
            th.addcmul(grad_h, grad_h, z, value=-1, out=grad_n[t])
            th.mul(grad_h, out[t] - n[t], out=grad_rz[:, hidden:])  # dz
            # n = tanh(a_n), a_n = gi_n + r * gh_n
            th.ops.aten.tanh_backward.grad_input(grad_n[t], n[t], grad_input=grad_n[t])
            th.mul(grad_n[t], gh[t, :, 2 * hidden :], out=grad_rz[:, :hidden])  # dr
            th.mul(grad_n[t], r, out=grad_gh[t, :, 2 * hidden :])
            th.ops.aten.sigmoid_backward.grad_input(grad_rz, rz[t], grad_input=grad_gh[t, :, : 2 * hidden])
            grad_h = th.addmm(grad_h * z, grad_gh[t], weight_hh)  # to h_{t-1}: directly and through gh
        # gi_r, gi_z enter as gh_r, gh_z do; gi_n as tanh's argument
        grad_gi = th.cat([grad_gh[:, :, : 2 * hidden], grad_n], dim=-1)
        # sum_t grad_gh_t^T h_{t-1} (h_0 = 0 adds nothing)
        grad_weight_hh = grad_gh[1:].reshape(-1, 3 * hidden).t() @ out[1:steps].reshape(-1, hidden)
        return grad_gi, grad_weight_hh, grad_gh.sum((0, 1))


def gru_hidden_states(gru: nn.GRU, tokens: th.Tensor) -> th.Tensor:
    """``gru(tokens)[0]`` for a one-layer, unidirectional, ``batch_first`` GRU started from zero, computed as
    described in the module docstring (the same values up to rounding, and the same gradients).

    :param gru: the GRU whose parameters to use
    :param tokens: ``(batch, T, input_size)``
    :return: the hidden states ``(batch, T, hidden_size)``, float32 (or the parameters' float64)
    :raises ValueError: for a GRU of another kind (several layers, bidirectional, not batch-first, no biases)
    """
    if gru.num_layers != 1 or gru.bidirectional or not gru.batch_first or not gru.bias or gru.proj_size:
        raise ValueError(
            "gru_hidden_states takes a one-layer, unidirectional, batch_first GRU with biases; call the GRU itself "
            "for any other."
        )
    # every step's input projection in one matmul, time-major so that each step's rows are contiguous
    gi = F.linear(tokens.transpose(0, 1), gru.weight_ih_l0, gru.bias_ih_l0)
    dtype = th.promote_types(gi.dtype, th.float32)  # float32 under autocast (float64 stays float64)
    with th.autocast(tokens.device.type, enabled=False):
        hidden = _GruRecurrence.apply(gi.to(dtype), gru.weight_hh_l0.to(dtype), gru.bias_hh_l0.to(dtype))
    return hidden.transpose(0, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--rounds", type=int, default=20)
    args = parser.parse_args()
    if args.threads is not None:
        th.set_num_threads(args.threads)
    th.manual_seed(0)

    gru = nn.GRU(5, 4, batch_first=True).double()
    x = th.randn(3, 6, 5, dtype=th.float64, requires_grad=True)
    weights = th.randn(3, 6, 4, dtype=th.float64)
    differences = []
    for fn in (lambda: gru(x)[0], lambda: gru_hidden_states(gru, x)):
        x.grad = None
        gru.zero_grad()
        out = fn()
        (out * weights).sum().backward()
        differences.append([out.detach().clone(), x.grad.clone(), *(p.grad.clone() for p in gru.parameters())])
    worst = max((a - b).abs().max().item() for a, b in zip(*differences, strict=True))
    print(f"float64, hidden states and every gradient: largest difference {worst:.1e}")

    gru, token_layer = nn.GRU(128, 64, batch_first=True), nn.Linear(23, 128)
    windows = th.randn(256, 8, 23)
    params = [*gru.parameters(), *token_layer.parameters()]

    def update(hidden_states, bfloat16: bool):
        def step() -> None:
            for p in params:
                p.grad = None
            with th.autocast("cpu", dtype=th.bfloat16, enabled=bfloat16):
                hidden = hidden_states(th.relu(token_layer(windows)))
            hidden.float().square().mean().backward()

        return step

    variants = {
        "nn.GRU, float32": update(lambda t: gru(t)[0], False),
        "hand-written, float32": update(lambda t: gru_hidden_states(gru, t), False),
        "nn.GRU, bfloat16": update(lambda t: gru(t)[0], True),
        "hand-written, bfloat16": update(lambda t: gru_hidden_states(gru, t), True),
    }
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.rounds):
        for name, step in variants.items():
            times[name].append(per_call_ms(step, 5))
    print(f"torch {th.__version__}, threads {th.get_num_threads()}, ms per update (token layer and GRU)")
    base = times["nn.GRU, float32"]
    for name, values in times.items():
        speed = statistics.median(b / v for b, v in zip(base, values, strict=True))
        print(f"  {name:<24} {statistics.median(values):7.3f} ms  {speed:.2f}x nn.GRU float32")


if __name__ == "__main__":
    main()
