"""arviz diagnostics of a fitted Dirichlet-process OMGP.

``az.from_pyro`` only reads MCMC runs; the DP-OMGP is fitted by SVI, so the groups are built here
from independent draws of the guide (one chain).
"""

from __future__ import annotations

import torch

__all__ = ["to_inference_data"]


def to_inference_data(model, num_samples: int = 500, *, seed: int = 0):
    """An :class:`arviz.InferenceData` of the fitted ``model`` from ``num_samples`` guide draws.

    Groups (one chain of ``num_samples`` independent draws):

    * ``posterior`` — ``stick_weights`` ``(component)``, ``stick_fractions`` ``(stick)`` (T > 1),
      ``alpha`` (drawn from q(α) with ``alpha="gamma"``, else the fixed value), and the point
      estimates repeated as constant draws: ``noise_std`` ``(output)`` and ``lengthscale``
      ``(component, input)`` in the user's units, ``outputscale`` ``(component)`` (standardised
      output units). Constant draws have no spread, so their ``r_hat``/``ess`` are undefined (NaN).
    * ``log_likelihood`` — ``y`` ``(obs_id)``: the pointwise log-likelihood of each training point
      with its assignment summed out, for draws of (v, u) (see
      ``DirichletProcessOMGP.pointwise_log_likelihood``), so ``az.loo`` and ``az.waic`` work.
    * ``observed_data`` — ``y`` ``(obs_id, output)``; ``constant_data`` — ``x`` ``(obs_id, input)``.
    """
    import arviz as az
    import xarray as xr

    s = num_samples
    with torch.no_grad():
        draws = model.sample_posterior(s, seed=seed)
        log_lik = model.pointwise_log_likelihood(s, seed=seed)
        comps = model.components
        noise_std = model.likelihood.noise.sqrt() * model.y_transform.scale  # [D]
        lengthscale = comps.covar_module.base_kernel.lengthscale.reshape(model.truncation, -1)
        lengthscale = lengthscale * model.x_transform.scale  # [T, Dx]
        outputscale = comps.covar_module.outputscale.reshape(model.truncation)

    def constant(value: torch.Tensor):
        return value.detach().cpu().numpy()[None, None].repeat(s, axis=1)

    def drawn(value: torch.Tensor):
        return value.detach().cpu().numpy()[None]

    posterior = {
        "stick_weights": drawn(draws["stick_weights"]),
        "alpha": drawn(draws["alpha"]),
        "noise_std": constant(noise_std),
        "lengthscale": constant(lengthscale),
        "outputscale": constant(outputscale),
    }
    dims = {
        "stick_weights": ["component"], "noise_std": ["output"], "lengthscale": ["component", "input"],
        "outputscale": ["component"], "y": ["obs_id"],
    }
    if model.truncation > 1:
        posterior["stick_fractions"] = drawn(draws["stick_fractions"])
        dims["stick_fractions"] = ["stick"]
    n, d, dx, t = model.num_data, model.num_outputs, model.num_inputs, model.truncation
    coords = {"component": list(range(t)), "stick": list(range(t - 1)), "output": list(range(d)),
              "input": list(range(dx)), "obs_id": list(range(n))}
    idata = az.from_dict(posterior=posterior, log_likelihood={"y": drawn(log_lik)},
                         coords=coords, dims=dims)
    # the observed y is [N, D] while its log-likelihood is per point [N] (the D outputs share the
    # assignment), so these groups get their own dims
    observed = xr.Dataset({"y": (("obs_id", "output"), model.train_y.detach().cpu().numpy())},
                          coords={"obs_id": coords["obs_id"], "output": coords["output"]})
    constant = xr.Dataset({"x": (("obs_id", "input"), model.train_x.detach().cpu().numpy())},
                          coords={"obs_id": coords["obs_id"], "input": coords["input"]})
    idata.add_groups(observed_data=observed, constant_data=constant)
    return idata
