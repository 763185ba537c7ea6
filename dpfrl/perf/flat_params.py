"""A module's parameters laid out end to end in one buffer, each parameter a view of its part.

A small policy has a few dozen parameter tensors of a few thousand numbers each. An optimiser step over them, a
gradient norm and a finite check are then each a few operators per tensor, and on a CPU their cost is the operators'
dispatch rather than their arithmetic. With the parameters in one buffer (:func:`flatten_parameters`) the
optimisers of :mod:`dpfrl.perf.optim` keep their state in one buffer per quantity too and step all parameters
with one operator per line of the update (:func:`flat_view` finds such a layout). Nothing else changes: every
parameter is still its own ``nn.Parameter`` with its own shape, gradient and ``state_dict`` entry, and
``load_state_dict`` copies into the views in place.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["flat_view", "flatten_parameters"]


def flatten_parameters(module: nn.Module) -> torch.Tensor | None:
    """Move every parameter of ``module`` into one contiguous 1-D buffer, in ``module.parameters()`` order, and
    return it; None (nothing moved) when the parameters do not share one dtype and device, or there are none."""
    params = list(module.parameters())
    if not params or len({(p.dtype, p.device) for p in params}) > 1:
        return None
    flat = torch.cat([p.detach().reshape(-1) for p in params])
    offset = 0
    for p in params:
        p.data = flat[offset:offset + p.numel()].view_as(p)
        offset += p.numel()
    return flat


def flat_view(tensors: list[torch.Tensor]) -> torch.Tensor | None:
    """A 1-D view of the memory that ``tensors`` cover when they lie contiguous and end to end, in order, in one
    storage (as :func:`flatten_parameters` lays them out); else None."""
    if not tensors:
        return None
    first = tensors[0]
    storage, offset = first.untyped_storage().data_ptr(), first.storage_offset()
    end = offset
    for t in tensors:
        if (t.untyped_storage().data_ptr() != storage or t.storage_offset() != end or not t.is_contiguous()
                or t.dtype != first.dtype):
            return None
        end += t.numel()
    return first.detach().as_strided((end - offset,), (1,), offset)
