"""PPO's optimiser fast path: the network's parameters in one flat tensor, for Adam and gradient
clipping (the algorithm itself reads top to bottom in common/ppo.py).

For nets this small the optimiser's cost is per-tensor overhead, not arithmetic: Adam on one
flat tensor is a few kernels, against ~10 for each of the 13 parameter tensors, and computes the
same floats (it is elementwise). docs/studies/performance.md has the measurements.
"""

from __future__ import annotations

import torch
import torch.nn as nn


def flatten_parameters(model: nn.Module) -> tuple[nn.Parameter, list[torch.Tensor]]:
    """Re-home `model`'s parameters, and their gradients, in two contiguous buffers.

    Returns the flat parameter (its `.grad` is the flat gradient) and the per-tensor gradient
    views. Backward accumulates into the views in place, so gradients must be zeroed with
    `.zero_()`, never set to None (`zero_grad()`'s default).
    """
    params = list(model.parameters())
    flat = nn.Parameter(torch.cat([p.detach().reshape(-1) for p in params]))
    flat.grad = torch.zeros_like(flat)
    grad_views, offset = [], 0
    for p in params:
        p.data = flat.data[offset:offset + p.numel()].view_as(p)
        p.grad = flat.grad[offset:offset + p.numel()].view_as(p)
        grad_views.append(p.grad)
        offset += p.numel()
    return flat, grad_views


def clip_gradient(flat: nn.Parameter, grad_views: list[torch.Tensor], max_norm: float) -> None:
    """nn.utils.clip_grad_norm_ over the model's parameters, with the same floats: the norm of the
    per-tensor norms, then one multiply on the flat gradient."""
    grad_norm = nn.utils.get_total_norm(grad_views, foreach=True)
    nn.utils.clip_grads_with_norm_([flat], max_norm, grad_norm, foreach=True)
