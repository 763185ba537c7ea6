"""A GRU or LSTM cell scanned over a stored sequence with episode resets, with a hand-written backward pass.

On a CPU, torch's multi-step RNN kernel is a loop of cell operators recorded one by one by autograd, and the
backward of its per-step slices of the input projection writes a zero tensor of the whole projection for each
step (work quadratic in the sequence's length). :func:`gru_scan` and :func:`lstm_scan` are one autograd node
each instead:

- forward: the input projections of all steps in one matmul, then per step one matmul with the recurrent
  weights and a few elementwise operators, none of them recorded by autograd;
- backward: the same loop in reverse, from the gates the forward pass kept; the weight gradients are one matmul
  each over all steps.

The state is multiplied by ``keep [T, B]`` (0 where an episode starts, 1 elsewhere) before each step, so the scan
equals the step loop ``h = cell(x_t, h * keep_t)`` (:mod:`dpfrl.networks.fused_rnn`) up to float rounding. The
equations and gate orders are torch's ``nn.GRUCell`` and ``nn.LSTMCell``. The scan runs in float32 (under autocast
too, as torch's RNN kernels do on a CPU).
"""

from __future__ import annotations

import torch

__all__ = ["gru_scan", "lstm_scan"]


def _resets(keep: torch.Tensor) -> list[bool]:
    """Per step, whether any env's state is reset before it (one host transfer for the whole sequence)."""
    return (keep == 0).any(dim=1).tolist()


