"""A trained model as a deployable policy: ``policy(observation) -> action``."""

from __future__ import annotations

import numbers

import numpy as np
import torch

from .data.selection import Selection, _lookup
from .distributions import FlowMixture, GaussianMixture
from .models.base import PolicyModel
from .serialization import save as _save

__all__ = ["Policy", "SELECTIONS"]

#: the action-selection rules of :class:`Policy`
SELECTIONS = ("sample", "mode")


class Policy:
    r"""A trained policy model as a controller: ``policy(obs) -> action``.

    The model's predictive at a state :math:`s` is a mixture over base components
    :math:`m = 1..M` with weights :math:`\Pi_m(s)` (constant for ``mixing="constant"``),
    component means :math:`\mu_m(s)` and variances :math:`\sigma^2_m(s)`, pushed through the
    flow :math:`\phi(\cdot\,; s)` for NGGP / CGP-Flow (the identity for the GP and OMGP).
    Each call picks a component :math:`m` per observation and returns

    * ``selection="sample"``: :math:`a = \phi(\mu_m + \sigma_m\odot\varepsilon)`,
      :math:`\varepsilon\sim\mathcal N(0, I)`, with :math:`m\sim\Pi(s)` — a draw of the
      policy's distribution (the paper's execution);
    * ``selection="mode"``: :math:`a = \phi(\mu_m)` with :math:`m = \arg\max_k \Pi_k(s)` —
      the most probable component's action, deterministic.

    With ``sticky=True`` the component is chosen (by the same rule) only at the first step of an
    episode and kept at the following steps while it stays *valid*; it is chosen again, among
    the valid components, at the first step where it is not. Component :math:`m` is **valid**
    at state :math:`s` when

    .. math::
        \Pi_m(s) \ge \min\big(w_\text{min},\ \max_k \Pi_k(s)\big)

    (``min_weight`` :math:`= w_\text{min}`; the most probable component is always valid). With
    constant mixing weights a component's validity never changes, so a sticky policy keeps the
    first step's component for the whole episode; with a state gate (``mixing="state"``) a
    component becomes invalid where the gate gives it a weight below ``min_weight``. Within
    the kept component ``"sample"`` still draws :math:`\varepsilon` at every step.
    :meth:`reset` starts a new episode.

    Observations are numpy arrays, torch tensors or (with an ``observation`` selection) dicts:
    one observation gives one action ``[D]``, a batch ``[B, ...]`` gives ``[B, D]`` (a batch
    runs B episodes in lock-step; a sticky policy keeps one component per row). The output
    has the input's kind: numpy in, numpy out (float64, or the ``action_space``'s dtype); a
    tensor in, a tensor out on the model's device and dtype. Actions are clipped to
    ``action_space`` when one is given.

    :param model: a trained :class:`~cgp_gpytorch.models.base.PolicyModel`.
    :param selection: ``"sample"`` (default) or ``"mode"``.
    :param sticky: keep one component per episode while it is valid (default False).
    :param min_weight: :math:`w_\text{min}` in [0, 1) of the validity rule (default 0.05).
    :param temperature: τ > 0 scaling every component's standard deviation (default 1; see
        :meth:`~cgp_gpytorch.models.base.PolicyModel.predict`).
    :param action_space: a Gymnasium ``Box`` or a pair ``(low, high)`` of arrays ``[D]``
        (or scalars) to clip the actions to; default none.
    :param observation: the part of a raw observation the model reads (a
        :class:`~cgp_gpytorch.data.Selection` or its spec, e.g. the ``observation`` of
        :class:`~cgp_gpytorch.data.Demonstrations`); default the whole (flattened) observation.
    :param seed: seed of the policy's own random generator (the global torch generator is
        not used); :meth:`reset` may reseed it.
    :param info: plain JSON-able facts stored with the policy (e.g. the ``source`` of the
        demonstrations, whose environment :func:`cgp_gpytorch.data.make_env` rebuilds).

    :raises TypeError: for a model that is not a policy model, or a model whose predictive
        is not a Gaussian mixture (pushed through a flow or not).
    :raises ValueError: for a bad option, naming it.

    Example::

        policy = model.as_policy(selection="sample", sticky=True, action_space=env.action_space)
        obs, _ = env.reset(seed=0); policy.reset(seed=0)
        while True:
            obs, r, terminated, truncated, _ = env.step(policy(obs))
            if terminated or truncated:
                break
        policy.save("policy.pt"); same = cg.load("policy.pt")
    """

    def __init__(self, model, *, selection: str = "sample", sticky: bool = False,
                 min_weight: float = 0.05, temperature: float = 1.0, action_space=None,
                 observation=None, seed: int = 0, info: dict | None = None):
        if not isinstance(model, PolicyModel):
            raise TypeError(f"`model` must be a cgp_gpytorch policy model, got {type(model).__name__}.")
        if selection not in SELECTIONS:
            raise ValueError(f"`selection` must be one of {SELECTIONS}, got {selection!r}.")
        if not isinstance(sticky, bool):
            raise TypeError(f"`sticky` must be a bool, got {sticky!r}.")
        if (isinstance(min_weight, bool) or not isinstance(min_weight, numbers.Real)
                or not 0 <= float(min_weight) < 1):
            raise ValueError(f"`min_weight` must be a number in [0, 1), got {min_weight!r}.")
        if (isinstance(temperature, bool) or not isinstance(temperature, numbers.Real)
                or not 0 < float(temperature) < float("inf")):
            raise ValueError(f"`temperature` must be a finite number > 0, got {temperature!r}.")
        if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
            raise ValueError(f"`seed` must be an integer >= 0, got {seed!r}.")
        self.model = model
        self.selection = selection
        self.sticky = sticky
        self.min_weight = float(min_weight)
        self.temperature = float(temperature)
        self.low, self.high, self.action_dtype = _bounds(action_space, model.num_outputs)
        if self.low is not None:
            self.low = self.low.to(device=model.device, dtype=model.dtype)
            self.high = self.high.to(device=model.device, dtype=model.dtype)
        self.observation = Selection(observation, name="observation")
        self.seed = int(seed)
        self.info = dict(info or {})
        self._generator = torch.Generator(device=model.device)
        self._components: torch.Tensor | None = None
        self.reset(seed=self.seed)

    # ------------------------------------------------------------------ episodes
    def reset(self, seed: int | None = None) -> None:
        """Start a new episode: forget the sticky components; reseed the generator when
        ``seed`` is given (else its stream goes on)."""
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
                raise ValueError(f"`seed` must be an integer >= 0, got {seed!r}.")
            self._generator.manual_seed(int(seed))
        self._components = None

    @property
    def components(self) -> torch.Tensor | None:
        """The components chosen at the last call, ``[B]`` (None before the first call of an
        episode)."""
        return self._components

    # ------------------------------------------------------------------ acting
    def __call__(self, obs):
        """The action(s) for observation(s) ``obs`` (see the class docstring)."""
        as_tensor = isinstance(obs, torch.Tensor) or (
            isinstance(obs, dict) and any(isinstance(v, torch.Tensor) for v in obs.values()))
        x, single = self._states(obs)
        action = self.act(x)
        if self.low is not None:
            action = torch.maximum(torch.minimum(action, self.high), self.low)
        if single:
            action = action[0]
        if as_tensor:
            return action
        out = action.detach().cpu().numpy()
        return out.astype(self.action_dtype) if self.action_dtype is not None else out

    def act(self, x: torch.Tensor) -> torch.Tensor:
        """Actions ``[B, D]`` (model dtype and device, not clipped) at model states ``x``
        ``[B, Dx]`` (after the observation selection), advancing the episode."""
        with torch.no_grad():
            kwargs = {} if self.temperature == 1.0 else {"temperature": self.temperature}
            pred = self.model.predict(x, **kwargs)
            base = pred.base if isinstance(pred, FlowMixture) else pred
            if not isinstance(base, GaussianMixture):
                raise TypeError(f"{type(self.model).__name__}'s predictive is a "
                                f"{type(pred).__name__}; a Policy needs a Gaussian mixture "
                                "(pushed through a flow or not).")
            m = self._choose(base.weights)
            rows = torch.arange(x.shape[0], device=x.device)
            mean = base.component_means[rows, m]  # [B, D]
            if self.selection == "sample":
                noise = torch.randn(mean.shape, generator=self._generator, device=mean.device,
                                    dtype=mean.dtype)
                latent = mean + base.component_variances[rows, m].sqrt() * noise
            else:
                latent = mean
            if isinstance(pred, FlowMixture):
                return pred.push(latent) * pred.scale + pred.shift
            return latent

    def _choose(self, weights: torch.Tensor) -> torch.Tensor:
        """Component per row ``[B]`` from the mixing weights ``[B, M]``."""
        top = weights.max(-1, keepdim=True).values
        valid = weights >= torch.minimum(torch.full_like(top, self.min_weight), top)
        previous = self._components if self.sticky else None
        if previous is not None and previous.shape[0] != weights.shape[0]:
            raise ValueError(f"`obs`: a batch of {weights.shape[0]} observations, but this "
                             f"episode began with {previous.shape[0]}; call reset() first.")
        if self.selection == "mode":
            fresh = weights.argmax(-1)
        else:
            w = torch.where(valid, weights, torch.zeros_like(weights))
            fresh = torch.multinomial(w.to(torch.float64), 1, generator=self._generator).squeeze(-1)
        if previous is not None:
            keep = valid.gather(-1, previous.unsqueeze(-1)).squeeze(-1)
            fresh = torch.where(keep, previous, fresh)
        self._components = fresh
        return fresh

    def check_observation(self, obs) -> None:
        """Check that ``obs`` (one observation or a batch, as :meth:`__call__` takes it) gives
        states of the model's width, drawing nothing.

        :raises ValueError: for the wrong shape or non-finite values.
        :raises TypeError: for an observation that is not an array, a tensor or a dict.
        """
        self._states(obs)

    def _states(self, obs) -> tuple[torch.Tensor, bool]:
        """Model states ``[B, Dx]`` from raw observations, and whether there was one."""
        dx = self.model.num_inputs
        if isinstance(obs, dict):
            obs = {k: _numpy(v) for k, v in obs.items()}
            flat = self.observation.apply(obs, batch_dims=_dict_batch_dims(obs, self.observation))
            arr = torch.as_tensor(flat, dtype=self.model.dtype, device=self.model.device)
        elif isinstance(obs, torch.Tensor):
            arr = obs.to(device=self.model.device, dtype=self.model.dtype)
            if not self.observation.is_identity:
                batch = 0 if arr.dim() <= 1 else 1
                # the selection of the entries' positions: the values stay on their device
                shape = tuple(arr.shape[batch:])
                positions = np.arange(int(np.prod(shape))).reshape(shape)
                columns = torch.as_tensor(self.observation.apply(positions), dtype=torch.long,
                                          device=arr.device)
                arr = arr.reshape(*arr.shape[:batch], -1)[..., columns]
        else:
            try:
                raw = np.asarray(obs, dtype=np.float64)
            except (TypeError, ValueError):
                raise TypeError(f"`obs` must be an array, a tensor or a dict, got "
                                f"{type(obs).__name__}.") from None
            if not self.observation.is_identity:
                raw = self.observation.apply(raw, batch_dims=0 if raw.ndim <= 1 else 1)
            arr = torch.as_tensor(raw, dtype=self.model.dtype, device=self.model.device)
        single = arr.dim() <= 1
        arr = arr.reshape(1, -1) if single else arr
        if arr.dim() != 2 or arr.shape[1] != dx:
            raise ValueError(f"`obs` must give states [{dx}] or [B, {dx}], got shape "
                             f"{tuple(arr.shape)}.")
        if not torch.isfinite(arr).all():
            raise ValueError("`obs` holds NaN or infinite values.")
        return arr, single

    # ------------------------------------------------------------------ persistence
    def settings(self) -> dict:
        """The policy's settings as plain JSON-able data (stored by :meth:`save`)."""
        return {
            "selection": self.selection, "sticky": self.sticky, "min_weight": self.min_weight,
            "temperature": self.temperature, "seed": self.seed,
            "action_low": None if self.low is None else self.low.cpu().tolist(),
            "action_high": None if self.high is None else self.high.cpu().tolist(),
            "action_dtype": None if self.action_dtype is None else np.dtype(self.action_dtype).name,
            "observation": self.observation.to_dict(), "info": self.info,
        }

    def save(self, path) -> None:
        """Write the model and the policy's settings to ``path``; :func:`cgp_gpytorch.load`
        gives this policy back (its actions for the same seed are identical)."""
        _save(self.model, path, policy=self.settings())

    @classmethod
    def from_settings(cls, model, settings: dict) -> Policy:
        """The policy of ``model`` with the :meth:`settings` of a saved one."""
        low, high = settings.get("action_low"), settings.get("action_high")
        space = None if low is None else (np.array(low), np.array(high))
        policy = cls(model, selection=settings["selection"], sticky=settings["sticky"],
                     min_weight=settings["min_weight"], temperature=settings["temperature"],
                     action_space=space,
                     observation=Selection.from_dict(settings["observation"]),
                     seed=settings["seed"], info=settings.get("info"))
        if settings.get("action_dtype") is not None:
            policy.action_dtype = np.dtype(settings["action_dtype"])
        return policy

    def __repr__(self) -> str:
        return (f"Policy({type(self.model).__name__}, selection={self.selection!r}, "
                f"sticky={self.sticky}, min_weight={self.min_weight:g})")


