"""The object-swiping expert (paper, section 5.2.2).

At a state with objects left on the table the expert picks one of them, o, uniformly at random and
moves the pusher towards it:

    a = d (p_o - C) / r + eps,    r = |p_o - C|,    eps ~ N(0, sigma^2 I)

with C the table centre (= the pusher's start), d = 8 cm and sigma = 0.2 cm.  ``r`` is the
object's actual distance from the centre, as the paper defines it; it is 15 cm for objects that
have not been disturbed, so the noise-free action is the point 8 cm from the centre on the
object's ray.  States follow the observation convention: ``[10]`` = five (x, y) in cm, (0, 0) for
objects no longer on the table.  At a state with no object left (only after a step that knocked
two objects off) the expert keeps the pusher at the centre: ``a = C``, no noise.
"""

from __future__ import annotations

import numpy as np

from ..checks import check_nonnegative
from .simulate import N_OBJECTS, TABLE_CENTER_CM, remaining_from_positions

__all__ = ["Expert", "expert_modes", "DISTANCE_CM", "NOISE_CM"]

DISTANCE_CM = 8.0
NOISE_CM = 0.2


def _as_states(states) -> np.ndarray:
    try:
        s = np.asarray(states, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"state must be an array of numbers (cm), got {states!r}") from None
    if s.ndim == 0 or s.shape[-1] != 2 * N_OBJECTS:
        raise ValueError(f"state must have shape [10] or [n, 10] (cm), got {s.shape}")
    if not np.all(np.isfinite(s)):
        raise ValueError("state must be finite")
    return s


def expert_modes(state, distance_cm: float = DISTANCE_CM, *, return_objects: bool = False):
    """The expert's noise-free candidate actions at ``state`` (``[10]``, cm): one per object on
    the table, in object order.

    :returns: ``[k, 2]`` (cm), k = number of objects left (0..5); with ``return_objects`` also the
        ``[k]`` object indices.
    """
    d = check_nonnegative("distance_cm", distance_cm)
    s = _as_states(state)
    if s.ndim != 1:
        raise ValueError(f"state must have shape [10] (one state), got {s.shape}")
    p = s.reshape(N_OBJECTS, 2)
    idx = np.flatnonzero(remaining_from_positions(p))
    v = p[idx] - np.asarray(TABLE_CENTER_CM)
    modes = np.asarray(TABLE_CENTER_CM) + d * v / np.linalg.norm(v, axis=-1, keepdims=True)
    modes = modes.reshape(-1, 2)
    return (modes, idx) if return_objects else modes


class Expert:
    """The multimodal swiping expert (see the module docstring).

    :param distance_cm: d, how far the pusher moves towards the chosen object (cm).
    :param noise_cm: sigma, standard deviation of the Gaussian noise per coordinate (cm).
    :param seed: seed of the expert's own generator (used when no ``rng`` is passed).
    """

    def __init__(self, distance_cm: float = DISTANCE_CM, noise_cm: float = NOISE_CM,
                 seed: int | None = None):
        self.distance_cm = check_nonnegative("distance_cm", distance_cm)
        self.noise_cm = check_nonnegative("noise_cm", noise_cm)
        self.rng = np.random.default_rng(seed)

    def modes(self, state) -> np.ndarray:
        """Noise-free candidate actions ``[k, 2]`` (cm) at one state ``[10]``."""
        return expert_modes(state, self.distance_cm)

    def sample_with_targets(self, states, rng: np.random.Generator | None = None,
                            noise_cm: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One action per state.

        :param states: ``[10]`` or ``[n, 10]`` (cm, zeros for objects off the table).
        :param rng: a numpy ``Generator`` (default: the expert's own).
        :param noise_cm: override of sigma (cm).
        :returns: ``(actions [..., 2] cm, chosen object [...], -1 where the table is empty)``.
        """
        rng = self.rng if rng is None else rng
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        sigma = self.noise_cm if noise_cm is None else check_nonnegative("noise_cm", noise_cm)
        s = _as_states(states)
        flat = s.reshape(-1, 2 * N_OBJECTS)
        actions = np.empty((flat.shape[0], 2))
        targets = np.empty(flat.shape[0], dtype=np.int64)
        for i, row in enumerate(flat):
            modes, idx = expert_modes(row, self.distance_cm, return_objects=True)
            if len(idx) == 0:
                actions[i] = TABLE_CENTER_CM
                targets[i] = -1
                continue
            j = int(rng.integers(len(idx)))
            actions[i] = modes[j] + sigma * rng.standard_normal(2)
            targets[i] = idx[j]
        return actions.reshape(*s.shape[:-1], 2), targets.reshape(s.shape[:-1])

    def sample(self, states, rng: np.random.Generator | None = None,
               noise_cm: float | None = None) -> np.ndarray:
        """Sampled actions ``[..., 2]`` (cm) for states ``[..., 10]`` (see
        :meth:`sample_with_targets`)."""
        return self.sample_with_targets(states, rng=rng, noise_cm=noise_cm)[0]

    def __call__(self, observation) -> np.ndarray:
        """Gymnasium-style policy: observation ``[10]`` (cm) -> action ``[2]`` float32 (cm)."""
        return self.sample(np.asarray(observation).reshape(2 * N_OBJECTS)).astype(np.float32)
