"""The default kernel of every model: a scaled RBF with one lengthscale per input dimension."""

from __future__ import annotations

import torch
from gpytorch.kernels import RBFKernel, ScaleKernel

__all__ = ["default_kernel"]


def default_kernel(num_inputs: int, batch_shape: torch.Size, *, lengthscale: float,
                   outputscale: float, dtype: torch.dtype) -> ScaleKernel:
    """``ScaleKernel(RBFKernel(ard_num_dims=num_inputs))`` batched over ``batch_shape``.

    The paper's θ = 0.5 is the initial lengthscale (in standardised input units).
    """
    kernel = ScaleKernel(RBFKernel(ard_num_dims=num_inputs, batch_shape=batch_shape),
                         batch_shape=batch_shape).to(dtype)
    kernel.base_kernel.lengthscale = torch.full_like(kernel.base_kernel.lengthscale, lengthscale)
    kernel.outputscale = torch.full_like(kernel.outputscale, outputscale)
    return kernel
