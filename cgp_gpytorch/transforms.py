"""Affine standardisation of inputs and outputs, saved with the model."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["Standardizer"]


class Standardizer(nn.Module):
    r"""Column-wise standardisation :math:`z = (v - \mu) / s`, with :math:`s = 1` for a constant column.

    :param data: ``[N, d]`` data whose column means and standard deviations are kept as buffers.
    :param enabled: if ``False`` the transform is the identity (mean 0, scale 1).
    """

    def __init__(self, data: torch.Tensor, enabled: bool = True):
        super().__init__()
        if enabled:
            mean = data.mean(0)
            scale = data.std(0) if data.shape[0] > 1 else torch.ones_like(mean)
            scale = torch.where(scale > 1e-12 * (1 + mean.abs()), scale, torch.ones_like(scale))
        else:
            mean = torch.zeros(data.shape[-1], dtype=data.dtype, device=data.device)
            scale = torch.ones_like(mean)
        self.register_buffer("mean", mean)
        self.register_buffer("scale", scale)

    def forward(self, value: torch.Tensor) -> torch.Tensor:
        """User units -> standardised units (``[..., d]``)."""
        return (value - self.mean) / self.scale

    def inverse(self, value: torch.Tensor) -> torch.Tensor:
        """Standardised units -> user units (``[..., d]``)."""
        return value * self.scale + self.mean

    def log_abs_det(self) -> torch.Tensor:
        r""":math:`\log|\det \partial v / \partial z| = \sum_j \log s_j` (a scalar)."""
        return self.scale.log().sum()
