"""cgp_gpytorch — Composite Gaussian Process Flows for multimodal, locally discontinuous policies.

Every model keeps one contract::

    import cgp_gpytorch as cg
    model = cg.SparseOMGP(train_x, train_y, num_modes=2)
    history = cg.fit(model)
    pred = model.predict(test_x)        # torch Distribution, batch [n], event [D]
    model.save("omgp.pt"); cg.load("omgp.pt")
"""

from . import datasets, distributions, errors, likelihoods, mlls, settings, variational
from .distributions import GaussianMixture, MixtureOfGPs
from .errors import CGPError, CheckpointError, FittingError, NumericalError, SolverError
from .models import ExactGPPolicy, PolicyModel, SparseOMGP
from .serialization import load
from .training import History, fit
from .variational import OMGPVariationalStrategy

__version__ = "0.1.0"

__all__ = [
    "CGPError", "CheckpointError", "ExactGPPolicy", "FittingError", "GaussianMixture", "History",
    "MixtureOfGPs", "NumericalError", "OMGPVariationalStrategy", "PolicyModel", "SolverError",
    "SparseOMGP", "datasets", "distributions", "errors", "fit", "likelihoods", "load", "mlls", "settings",
    "variational",
]
