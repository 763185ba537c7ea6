"""A GRU or LSTM cell run over a stored sequence in one call (a fused kernel, or a scan on a CPU), with episode resets.

A rollout ``[T, B]`` holds, per env, several segments between episode starts: the state is reset to zero
before every step that starts an episode. :func:`fused_rnn` cuts the sequence into those segments, lays them
out side by side (``[L, S, D]``, L the longest segment, S the number of segments, zeros after each one's end)
and runs the cell's weights through torch's multi-step RNN kernel once, instead of one cell call per step. A
segment that begins at step 0 without a reset starts from the given state; every other segment starts from
zeros. When the padding would more than double the work (many short segments beside a long one), and always
for an LSTM (whose kernel returns the cell state after the longest segment only), the segments are packed
instead (``pack_padded_sequence``: no padding, but a slower backward pass on CPUs, whose
kernel slices the packed data step by step). Either way the result equals the step-by-step loop
``h = cell(x_t, reset(h))`` up to float rounding (the kernel sums in another order).

On a CPU, where that kernel is a loop of operators recorded one by one by autograd, the sequence runs as one scan
with a hand-written backward pass instead (:mod:`dpfrl.networks.rnn_scan`), with the same result up to float
rounding.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils.rnn import PackedSequence, pack_padded_sequence, pad_packed_sequence

from dpfrl.networks.rnn_scan import gru_scan, lstm_scan

__all__ = ["fused_rnn"]

State = torch.Tensor | tuple[torch.Tensor, torch.Tensor]


def fused_rnn(cell: nn.GRUCell | nn.LSTMCell, x: torch.Tensor, state: State,
              episode_starts: torch.Tensor, method: str = "auto") -> tuple[torch.Tensor, State]:
    """Run ``cell`` over ``x [T, B, D]`` from ``state`` (``h [B, H]``, or ``(h, c)`` for an LSTM cell), resetting
    the state to zero before each step where ``episode_starts [T, B]`` is True. Returns the hidden states of
    every step ``[T, B, H]`` and the final state (of the form of ``state``). ``method``: ``"scan"``
    (:mod:`dpfrl.networks.rnn_scan`, CPU tensors only), ``"kernel"`` (torch's RNN kernel over the segments) or ``"auto"`` (the
    scan on a CPU, the kernel elsewhere)."""
    lstm = isinstance(cell, nn.LSTMCell)
    if lstm != isinstance(state, tuple):
        raise ValueError("state: an LSTM cell takes (h, c), a GRU cell h")
    if method not in ("auto", "scan", "kernel"):
        raise ValueError(f"method: 'auto', 'scan' or 'kernel', not {method!r}")
    if method == "scan" or (method == "auto" and x.device.type == "cpu"):
        return _scan(cell, x, state, episode_starts)
    t_len, b = episode_starts.shape
    weight = cell.weight_ih
    x = x.to(weight.dtype)
    begins = episode_starts.to(torch.bool).clone()
    begins[0] = True
    # env-major positions p = b * T + t: segment of each position, and each position's offset in its segment
    begin = begins.t().reshape(-1)
    segment = torch.cumsum(begin.long(), 0) - 1
    index = torch.arange(t_len * b, device=x.device)
    first = index[begin]
    offset = index - first[segment]
    lengths = torch.bincount(segment, minlength=first.numel())
    env, start_t = first // t_len, first % t_len
    carry = ((start_t == 0) & ~episode_starts[0].to(torch.bool)[env]).to(weight.dtype)[:, None]
    longest, segments = int(lengths.max()), first.numel()
    padded = x.new_zeros(longest, segments, x.shape[-1])
    padded = padded.index_put((offset, segment), x.transpose(0, 1).reshape(-1, x.shape[-1]))
    params = (cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh)
    h0 = state[0] if isinstance(state, tuple) else state
    starts = [(h0[env] * carry)[None]] + ([(state[1][env] * carry)[None]] if isinstance(state, tuple) else [])
    packed = None
    if not lstm and longest * segments <= 2 * t_len * b:  # an LSTM's final cell states need the packed layout
        out, c_n = _run(lstm, padded, None, starts, params, cell.training)
    else:
        packed = pack_padded_sequence(padded, lengths.cpu(), enforce_sorted=False)
        order = packed.sorted_indices
        data, c_n = _run(lstm, packed.data, packed.batch_sizes, [s[:, order] for s in starts], params, cell.training)
        out, _ = pad_packed_sequence(PackedSequence(data, packed.batch_sizes, order, packed.unsorted_indices))
        c_n = c_n[:, packed.unsorted_indices] if c_n is not None else None
    hidden = out[offset, segment].reshape(b, t_len, -1).transpose(0, 1)
    if c_n is None:
        return hidden, hidden[-1]
    last = segment.reshape(b, t_len)[:, -1]  # each env's last segment
    return hidden, (hidden[-1], c_n[0][last])


def _scan(cell: nn.GRUCell | nn.LSTMCell, x: torch.Tensor, state: State,
          episode_starts: torch.Tensor) -> tuple[torch.Tensor, State]:
    """:func:`fused_rnn` as one scan (:mod:`dpfrl.networks.rnn_scan`)."""
    keep = (~episode_starts.to(torch.bool)).to(torch.float32)
    if isinstance(state, tuple):
        hidden, c = lstm_scan(cell, x, state[0], state[1], keep)  # type: ignore[arg-type]
        return hidden, (hidden[-1], c)
    hidden = gru_scan(cell, x, state, keep)  # type: ignore[arg-type]
    return hidden, hidden[-1]


def _run(lstm: bool, data: torch.Tensor, batch_sizes: torch.Tensor | None, starts: list[torch.Tensor],
         params: tuple[torch.Tensor, ...], training: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    """torch's GRU / LSTM kernel over padded ``[L, S, D]`` data (``batch_sizes`` None) or packed data: the
    outputs and, for an LSTM, the final cell states ``[1, S, H]``."""
    if lstm:
        hc = (starts[0], starts[1])
        if batch_sizes is None:
            out, _, c_n = torch._VF.lstm(data, hc, params, True, 1, 0.0, training, False, False)
        else:
            out, _, c_n = torch._VF.lstm(data, batch_sizes, hc, params, True, 1, 0.0, training, False)
        return out, c_n
    if batch_sizes is None:
        out, _ = torch._VF.gru(data, starts[0], params, True, 1, 0.0, training, False, False)
    else:
        out, _ = torch._VF.gru(data, batch_sizes, starts[0], params, True, 1, 0.0, training, False)
    return out, None
