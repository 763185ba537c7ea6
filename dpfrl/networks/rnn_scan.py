"""A GRU or LSTM cell scanned over a stored sequence with episode resets, on a CPU, with a hand-written backward pass.

On a CPU, torch's multi-step RNN kernel is a loop of cell operators recorded one by one by autograd, and the
backward of its per-step slices of the input projection writes a zero tensor of the whole projection for each
step (work quadratic in the sequence's length). :func:`gru_scan` and :func:`lstm_scan` are one autograd node
each instead:

- forward: the input projections of all steps in one matmul, then per step one matmul with the recurrent
  weights and the gates' elementwise arithmetic;
- backward: the same loop in reverse, from the gates the forward pass kept; the weight gradients are one matmul
  each over all steps.

A policy's cell is small (a batch of a few envs, 64 units), so each step's elementwise arithmetic costs its
operators' dispatch rather than its arithmetic. The loops therefore run it on NumPy views of the tensors' memory
(an operator on a few hundred numbers costs far less to call there), and their matmuls stay torch's, which keep
to ``torch.set_num_threads``. The logistic function is evaluated as ``(1 + tanh(x / 2)) / 2``, which never
overflows (for the LSTM, with its g gate's tanh, in one pass over all four gates).

Where a C compiler is at hand, both loops run in C instead (:mod:`dpfrl.perf.native`, ``rnn_kernels.c``), for
cells of up to :data:`NATIVE_MAX_UNITS` units: one call per pass with no Python per step; its own matmul and
exp, so the result equals the NumPy loops' up to float rounding. Larger cells keep torch's matmuls (its BLAS is
faster there); ``DPFRL_NATIVE=0`` or ``native=False`` keeps the NumPy loops.

The state is multiplied by ``keep [T, B]`` (0 where an episode starts, 1 elsewhere) before each step, so the scan
equals the step loop ``h = cell(x_t, h * keep_t)`` (:mod:`dpfrl.networks.fused_rnn`) up to float rounding. The
equations and gate orders are torch's ``nn.GRUCell`` and ``nn.LSTMCell``. The scan runs in float32 (under autocast
too, as torch's RNN kernels do on a CPU), or float64.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.autograd.function import once_differentiable

from dpfrl.perf.native import as_pointer, rnn_kernels

__all__ = ["NATIVE_MAX_UNITS", "gru_scan", "lstm_scan", "native_scan_available"]

NATIVE_MAX_UNITS = 128
"""The largest cell the C loops run; above it, torch's matmuls (its BLAS) beat the loops' own."""


def _resets(keep: torch.Tensor) -> list[bool]:
    """Per step, whether any env's state is reset before it (one host transfer for the whole sequence)."""
    return (keep == 0).any(dim=1).tolist()


