"""The ball-shooting expert: a look-up of the successful launch-angle intervals per start x.

The table (``expert_table.json``, written by :mod:`cgp_gpytorch_tasks.ball_shooting.make_expert_table`) lists,
for each start x0 of a grid on [-15, 15] cm, the intervals of launch angles (degrees) that reach
the target, each with its path label (``R``/``L`` right/left-wall bounce, ``D`` direct).

**Modes at an arbitrary x0** (``interpolation="linear"``, the default).  Let x_i <= x0 <= x_{i+1}
be the neighbouring grid points and w = (x0 - x_i) / (x_{i+1} - x_i).

1. Slivers narrower than ``sliver_deg`` (0.5 deg: isolated grid angles where the ball just clips
   the target's corner) are ignored at both grid points.
2. For each path label present at *both* neighbours with the same number of intervals, the
   intervals are paired in angle order and both edges are interpolated linearly:
   ``lo = (1 - w) lo_i + w lo_{i+1}``, likewise ``hi``.  The edges are smooth in x0 inside a
   regime, so this is second-order accurate (the table is spaced 0.5 cm; the edges move by at most
   ~6 deg/cm).
3. A label present at both neighbours with *different* interval counts takes the intervals of the
   nearer neighbour.
4. A label present at only *one* neighbour is dropped: such a mode is appearing or vanishing
   (its width goes continuously to 0 where the obstacle starts or stops blocking the path: the
   direct path at |x0| ~ 4 cm, the far-wall path at |x0| ~ 8 cm), so between the grid points it is
   narrower than at the neighbour that has it, which in this table is always < 2 deg.  Dropping
   it is conservative: the remaining modes are all valid.
5. Modes narrower than ``min_width_deg`` (2 deg) are discarded.

``interpolation="nearest"`` takes the intervals of the nearest grid point instead (simpler, but
shifts the interval centres by up to ~0.4 deg on the direct branch).  Both were checked against the
simulator in the tests.

**Sampling.**  A mode is chosen uniformly among the available ones and the action is its centre
plus N(0, sigma^2) noise, sigma = ``noise_deg`` (1 deg by default).
"""

from __future__ import annotations

import json
import pathlib
from dataclasses import dataclass

import numpy as np

from ..checks import check_nonnegative
from .make_expert_table import DEFAULT_TABLE_PATH
from .simulate import PATH_LABELS

__all__ = ["Mode", "Expert", "load_table"]


@dataclass(frozen=True)
class Mode:
    """A successful launch-angle interval ``[lo, hi]`` (degrees) on path ``path``."""

    path: str
    lo: float
    hi: float

    @property
    def centre(self) -> float:
        return 0.5 * (self.lo + self.hi)

    @property
    def width(self) -> float:
        return self.hi - self.lo


def load_table(table=None) -> dict:
    """Load the expert table: ``None`` (the shipped file), a path to a JSON file, or a dict."""
    if table is None:
        table = DEFAULT_TABLE_PATH
    if isinstance(table, (str, pathlib.Path)):
        path = pathlib.Path(table)
        if not path.exists():
            raise ValueError(
                f"table file {path} does not exist; run python -m cgp_gpytorch_tasks.ball_shooting.make_expert_table"
            )
        with open(path) as f:
            table = json.load(f)
    if not isinstance(table, dict) or "x0" not in table or "intervals" not in table:
        raise ValueError("table must be a dict with keys 'x0' and 'intervals' (see make_expert_table)")
    if len(table["x0"]) != len(table["intervals"]) or len(table["x0"]) < 2:
        raise ValueError("table must have one interval list per x0 and at least two x0")
    return table