def _numpy(v):
    return v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v)


def _dict_batch_dims(obs: dict, selection: Selection) -> int:
    """0 for one dict observation, 1 for a batch: a batch's first selected part is at least
    2-D (``[B, ...]``)."""
    key = selection.parts[0][0]
    if key is None:
        raise ValueError("`obs` is a dict, but the policy's observation selection names no keys; "
                         "build the policy with observation=[keys].")
    return int(np.ndim(_lookup(obs, key, "obs")) >= 2)


def _bounds(space, dim: int):
    """``(low [D], high [D], dtype)`` tensors (CPU float64 for now) from ``space``."""
    if space is None:
        return None, None, None
    dtype = None
    if hasattr(space, "low") and hasattr(space, "high"):
        low, high, dtype = space.low, space.high, getattr(space, "dtype", None)
    elif isinstance(space, (tuple, list)) and len(space) == 2:
        low, high = space
    else:
        raise TypeError(f"`action_space` must be a Gymnasium Box or a pair (low, high), got "
                        f"{type(space).__name__}.")
    try:
        low = np.broadcast_to(np.asarray(low, dtype=np.float64).reshape(-1), (dim,)).copy()
        high = np.broadcast_to(np.asarray(high, dtype=np.float64).reshape(-1), (dim,)).copy()
    except ValueError:
        raise ValueError(f"`action_space` must have {dim} dimensions (the model's actions), got "
                         f"bounds of shapes {np.shape(low)} and {np.shape(high)}.") from None
    if np.any(np.isnan(low)) or np.any(np.isnan(high)) or np.any(low > high):
        raise ValueError("`action_space` must have low <= high in every dimension.")
    return torch.as_tensor(low), torch.as_tensor(high), None if dtype is None else np.dtype(dtype)