def _starts(h0: torch.Tensor, out: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """The state each step starts from, after its reset: ``[h0, out_0, ..., out_{T-2}] * keep``."""
    return torch.cat([h0[None], out[:-1]]) * keep[..., None]


def _np(t: torch.Tensor) -> np.ndarray:
    """A NumPy view of ``t``'s memory (no copy)."""
    return t.detach().numpy()


def _tanh_gates_(a: np.ndarray, scale, shift) -> None:
    """``tanh(a scale) scale + shift`` in place: the logistic function where ``scale = shift = 1/2``
    (``(1 + tanh(a / 2)) / 2``), tanh where ``scale = 1, shift = 0``; scalars or one value per unit."""
    np.multiply(a, scale, out=a)
    np.tanh(a, out=a)
    np.multiply(a, scale, out=a)
    np.add(a, shift, out=a)


def _lstm_gate_scale(hid: int, dtype) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_tanh_gates_`'s ``scale`` and ``shift`` for an LSTM's gates in torch's order i, f, g, o: the logistic
    of i, f and o, tanh of g."""
    scale = np.full(4 * hid, 0.5, dtype=dtype)
    scale[2 * hid:3 * hid] = 1.0
    return scale, np.where(scale == 1.0, 0.0, 0.5).astype(dtype)


class _State:
    """The recurrent state between steps: a tensor and a NumPy view of its memory."""

    def __init__(self, t: torch.Tensor):
        self.t, self.a = t, _np(t)

    def reset(self, keep: np.ndarray) -> None:
        """The state times the step's ``keep``, into new memory (the tensor it came from belongs to the caller)."""
        t = torch.empty_like(self.t)
        self.t, self.a = t, np.multiply(self.a, keep, out=_np(t))

    def set(self, t: torch.Tensor, a: np.ndarray) -> None:
        self.t, self.a = t, a


def _input_and_weight_grads(ctx, x, prev, w_ih, d_in, d_rec):
    """The gradients of ``x``, ``W_ih``, ``W_hh``, ``b_ih`` and ``b_hh``, each one matmul or sum over all steps, from
    the gradients of the input projections ``d_in [T, B, G]`` and of the recurrent ones ``d_rec`` (None: the same,
    as in an LSTM, whose two projections are summed before the gates); ``prev [T, B, H]``: the step-start states."""
    t_len, b, hid = prev.shape
    flat_in = d_in.view(t_len * b, -1)
    flat_rec = flat_in if d_rec is None else d_rec.view(t_len * b, -1)
    d_x = (flat_in @ w_ih).view_as(x) if ctx.needs_input_grad[0] else None
    d_b_in = flat_in.sum(0)
    d_b_rec = d_b_in if d_rec is None else flat_rec.sum(0)
    return d_x, flat_in.t() @ x.reshape(t_len * b, -1), flat_rec.t() @ prev.reshape(t_len * b, hid), d_b_in, d_b_rec


class _GRUScan(torch.autograd.Function):
    """``nn.GRUCell`` over ``[T, B]`` steps with resets; keeps the gates, recurrent projections and step-start states."""

    @staticmethod
    def forward(ctx, x, h0, keep, w_ih, w_hh, b_ih, b_hh):
        t_len, b = keep.shape
        hid = w_hh.shape[1]
        gi = _np(torch.addmm(b_ih, x.reshape(t_len * b, -1), w_ih.t()).view(t_len, b, 3 * hid))
        gh, rz, n, out = (x.new_empty(t_len, b, k * hid) for k in (3, 2, 1, 1))
        gh_a, rz_a, n_a, out_a = _np(gh), _np(rz), _np(n), _np(out)
        gh_l, out_l = gh.unbind(0), out.unbind(0)  # per-step tensor views, made at once
        keep_a = _np(keep)[..., None]
        resets, w_hh_t, b_hh, h = _resets(keep), w_hh.detach().t(), b_hh.detach(), _State(h0.detach())
        for t in range(t_len):
            if resets[t]:
                h.reset(keep_a[t])
            torch.addmm(b_hh, h.t, w_hh_t, out=gh_l[t])
            a = np.add(gi[t, :, :2 * hid], gh_a[t, :, :2 * hid], out=rz_a[t])
            _tanh_gates_(a, 0.5, 0.5)  # the logistic of [r, z]
            c = np.multiply(a[:, :hid], gh_a[t, :, 2 * hid:], out=n_a[t])
            np.add(c, gi[t, :, 2 * hid:], out=c)
            np.tanh(c, out=c)
            o = np.subtract(h.a, c, out=out_a[t])  # h' = n + z (h - n)
            np.multiply(o, a[:, hid:], out=o)
            np.add(o, c, out=o)
            h.set(out_l[t], o)
        ctx.save_for_backward(x, keep, w_ih, w_hh, _starts(h0, out, keep), rz, n, gh[..., 2 * hid:])
        ctx.resets = resets
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        x, keep, w_ih, w_hh, prev, rz, n, gh_n = ctx.saved_tensors
        t_len, b, hid = prev.shape
        r, z = rz[..., :hid], rz[..., hid:]
        d_an = (1 - z) * (1 - n * n)  # d a_n / d h', per unit of the step's output gradient
        per_dh = torch.cat([d_an * gh_n * r * (1 - r), (prev - n) * z * (1 - z), d_an * r], dim=-1)  # d gh / d h'
        dh_all, d_gh, carry = x.new_empty(t_len, b, hid), x.new_empty(t_len, b, 3 * hid), x.new_zeros(b, hid)
        per_a, dh_a, d_gh_a, z_a = _np(per_dh).reshape(t_len, b, 3, hid), _np(dh_all), _np(d_gh), _np(z)
        grad_a, carry_a, keep_a = _np(grad_out.contiguous()), _np(carry), _np(keep)[..., None]
        through_z, d_gh_l = np.empty_like(carry_a), d_gh.unbind(0)
        for t in reversed(range(t_len)):
            dh = np.add(grad_a[t], carry_a, out=dh_a[t])
            np.multiply(per_a[t], dh[:, None, :], out=d_gh_a[t].reshape(b, 3, hid))
            torch.mm(d_gh_l[t], w_hh, out=carry)
            np.multiply(dh, z_a[t], out=through_z)
            np.add(carry_a, through_z, out=carry_a)
            if ctx.resets[t]:
                np.multiply(carry_a, keep_a[t], out=carry_a)
        d_gi = torch.cat([d_gh[..., :2 * hid], dh_all * d_an], dim=-1)
        d_x, d_w_ih, d_w_hh, d_b_ih, d_b_hh = _input_and_weight_grads(ctx, x, prev, w_ih, d_gi, d_gh)
        return d_x, carry, None, d_w_ih, d_w_hh, d_b_ih, d_b_hh


class _LSTMScan(torch.autograd.Function):
    """``nn.LSTMCell`` over ``[T, B]`` steps with resets; keeps the gates, ``tanh(c)`` and step-start states."""

    @staticmethod
    def forward(ctx, x, h0, c0, keep, w_ih, w_hh, b_ih, b_hh):
        t_len, b = keep.shape
        hid = w_hh.shape[1]
        gx = torch.addmm(b_ih + b_hh, x.reshape(t_len * b, -1), w_ih.t()).view(t_len, b, 4 * hid)
        gates, c_all, tanh_c, out = (x.new_empty(t_len, b, k * hid) for k in (4, 1, 1, 1))
        gates_a, c_a, tanh_a, out_a = _np(gates), _np(c_all), _np(tanh_c), _np(out)
        gates_l, c_l, out_l = gates.unbind(0), c_all.unbind(0), out.unbind(0)
        keep_a = _np(keep)[..., None]
        resets, w_hh_t, h, c = _resets(keep), w_hh.detach().t(), _State(h0.detach()), _State(c0.detach())
        scale, shift = _lstm_gate_scale(hid, gates_a.dtype)
        gx_l, ig = gx.unbind(0), np.empty((b, hid), dtype=gates_a.dtype)
        for t in range(t_len):
            if resets[t]:
                h.reset(keep_a[t])
                c.reset(keep_a[t])
            torch.addmm(gx_l[t], h.t, w_hh_t, out=gates_l[t])
            g = gates_a[t]  # torch's gate order: i, f, g, o
            _tanh_gates_(g, scale, shift)
            c_t = np.multiply(g[:, hid:2 * hid], c.a, out=c_a[t])  # c' = f c + i g
            np.multiply(g[:, :hid], g[:, 2 * hid:3 * hid], out=ig)
            np.add(c_t, ig, out=c_t)
            np.tanh(c_t, out=tanh_a[t])
            np.multiply(g[:, 3 * hid:], tanh_a[t], out=out_a[t])
            h.set(out_l[t], out_a[t])
            c.set(c_l[t], c_t)
        ctx.save_for_backward(x, keep, w_ih, w_hh, _starts(h0, out, keep), _starts(c0, c_all, keep), gates, tanh_c)
        ctx.resets = resets
        return out, c_all[-1].clone()

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out, grad_c_last):
        x, keep, w_ih, w_hh, prev_h, prev_c, gates, tanh_c = ctx.saved_tensors
        t_len, b, hid = prev_h.shape
        i, f, g, o = gates.chunk(4, dim=-1)
        dc_per_dh = o * (1 - tanh_c * tanh_c)
        per_d = torch.cat([g * i * (1 - i), prev_c * f * (1 - f), i * (1 - g * g), tanh_c * o * (1 - o)], dim=-1)
        d_pre, carry_h = x.new_empty(t_len, b, 4 * hid), x.new_zeros(b, hid)
        per_a, d_pre_a = _np(per_d).reshape(t_len, b, 4, hid), _np(d_pre).reshape(t_len, b, 4, hid)
        grad_a, dcdh_a, f_a, keep_a = _np(grad_out.contiguous()), _np(dc_per_dh), _np(f.contiguous()), _np(keep)[..., None]
        carry_h_a, carry_c = _np(carry_h), _np(grad_c_last).copy()
        dh, dc, d_pre_l = np.empty_like(carry_h_a), np.empty_like(carry_h_a), d_pre.unbind(0)
        for t in reversed(range(t_len)):
            np.add(grad_a[t], carry_h_a, out=dh)
            np.multiply(dh, dcdh_a[t], out=dc)
            np.add(dc, carry_c, out=dc)
            np.multiply(per_a[t, :, :3], dc[:, None, :], out=d_pre_a[t, :, :3])
            np.multiply(per_a[t, :, 3], dh, out=d_pre_a[t, :, 3])
            torch.mm(d_pre_l[t], w_hh, out=carry_h)
            np.multiply(dc, f_a[t], out=carry_c)
            if ctx.resets[t]:
                np.multiply(carry_h_a, keep_a[t], out=carry_h_a)
                np.multiply(carry_c, keep_a[t], out=carry_c)
        d_x, d_w_ih, d_w_hh, d_b, _ = _input_and_weight_grads(ctx, x, prev_h, w_ih, d_pre, None)
        return d_x, carry_h, torch.from_numpy(carry_c), None, d_w_ih, d_w_hh, d_b, d_b


class _GRUNative(torch.autograd.Function):
    """:class:`_GRUScan` with both per-step loops in C (:mod:`dpfrl.perf.native`)."""

    @staticmethod
    def forward(ctx, x, h0, keep, w_ih, w_hh, b_ih, b_hh):
        t_len, b = keep.shape
        hid = w_hh.shape[1]
        gi = torch.addmm(b_ih, x.reshape(t_len * b, -1), w_ih.t())
        prev, rz, n, gh_n, out = (x.new_empty(t_len, b, k * hid) for k in (1, 2, 1, 1, 1))
        scratch, w_hh_t = x.new_empty(b, 3 * hid), w_hh.detach().t().contiguous()
        _kernel("gru_forward", x)(t_len, b, hid, *map(as_pointer, (gi, w_hh_t, b_hh, h0, keep, prev, rz, n, gh_n,
                                                                    out, scratch)))
        ctx.save_for_backward(x, keep, w_ih, w_hh, prev, rz, n, gh_n)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        x, keep, w_ih, w_hh, prev, rz, n, gh_n = ctx.saved_tensors
        t_len, b, hid = prev.shape
        d_gi, d_gh, carry = x.new_empty(t_len, b, 3 * hid), x.new_empty(t_len, b, 3 * hid), x.new_zeros(b, hid)
        _kernel("gru_backward", x)(t_len, b, hid, *map(as_pointer, (grad_out.contiguous(), prev, rz, n, gh_n,
                                                                     w_hh, keep, d_gi, d_gh, carry)))
        d_x, d_w_ih, d_w_hh, d_b_ih, d_b_hh = _input_and_weight_grads(ctx, x, prev, w_ih, d_gi, d_gh)
        return d_x, carry, None, d_w_ih, d_w_hh, d_b_ih, d_b_hh


class _LSTMNative(torch.autograd.Function):
    """:class:`_LSTMScan` with both per-step loops in C (:mod:`dpfrl.perf.native`)."""

    @staticmethod
    def forward(ctx, x, h0, c0, keep, w_ih, w_hh, b_ih, b_hh):
        t_len, b = keep.shape
        hid = w_hh.shape[1]
        gx = torch.addmm(b_ih + b_hh, x.reshape(t_len * b, -1), w_ih.t())
        prev_h, prev_c, c_all, tanh_c, out = (x.new_empty(t_len, b, hid) for _ in range(5))
        gates, scratch, w_hh_t = x.new_empty(t_len, b, 4 * hid), x.new_empty(b, 4 * hid), w_hh.detach().t().contiguous()
        _kernel("lstm_forward", x)(t_len, b, hid, *map(as_pointer, (gx, w_hh_t, h0, c0, keep, prev_h, prev_c, gates,
                                                                     c_all, tanh_c, out, scratch)))
        ctx.save_for_backward(x, keep, w_ih, w_hh, prev_h, prev_c, gates, tanh_c)
        return out, c_all[-1].clone()

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out, grad_c_last):
        x, keep, w_ih, w_hh, prev_h, prev_c, gates, tanh_c = ctx.saved_tensors
        t_len, b, hid = prev_h.shape
        d_pre, carry_h, carry_c = x.new_empty(t_len, b, 4 * hid), x.new_zeros(b, hid), grad_c_last.contiguous().clone()
        _kernel("lstm_backward", x)(t_len, b, hid, *map(as_pointer, (grad_out.contiguous(), prev_c, gates, tanh_c,
                                                                      w_hh, keep, d_pre, carry_h, carry_c)))
        d_x, d_w_ih, d_w_hh, d_b, _ = _input_and_weight_grads(ctx, x, prev_h, w_ih, d_pre, None)
        return d_x, carry_h, carry_c, None, d_w_ih, d_w_hh, d_b, d_b


def _kernel(name: str, x: torch.Tensor):
    """The C loop ``name`` for ``x``'s dtype."""
    return getattr(rnn_kernels(), f"{name}_{'f64' if x.dtype == torch.float64 else 'f32'}")


def native_scan_available() -> bool:
    """Whether the scans can run their loops in C (a C compiler is at hand; :mod:`dpfrl.perf.native`)."""
    return rnn_kernels() is not None


def _use_native(hid: int, native: bool | None) -> bool:
    """``native``: True or False forces the choice; None: C loops for cells up to :data:`NATIVE_MAX_UNITS`."""
    if native is None:
        return hid <= NATIVE_MAX_UNITS and native_scan_available()
    if native and not native_scan_available():
        raise RuntimeError("the native RNN scan needs a C compiler (cc, gcc or clang, or $CC) and DPFRL_NATIVE unset")
    return native


def _cpu_float(*tensors: torch.Tensor) -> list[torch.Tensor]:
    """``tensors`` as contiguous float32 (float64 stays float64)."""
    return [(t if t.dtype == torch.float64 else t.float()).contiguous() for t in tensors]


def _refuse_off_cpu(x: torch.Tensor) -> None:
    if x.device.type != "cpu":
        raise ValueError(f"the RNN scan runs on a CPU, not {x.device.type}; use fused_rnn(method='kernel') there")


def gru_scan(cell: torch.nn.GRUCell, x: torch.Tensor, h0: torch.Tensor, keep: torch.Tensor,
             native: bool | None = None) -> torch.Tensor:
    """The GRU ``cell`` over ``x [T, B, D]`` from ``h0 [B, H]``, the state multiplied by ``keep [T, B]`` before
    each step; the hidden states of every step ``[T, B, H]``. CPU tensors only. ``native``: run the loops in C
    (True), on NumPy (False), or choose by the cell's size and a compiler's presence (None)."""
    _refuse_off_cpu(x)
    scan = _GRUNative if _use_native(cell.hidden_size, native) else _GRUScan
    with torch.autocast("cpu", enabled=False):
        args = _cpu_float(x, h0, keep, cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh)
        return scan.apply(*args)


def lstm_scan(cell: torch.nn.LSTMCell, x: torch.Tensor, h0: torch.Tensor, c0: torch.Tensor,
              keep: torch.Tensor, native: bool | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The LSTM ``cell`` over ``x [T, B, D]`` from ``(h0, c0)``, the state multiplied by ``keep [T, B]`` before
    each step; the hidden states of every step ``[T, B, H]`` and the last cell state ``[B, H]``. CPU tensors only.
    ``native``: as for :func:`gru_scan`."""
    _refuse_off_cpu(x)
    scan = _LSTMNative if _use_native(cell.hidden_size, native) else _LSTMScan
    with torch.autocast("cpu", enabled=False):
        args = _cpu_float(x, h0, c0, keep, cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh)
        return scan.apply(*args)