class Expert:
    """Multimodal expert for the ball-shooting task (see the module docstring for the rules).

    :param table: ``None`` (the shipped ``expert_table.json``), a JSON path, or a table dict.
    :param noise_deg: standard deviation sigma (degrees) of the Gaussian noise around the centre.
    :param min_width_deg: modes narrower than this (degrees) are not used.
    :param interpolation: ``"linear"`` (interval edges per path label) or ``"nearest"``.
    :param sliver_deg: intervals narrower than this are ignored before interpolation.
    :param seed: seed of the expert's own generator (used when no ``rng`` is passed).
    """

    def __init__(
        self,
        table=None,
        *,
        noise_deg: float = 1.0,
        min_width_deg: float = 2.0,
        interpolation: str = "linear",
        sliver_deg: float = 0.5,
        seed: int | None = None,
    ):
        self.table = load_table(table)
        self.noise_deg = check_nonnegative("noise_deg", noise_deg)
        self.min_width_deg = check_nonnegative("min_width_deg", min_width_deg)
        self.sliver_deg = check_nonnegative("sliver_deg", sliver_deg)
        if interpolation not in ("linear", "nearest"):
            raise ValueError(f"interpolation must be 'linear' or 'nearest', got {interpolation!r}")
        self.interpolation = interpolation
        self.x_grid = np.asarray(self.table["x0"], dtype=np.float64)
        if np.any(np.diff(self.x_grid) <= 0):
            raise ValueError("table x0 must be strictly increasing")
        self._rows = [
            [Mode(str(iv["path"]), float(iv["lo"]), float(iv["hi"])) for iv in ivs]
            for ivs in self.table["intervals"]
        ]
        self.rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ modes
    @property
    def x_range(self) -> tuple[float, float]:
        return float(self.x_grid[0]), float(self.x_grid[-1])

    def grid_modes(self, i: int) -> list[Mode]:
        """All intervals stored for grid point ``i`` (no width filter)."""
        return list(self._rows[i])

    def _check_x(self, x0) -> float:
        try:
            x = float(x0)
        except (TypeError, ValueError):
            raise ValueError(f"x0 must be a number (cm), got {x0!r}") from None
        lo, hi = self.x_range
        tol = 1e-9
        if not (np.isfinite(x) and lo - tol <= x <= hi + tol):
            raise ValueError(f"x0 must lie in [{lo}, {hi}] cm, got {x0!r}")
        return min(max(x, lo), hi)

    def modes(self, x0: float) -> list[Mode]:
        """The modes (at least ``min_width_deg`` wide) available at start x ``x0`` (cm)."""
        x = self._check_x(x0)
        g = self.x_grid
        i = int(np.clip(np.searchsorted(g, x, side="right") - 1, 0, len(g) - 2))
        w = (x - g[i]) / (g[i + 1] - g[i])
        if self.interpolation == "nearest" or w <= 1e-12 or w >= 1 - 1e-12:
            j = i if w < 0.5 else i + 1
            out = [m for m in self._rows[j] if m.width >= self.sliver_deg]
        else:
            left = [m for m in self._rows[i] if m.width >= self.sliver_deg]
            right = [m for m in self._rows[i + 1] if m.width >= self.sliver_deg]
            out = []
            labels = [p for p in PATH_LABELS if any(m.path == p for m in left + right)]
            for p in labels:
                a = [m for m in left if m.path == p]
                b = [m for m in right if m.path == p]
                if not a or not b:
                    continue  # appearing/vanishing mode: dropped (rule 4)
                if len(a) != len(b):
                    out.extend(a if w < 0.5 else b)  # rule 3
                    continue
                for ma, mb in zip(a, b, strict=True):
                    out.append(
                        Mode(p, (1 - w) * ma.lo + w * mb.lo, (1 - w) * ma.hi + w * mb.hi)
                    )
        out = [m for m in out if m.width >= self.min_width_deg]
        out.sort(key=lambda m: m.lo)
        return out

    def centres(self, x0: float) -> np.ndarray:
        """Interval centres (degrees) of the modes at ``x0``, in increasing order."""
        return np.array([m.centre for m in self.modes(x0)])

    # --------------------------------------------------------------- sampling
    def sample_with_paths(
        self, x0, rng: np.random.Generator | None = None, noise_deg: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Sample one action per start x.

        :param x0: start x (cm), scalar or array (any shape; flattened).
        :param rng: a numpy ``Generator`` (default: the expert's own, seeded at construction).
        :param noise_deg: override of the noise standard deviation (degrees).
        :returns: ``(angles [n] in degrees, path labels [n] of the chosen modes)``.
        """
        rng = self.rng if rng is None else rng
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        sigma = self.noise_deg if noise_deg is None else check_nonnegative("noise_deg", noise_deg)
        try:
            xs = np.asarray(x0, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"x0 must be a number or an array of numbers, got {x0!r}") from None
        angles = np.empty(xs.size)
        paths = np.empty(xs.size, dtype="<U5")
        for k, x in enumerate(xs):
            ms = self.modes(x)
            if not ms:  # cannot happen with the shipped table; kept explicit
                raise RuntimeError(f"no expert mode at x0 = {x}")
            m = ms[int(rng.integers(len(ms)))]
            angles[k] = m.centre + sigma * rng.standard_normal()
            paths[k] = m.path
        return angles, paths

    def sample(self, x0, rng: np.random.Generator | None = None,
               noise_deg: float | None = None) -> np.ndarray:
        """Sampled launch angles (degrees), ``[n]`` for ``n`` start positions (see
        :meth:`sample_with_paths`)."""
        return self.sample_with_paths(x0, rng=rng, noise_deg=noise_deg)[0]

    def __call__(self, observation) -> np.ndarray:
        """Gymnasium-style policy: observation ``[1]`` (start x, cm) -> action ``[1]`` float32."""
        return self.sample(observation).astype(np.float32).reshape(1)
