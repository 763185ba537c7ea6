"""The particle filter's steps over a stored sequence as one autograd node, its loops in C, with a hand-written backward.

An update re-runs each stored sequence through the belief (:meth:`ParticleFilter.sequence`). Step by step, a
belief of a few envs and particles costs its operators' dispatch rather than its arithmetic: dozens of small
operators per step, recorded one by one by autograd. :func:`filter_scan` runs all T steps in one call of
``pf_kernels.c`` (:mod:`dpfrl.perf.native`) instead, and its backward in one more, from the gates, the particles
and the resampling draws the forward kept; the weight gradients are one matmul each over all steps.

It covers the paper's configuration of the belief: the PF-GRU transition (tanh, or the ReLU candidate), the linear
discriminative f_obs, and soft-resampling or none, on float32 or float64 CPU tensors outside autocast.
:func:`scan_applies` says whether a filter's configuration is one of those; the others keep the operator-by-operator
step. The function is the same as the step's, with its sums in another order and exp and log as polynomials
(``kernels_common.h``): equal up to float rounding (``tests/test_filter_scan.py``), and a draw whose uniform lies
within rounding of a boundary of the proposal's CDF can pick the neighbouring particle.
"""

from __future__ import annotations

import ctypes

import torch
from torch.autograd.function import once_differentiable

from dpfrl.belief.compatibility import CompatibilityFunction
from dpfrl.belief.noise import StepNoise
from dpfrl.belief.transition import PFGRUCell
from dpfrl.perf.native import as_pointer, pf_kernels

__all__ = ["filter_scan", "scan_applies"]


def scan_applies(transition, compatibility, x: torch.Tensor) -> bool:
    """Whether :func:`filter_scan` computes this filter's steps for inputs like ``x``: a PF-GRU transition, the
    linear f_obs, a float32 or float64 CPU tensor outside autocast, and the C loops built."""
    return (type(transition) is PFGRUCell and type(compatibility) is CompatibilityFunction
            and compatibility.out is None and x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64)
            and not torch.is_autocast_enabled("cpu") and pf_kernels() is not None)


def filter_scan(transition: PFGRUCell, compatibility: CompatibilityFunction, trans_x: torch.Tensor,
                fobs_x: torch.Tensor, noise: StepNoise, keep: torch.Tensor, particles: torch.Tensor, log_weights: torch.Tensor,
                resample: bool, alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The beliefs after each of T steps, ``(particles [T, B, K, H], log_weights [T, B, K])``, from the transition's
    and f_obs's input projections of all steps (``trans_x [T, B, 4H]``, ``fobs_x [T, B, 1]``), the stored
    ``noise`` (``transition [T, B, K, H]``, ``uniforms [T, B, K]``), ``keep [T, B]`` (0 where an episode starts
    before the step) and the belief before the first step."""
    cell = transition
    return _FilterScan.apply(trans_x, fobs_x[..., 0], particles, log_weights, cell.h_proj.weight, cell.n_proj.weight,
                             compatibility.h_proj.weight, noise.transition, noise.uniforms, keep,
                             (cell.min_std, 1 if cell.activation == "relu" else 0, bool(resample), float(alpha)))


def _float(t: torch.Tensor, value: float):
    """``value`` as the C type of ``t``'s dtype (ctypes passes no float argument unconverted)."""
    return ctypes.c_double(value) if t.dtype == torch.float64 else ctypes.c_float(value)


def _kernel(name: str, t: torch.Tensor):
    """The C function ``name`` for ``t``'s dtype."""
    return getattr(pf_kernels(), f"{name}_{'f64' if t.dtype == torch.float64 else 'f32'}")


class _FilterScan(torch.autograd.Function):
    """T steps of PF-GRU, linear f_obs and soft-resampling; keeps what :meth:`backward` reads."""

    @staticmethod
    def forward(ctx, xp, fp, h0, lw0, w_h, w_n, w_f, eps, uniforms, keep, options):
        min_std, act, resample, alpha = options
        t_len, b, k, hid = eps.shape
        dtype = xp.dtype
        xp, fp, h0, lw0, eps, uniforms = (t.detach().to(dtype).contiguous() for t in (xp, fp, h0, lw0, eps, uniforms))
        keep = keep.to(dtype).contiguous()
        w_h, w_n, w_f = (w.detach().to(dtype).contiguous() for w in (w_h, w_n, w_f))
        w_h_t, w_n_t = w_h.t().contiguous(), w_n.t().contiguous()  # named: they must outlive the call
        shape4, shape3 = (t_len, b, k, hid), (t_len, b, k)
        prev, act_n, hn, out = (xp.new_empty(shape4) for _ in range(4))
        gates = xp.new_empty(t_len, b, k, 3 * hid)
        lw1, coef, out_lw = (xp.new_empty(shape3) for _ in range(3))
        idx = torch.zeros(shape3, dtype=torch.int32)
        scratch = xp.new_empty(b * k * 5 * hid)
        _kernel("pf_forward", xp)(
            t_len, b, k, hid, act, int(resample), _float(xp, alpha), _float(xp, min_std),
            *map(as_pointer, (xp, fp, eps, uniforms, keep, h0, lw0, w_h_t, w_n_t, w_f, prev, gates, act_n, hn, lw1,
                              coef, idx, out, out_lw, scratch)))
        ctx.save_for_backward(w_h, w_n, w_f, eps, keep, prev, gates, act_n, hn, lw1, coef, idx, out_lw)
        ctx.options = (act, resample)
        return out, out_lw

    @staticmethod
    @once_differentiable
    def backward(ctx, g_out, g_lw):
        w_h, w_n, w_f, eps, keep, prev, gates, act_n, hn, lw1, coef, idx, out_lw = ctx.saved_tensors
        act, resample = ctx.options
        t_len, b, k, hid = prev.shape
        g_out = torch.zeros_like(prev) if g_out is None else g_out.to(prev.dtype).contiguous()
        g_lw = torch.zeros_like(lw1) if g_lw is None else g_lw.to(prev.dtype).contiguous()
        d_gates, d_n = torch.empty_like(gates), torch.empty_like(prev)
        d_logf, carry_h, carry_lw = torch.empty_like(lw1), prev.new_zeros(b, k, hid), prev.new_zeros(b, k)
        scratch = prev.new_empty(b * k * 2 * hid)
        _kernel("pf_backward", prev)(
            t_len, b, k, hid, act, int(resample),
            *map(as_pointer, (g_out, g_lw, eps, keep, w_h, w_n, w_f, prev, gates, act_n, lw1, coef, idx, out_lw,
                              d_gates, d_n, d_logf, carry_h, carry_lw, scratch)))
        flat_prev = prev.view(-1, hid)
        d_w_h = d_gates.view(-1, 3 * hid).t() @ flat_prev
        d_w_n = d_n.view(-1, hid).t() @ (gates[..., hid:2 * hid] * prev).view(-1, hid)
        d_w_f = (d_logf.view(1, -1) @ hn.view(-1, hid)).view_as(w_f)
        d_xp = torch.cat([d_gates.sum(2), d_n.sum(2)], dim=-1)
        return d_xp, d_logf.sum(2), carry_h, carry_lw, d_w_h, d_w_n, d_w_f, None, None, None, None