def _starts(h0: torch.Tensor, out: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """The state each step starts from, after its reset: ``[h0, out_0, ..., out_{T-2}] * keep``."""
    return torch.cat([h0[None], out[:-1]]) * keep[..., None]


class _GRUScan(torch.autograd.Function):
    """``nn.GRUCell`` over ``[T, B]`` steps with resets; keeps the gates, candidates and step-start states."""

    @staticmethod
    def forward(ctx, x, h0, keep, w_ih, w_hh, b_ih, b_hh):
        t_len, b = keep.shape
        hid = w_hh.shape[1]
        gi = torch.addmm(b_ih, x.reshape(t_len * b, -1), w_ih.t()).view(t_len, b, 3 * hid)
        gi_rz, gi_n = gi[..., :2 * hid].contiguous().unbind(0), gi[..., 2 * hid:].contiguous().unbind(0)
        rz, n, out = (x.new_empty(t_len, b, k * hid) for k in (2, 1, 1))
        rz_l, n_l, out_l = rz.unbind(0), n.unbind(0), out.unbind(0)
        r, z = rz[..., :hid].unbind(0), rz[..., hid:].unbind(0)
        keep_l = keep[..., None].unbind(0)
        resets, w_hh_t, h, gh = _resets(keep), w_hh.t(), h0, []
        for t in range(t_len):
            if resets[t]:
                h = h * keep_l[t]
            gh.append(torch.addmm(b_hh, h, w_hh_t))
            torch.add(gi_rz[t], gh[t][:, :2 * hid], out=rz_l[t]).sigmoid_()
            torch.addcmul(gi_n[t], r[t], gh[t][:, 2 * hid:], out=n_l[t]).tanh_()
            h = torch.lerp(n_l[t], h, z[t], out=out_l[t])  # (1 - z) n + z h
        gh_n = torch.stack(gh)[..., 2 * hid:]
        ctx.save_for_backward(x, keep, w_ih, w_hh, _starts(h0, out, keep), rz, n, gh_n)
        ctx.resets = resets
        return out

    @staticmethod
    def backward(ctx, grad_out):
        x, keep, w_ih, w_hh, prev, rz, n, gh_n = ctx.saved_tensors
        t_len, b, hid = prev.shape
        r, z = rz[..., :hid], rz[..., hid:]
        d_an = (1 - z) * (1 - n * n)  # d a_n / d h', per unit of the step's output gradient
        per_dh = torch.cat([d_an * gh_n * r * (1 - r), (prev - n) * z * (1 - z), d_an * r], dim=-1)  # d gh / d h'
        dh_all = x.new_empty(t_len, b, hid)
        dh_l, grad_l, z_l, per_l = dh_all.unbind(0), grad_out.unbind(0), z.unbind(0), per_dh.unbind(0)
        keep_l = keep[..., None].unbind(0)
        carry = torch.zeros_like(prev[0])
        for t in reversed(range(t_len)):
            dh = torch.add(grad_l[t], carry, out=dh_l[t])
            carry = torch.addmm(dh * z_l[t], dh.repeat(1, 3) * per_l[t], w_hh)
            if ctx.resets[t]:
                carry = carry * keep_l[t]
        d_gh = per_dh * dh_all.repeat(1, 1, 3)
        d_gi = torch.cat([d_gh[..., :2 * hid], dh_all * d_an], dim=-1)
        flat_gi, flat_gh = d_gi.view(t_len * b, -1), d_gh.view(t_len * b, -1)
        d_x = (flat_gi @ w_ih).view_as(x) if ctx.needs_input_grad[0] else None
        d_w_ih = flat_gi.t() @ x.reshape(t_len * b, -1)
        d_w_hh = flat_gh.t() @ prev.reshape(t_len * b, hid)
        return d_x, carry, None, d_w_ih, d_w_hh, flat_gi.sum(0), flat_gh.sum(0)


class _LSTMScan(torch.autograd.Function):
    """``nn.LSTMCell`` over ``[T, B]`` steps with resets; keeps the gates, ``tanh(c)`` and step-start states."""

    @staticmethod
    def forward(ctx, x, h0, c0, keep, w_ih, w_hh, b_ih, b_hh):
        t_len, b = keep.shape
        hid = w_hh.shape[1]
        gx = torch.addmm(b_ih + b_hh, x.reshape(t_len * b, -1), w_ih.t()).view(t_len, b, 4 * hid).unbind(0)
        pre, gates, c_all, tanh_c, out = (x.new_empty(t_len, b, k * hid) for k in (4, 4, 1, 1, 1))
        pre_l, gates_l, c_l, tanh_l, out_l = (v.unbind(0) for v in (pre, gates, c_all, tanh_c, out))
        i, f, g, o = (gates[..., k * hid:(k + 1) * hid].unbind(0) for k in range(4))  # torch's gate order
        pre_g = pre[..., 2 * hid:3 * hid].unbind(0)
        keep_l = keep[..., None].unbind(0)
        resets, w_hh_t, h, c = _resets(keep), w_hh.t(), h0, c0
        for t in range(t_len):
            if resets[t]:
                h, c = h * keep_l[t], c * keep_l[t]
            torch.addmm(gx[t], h, w_hh_t, out=pre_l[t])
            torch.sigmoid(pre_l[t], out=gates_l[t])
            torch.tanh(pre_g[t], out=g[t])
            c = torch.addcmul(f[t] * c, i[t], g[t], out=c_l[t])
            h = torch.mul(o[t], torch.tanh(c, out=tanh_l[t]), out=out_l[t])
        ctx.save_for_backward(x, keep, w_ih, w_hh, _starts(h0, out, keep), _starts(c0, c_all, keep), gates, tanh_c)
        ctx.resets = resets
        return out, c_all[-1].clone()

    @staticmethod
    def backward(ctx, grad_out, grad_c_last):
        x, keep, w_ih, w_hh, prev_h, prev_c, gates, tanh_c = ctx.saved_tensors
        t_len, b, hid = prev_h.shape
        i, f, g, o = gates.chunk(4, dim=-1)
        dc_per_dh = o * (1 - tanh_c * tanh_c)
        per_d = torch.cat([g * i * (1 - i), prev_c * f * (1 - f), i * (1 - g * g), tanh_c * o * (1 - o)], dim=-1)
        d_pre = x.new_empty(t_len, b, 4 * hid)
        d_pre_l, grad_l, per_l, dcdh_l, f_l = (v.unbind(0) for v in (d_pre, grad_out, per_d, dc_per_dh, f))
        keep_l = keep[..., None].unbind(0)
        carry_h = torch.zeros_like(prev_h[0])
        carry_c = grad_c_last.clone()
        for t in reversed(range(t_len)):
            dh = grad_l[t] + carry_h
            dc = torch.addcmul(carry_c, dh, dcdh_l[t])
            torch.mul(torch.cat([dc, dc, dc, dh], dim=1), per_l[t], out=d_pre_l[t])
            carry_h, carry_c = d_pre_l[t] @ w_hh, dc * f_l[t]
            if ctx.resets[t]:
                carry_h, carry_c = carry_h * keep_l[t], carry_c * keep_l[t]
        flat = d_pre.view(t_len * b, -1)
        d_x = (flat @ w_ih).view_as(x) if ctx.needs_input_grad[0] else None
        d_w_ih = flat.t() @ x.reshape(t_len * b, -1)
        d_w_hh = flat.t() @ prev_h.reshape(t_len * b, hid)
        d_b = flat.sum(0)
        return d_x, carry_h, carry_c, None, d_w_ih, d_w_hh, d_b, d_b


def _at_least_float32(*tensors: torch.Tensor) -> list[torch.Tensor]:
    return [t if t.dtype == torch.float64 else t.float() for t in tensors]


def gru_scan(cell: torch.nn.GRUCell, x: torch.Tensor, h0: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """The GRU ``cell`` over ``x [T, B, D]`` from ``h0 [B, H]``, the state multiplied by ``keep [T, B]`` before
    each step; the hidden states of every step ``[T, B, H]``."""
    with torch.autocast(x.device.type, enabled=False):
        args = _at_least_float32(x, h0, keep, cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh)
        return _GRUScan.apply(*args)


def lstm_scan(cell: torch.nn.LSTMCell, x: torch.Tensor, h0: torch.Tensor, c0: torch.Tensor,
              keep: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The LSTM ``cell`` over ``x [T, B, D]`` from ``(h0, c0)``, the state multiplied by ``keep [T, B]`` before
    each step; the hidden states of every step ``[T, B, H]`` and the last cell state ``[B, H]``."""
    with torch.autocast(x.device.type, enabled=False):
        args = _at_least_float32(x, h0, c0, keep, cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh)
        return _LSTMScan.apply(*args)
