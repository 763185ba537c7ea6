"""A linear layer whose weight gradient is one matmul per backward pass, however often it was called.

The transition's input projection ``x_proj`` (``[enc(o_t), enc(a_{t-1})] -> 4H``, 1.7M of DPFRL's 2.4M
Atari parameters) is called once per time step and per env group while acting. With ``nn.Linear`` every
call adds its own ``[4H, D]`` weight gradient (a thin ``[4H, B] x [B, D]`` matmul that writes the whole
7 MB matrix) into ``.grad`` (another pass over it): 5 to 10 passes per A2C update, bound by memory
bandwidth on a CPU. :class:`DeferredGradLinear` computes the input gradient at once, as usual, but keeps
each call's output gradient and input; when the backward pass ends, it adds ``G^T X`` over all calls in one
matmul (and the bias gradient ``sum(G)``). The gradient is the same sum, in a different order (equal up to
float rounding; ``tests/test_deferred_grad.py``).

The weight gradient lands in ``.grad`` when the engine finishes the backward pass (before ``.backward()``
returns), which is ``.backward()``'s contract. ``torch.autograd.grad`` with the weight among its inputs is
not supported: use ``deferred=False`` for that.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["DeferredGradLinear"]


class _Pending:
    """The (output gradient, input) pairs of one layer in the running backward pass."""

    def __init__(self, layer: DeferredGradLinear):
        self.layer, self.grads, self.inputs, self.queued = layer, [], [], False

    def add(self, grad: torch.Tensor, x: torch.Tensor) -> None:
        self.grads.append(grad.reshape(-1, grad.shape[-1]))
        self.inputs.append(x.reshape(-1, x.shape[-1]))
        if not self.queued:  # run flush when this backward pass ends
            self.queued = True
            torch.autograd.Variable._execution_engine.queue_callback(self.flush)

    def flush(self) -> None:
        grads, inputs = torch.cat(self.grads), torch.cat(self.inputs)
        self.grads, self.inputs, self.queued = [], [], False
        weight, bias = self.layer.weight, self.layer.bias
        _accumulate(weight, grads.t() @ inputs)
        if bias is not None:
            _accumulate(bias, grads.sum(0))


def _accumulate(param: torch.Tensor, grad: torch.Tensor) -> None:
    if param.grad is None:
        param.grad = grad
    else:
        param.grad.add_(grad)


class _DeferredLinearFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, pending):
        ctx.save_for_backward(x, weight)
        ctx.pending = pending
        return F.linear(x, weight, bias)

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        ctx.pending.add(grad, x)
        grad_x = grad @ weight if ctx.needs_input_grad[0] else None
        return grad_x, None, None, None


class DeferredGradLinear(nn.Linear):
    """``nn.Linear`` with the weight and bias gradients of all its calls in one backward pass batched."""

    def __init__(self, in_features: int, out_features: int, bias: bool = True, deferred: bool = True):
        super().__init__(in_features, out_features, bias=bias)
        self.deferred = deferred
        self._pending = _Pending(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.deferred and torch.is_grad_enabled() and self.weight.requires_grad:
            return _DeferredLinearFunction.apply(x, self.weight, self.bias, self._pending)
        return F.linear(x, self.weight, self.bias)
