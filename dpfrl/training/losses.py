"""Loss helpers shared by the algorithms: masked means and one guarded optimiser step."""

from __future__ import annotations

import math

import torch

from dpfrl.belief.contrastive import contrastive_loss
from dpfrl.errors import NonFiniteError

GRAD_CLIPS = ("global", "separate")
"""How the gradient norm is clipped (``AlgoConfig.grad_clip``)."""

__all__ = ["GRAD_CLIPS", "all_finite", "apply_gradients", "auxiliary_terms", "check_finite_state", "clip_grad_norm",
           "largest_magnitude", "masked_mean"]


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


def auxiliary_terms(model, out: dict[str, torch.Tensor], mask: torch.Tensor,
                    steps: int | None = None) -> tuple[torch.Tensor | None, dict[str, torch.Tensor]]:
    """The weighted contrastive loss on f_obs (``model.belief.contrastive_coef`` x InfoNCE,
    :mod:`dpfrl.belief.contrastive`) of a re-run or acting graph ``out`` over its last ``steps`` steps, and its
    logged terms ``contrastive_loss`` and ``contrastive_accuracy``; ``(None, {})`` when ``out`` has no
    ``fobs_*`` tensors (the option is off, or the model has no f_obs)."""
    if "fobs_particles" not in out:
        return None, {}
    cut = slice(-steps, None) if steps else slice(None)
    belief = model.config.belief
    loss, accuracy = contrastive_loss(model.core.filter.compatibility, out["fobs_particles"][cut],
                                      out["fobs_prior"][cut], out["fobs_input"][cut], mask,
                                      belief.contrastive_detach_particles)
    return belief.contrastive_coef * loss, {"contrastive_loss": loss, "contrastive_accuracy": accuracy}


def apply_gradients(model, optimizer, loss: torch.Tensor, max_grad_norm: float, grad_clip: str = "global",
                    scaler: torch.amp.GradScaler | None = None) -> float:
    """Backward, clip, step; returns the gradient's norm before clipping. ``grad_clip='global'`` clips the norm
    of all gradients together; 'separate' clips the critic's own parameters (``model.critic_parameters()``) and
    the rest each to ``max_grad_norm``. Raises NonFiniteError on NaN/inf: in the loss or the gradient norm
    (before stepping), or in the parameters or optimiser state after the step. With fp16's ``scaler`` the loss is
    scaled before the backward pass and a step whose scaled gradients overflowed is skipped, as GradScaler does."""
    if not math.isfinite(float(loss.detach())):
        raise NonFiniteError(f"non-finite loss ({float(loss.detach())})")
    params = [p for group in optimizer.param_groups for p in group["params"]]
    for p in params:  # optimizer.zero_grad(set_to_none=True), without its profiling hooks
        p.grad = None
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.unscale_(optimizer)
    else:
        loss.backward()
    if grad_clip == "separate":
        critic = {id(p) for p in model.critic_parameters()}
        groups = ([p for p in model.parameters() if id(p) not in critic], list(model.critic_parameters()))
        norms = [clip_grad_norm(group, max_grad_norm) for group in groups]
        grad_norm = torch.linalg.vector_norm(torch.stack(norms))
    else:
        grad_norm = clip_grad_norm(params, max_grad_norm)
    norm = float(grad_norm)
    if scaler is not None:
        scaler.step(optimizer)  # skipped when the scaled gradients overflowed
        scaler.update()
    elif not math.isfinite(norm):
        raise NonFiniteError(f"non-finite gradient norm ({norm})")
    else:
        optimizer.step()
    check_finite_state(model, optimizer)
    return norm


def clip_grad_norm(params: list[torch.Tensor], max_norm: float) -> torch.Tensor:
    """``torch.nn.utils.clip_grad_norm_(params, max_norm)``, the same bits (its norm of the per-tensor norms and its
    clipping factor) in four operator calls when the gradients share one device and dtype; torch's otherwise."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads or len({(g.device, g.dtype) for g in grads}) > 1 or grads[0].device.type not in ("cpu", "cuda") \
            or any(g.is_sparse for g in grads):
        return torch.nn.utils.clip_grad_norm_(params, max_norm)
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads, 2.0)), 2.0)
    torch._foreach_mul_(grads, torch.clamp(float(max_norm) / (total + 1e-6), max=1.0))
    return total


def _state_tensors(model, optimizer) -> list[torch.Tensor]:
    """The parameters and the optimiser's floating-point state; where the optimiser keeps them in flat buffers
    (:mod:`dpfrl.perf.optim`), those buffers: its parameters and state, all that a step changes."""
    flat = getattr(optimizer, "flat_tensors", lambda: None)()
    if flat is not None:
        return [t for t in flat if t.numel()]
    tensors = [p.detach() for p in model.parameters()]
    for state in optimizer.state.values():
        tensors.extend(v for v in state.values() if torch.is_tensor(v) and v.is_floating_point() and v.numel())
    return tensors


def _by_device(tensors: list[torch.Tensor]) -> list[list[torch.Tensor]]:
    groups: dict[torch.device, list[torch.Tensor]] = {}
    for t in tensors:
        groups.setdefault(t.device, []).append(t)
    return list(groups.values())


def largest_magnitude(tensors: list[torch.Tensor]) -> float:
    """max |x| over ``tensors``: NaN if any value is NaN, inf if any is infinite (exact; slower than :func:`all_finite`)."""
    if not tensors:
        return 0.0
    maxima = [torch.stack(torch._foreach_norm(group, float("inf"))).max().cpu() for group in _by_device(tensors)]
    return float(torch.stack(maxima).max())


def all_finite(tensors: list[torch.Tensor]) -> bool:
    """Whether every value of ``tensors`` is finite: one fused 2-norm per device and one sync; only when that
    sum is not finite (NaN/inf, or squares of huge finite values overflowing) the exact max |x| decides."""
    if not tensors:
        return True
    sums = [torch.stack(torch._foreach_norm(group)).sum().cpu() for group in _by_device(tensors)]
    if math.isfinite(float(torch.stack(sums).sum())):
        return True
    return math.isfinite(largest_magnitude(tensors))


def check_finite_state(model, optimizer=None) -> None:
    """Raise NonFiniteError when a parameter or an optimiser state tensor holds NaN or inf."""
    if all_finite([p.detach() for p in model.parameters()] if optimizer is None else _state_tensors(model, optimizer)):
        return
    params = [p.detach() for p in model.parameters()]
    if not all_finite(params):
        raise NonFiniteError(f"non-finite parameters (max |x| = {largest_magnitude(params)})")
    raise NonFiniteError("non-finite optimizer state")
