"""Simulate ball shots in the MuJoCo ball-shooting arena.

Public units: the start position ``x0`` is in **cm** on the start line y = -20 cm, the launch
``angle`` is in **degrees** counter-clockwise from +x (90 = straight up the arena, towards the
target).  MuJoCo works in metres; trajectories returned here are converted back to cm.

A shot starts at (x0, -20 cm) with speed 1.5 m/s in direction ``angle`` and ends at the first of:

* **success** – the ball centre is inside the target rectangle x in [-3, 3] cm, y in [22, 25] cm;
* **obstacle** – the ball touches the obstacle (centre distance < 1.5 + 2 cm); a failure;
* **stopped** – the ball speed falls below ``stop_speed`` (m/s); a failure;
* **horizon** – ``horizon`` seconds have passed; a failure.

Contacts are detected from the sampled positions (every 1 ms step), which is exactly when MuJoCo
generates a contact (geom margin 0): the ball is "touching" a wall or the obstacle when it
penetrates it.

The path label summarises the side-wall contacts.  For a successful shot: the side-wall contacts
before the ball enters the target: none -> ``"D"`` (direct), one right-wall contact -> ``"R"``, one
left-wall contact -> ``"L"``, anything else (two bounces, bottom wall) -> ``"other"``.  Top-wall
contacts are ignored here: at the edges of each mode the ball grazes the top wall just beside the
target and rolls in, and those angles are contiguous with the mode (TASKS.md counts them in it).
For a failed shot the same rule is applied to the side-wall contacts before the first top-wall
contact (or the end of the shot), so a missed right-wall shot is still ``"R"`` and a direct shot
into the obstacle is ``"D"``.

Batches are simulated with :func:`mujoco.rollout.rollout` in C, in time chunks of ``chunk_steps``
steps; shots whose outcome is decided are dropped between chunks.  The warm-start is zeroed at
every chunk start, so a shot's result does not depend on the batch it is simulated in; the pure
Python :func:`mujoco.mj_step` loop (``backend="loop"``) gives bit-identical results and is used if
``mujoco.rollout`` cannot be imported.
"""

from __future__ import annotations

import functools
import pathlib
from dataclasses import dataclass, field

import mujoco
import numpy as np

try:  # pragma: no cover - depends on the installed MuJoCo
    from mujoco import rollout as _rollout
except ImportError:  # pragma: no cover
    _rollout = None

__all__ = [
    "ARENA_HALF_CM",
    "BALL_RADIUS_CM",
    "OBSTACLE_CENTER_CM",
    "OBSTACLE_RADIUS_CM",
    "TARGET_CENTER_CM",
    "TARGET_SIZE_CM",
    "START_Y_CM",
    "X_RANGE_CM",
    "ANGLE_RANGE_DEG",
    "SHOT_SPEED",
    "HORIZON_S",
    "STOP_SPEED",
    "PATH_LABELS",
    "MODEL_PATH",
    "ShotResult",
    "BatchResult",
    "load_model",
    "simulate_shot",
    "simulate_shots",
]

MODEL_PATH = pathlib.Path(__file__).with_name("ball_shooting.xml")

# Geometry (cm); must agree with ball_shooting.xml (checked in the tests).
ARENA_HALF_CM = 25.0
BALL_RADIUS_CM = 1.5
OBSTACLE_CENTER_CM = (0.0, -10.0)
OBSTACLE_RADIUS_CM = 2.0
TARGET_CENTER_CM = (0.0, 23.5)
TARGET_SIZE_CM = (6.0, 3.0)
START_Y_CM = -20.0
X_RANGE_CM = (-15.0, 15.0)
ANGLE_RANGE_DEG = (0.0, 180.0)

SHOT_SPEED = 1.5  # m/s
HORIZON_S = 1.4  # s
STOP_SPEED = 0.01  # m/s
PATH_LABELS = ("R", "L", "D", "other")

_NSTATE = 5  # mjSTATE_FULLPHYSICS for this model: time, qpos (2), qvel (2)
_CM = 100.0


@functools.lru_cache(maxsize=1)
def load_model() -> mujoco.MjModel:
    """Compile ``ball_shooting.xml`` once per process and return the (shared) model."""
    model = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    size = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    if size != _NSTATE:  # pragma: no cover - guards edits of the XML
        raise RuntimeError(f"unexpected state size {size} in {MODEL_PATH}")
    return model


@dataclass(frozen=True)
class ShotResult:
    """Outcome of one shot.  ``trajectory`` is ``[T, 2]`` ball-centre positions in cm (incl. start)."""

    x0: float
    angle: float
    success: bool
    hit_obstacle: bool
    path: str
    steps: int
    trajectory: np.ndarray | None = None

    @property
    def duration(self) -> float:
        """Simulated time in seconds until the shot ended."""
        return self.steps * float(load_model().opt.timestep)


@dataclass
class BatchResult:
    """Outcomes of a batch of ``n`` shots as arrays of length ``n``.

    ``path`` holds the labels (``"R"``, ``"L"``, ``"D"``, ``"other"``); ``steps`` the number of
    simulated 1 ms steps; ``trajectories`` (if requested) a list of ``[T_i, 2]`` arrays in cm.
    """

    x0: np.ndarray
    angle: np.ndarray
    success: np.ndarray
    hit_obstacle: np.ndarray
    path: np.ndarray
    steps: np.ndarray
    trajectories: list[np.ndarray] | None = field(default=None)

    def __len__(self) -> int:
        return len(self.x0)

    def __getitem__(self, i: int) -> ShotResult:
        return ShotResult(
            x0=float(self.x0[i]),
            angle=float(self.angle[i]),
            success=bool(self.success[i]),
            hit_obstacle=bool(self.hit_obstacle[i]),
            path=str(self.path[i]),
            steps=int(self.steps[i]),
            trajectory=None if self.trajectories is None else self.trajectories[i],
        )

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.success)) if len(self) else float("nan")


def _as_1d(name: str, value) -> np.ndarray:
    """A scalar or any array (e.g. ``[n]`` or ``[n, 1]``) as a flat float64 array."""
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or an array of numbers, got {value!r}") from None
    if arr.size == 0:
        raise ValueError(f"{name} must not be empty")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return arr


def _label(events: str, success: bool) -> str:
    """Path label from the ordered wall contacts (``R``/``L``/``T``/``B``) of a shot."""
    if success:
        events = events.replace("T", "")  # grazing the top wall beside the target is the same path
    else:
        top = events.find("T")
        events = events if top < 0 else events[:top]
    if events == "":
        return "D"
    if events in ("R", "L"):
        return events
    return "other"


class _Stepper:
    """Advance a batch of full-physics states by ``nstep`` steps (rollout in C, or a Python loop)."""

    def __init__(self, model: mujoco.MjModel, backend: str, nthread: int):
        self.model = model
        self.backend = backend
        self.nthread = nthread
        self._datas = [mujoco.MjData(model) for _ in range(max(1, nthread))]
        self._pool = None
        if backend == "rollout" and nthread > 1:
            self._pool = _rollout.Rollout(nthread=nthread)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __call__(self, states: np.ndarray, nstep: int) -> np.ndarray:
        nbatch = states.shape[0]
        warm = np.zeros((nbatch, self.model.nv))
        if self.backend == "rollout":
            if self._pool is not None:
                out, _ = self._pool.rollout(
                    self.model, self._datas, states, nstep=nstep, initial_warmstart=warm
                )
            else:
                out, _ = _rollout.rollout(
                    self.model, self._datas[0], states, nstep=nstep, initial_warmstart=warm
                )
            return out
        data = self._datas[0]
        out = np.empty((nbatch, nstep, _NSTATE))
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        for b in range(nbatch):
            mujoco.mj_setState(self.model, data, states[b], spec)
            data.qacc_warmstart[:] = 0.0
            for t in range(nstep):
                mujoco.mj_step(self.model, data)
                mujoco.mj_getState(self.model, data, out[b, t], spec)
        return out


def simulate_shots(
    x0,
    angle,
    *,
    speed: float = SHOT_SPEED,
    horizon: float = HORIZON_S,
    stop_speed: float = STOP_SPEED,
    return_trajectory: bool = False,
    backend: str = "rollout",
    nthread: int = 1,
    chunk_steps: int = 100,
    block_size: int = 4096,
) -> BatchResult:
    """Simulate a batch of shots.

    :param x0: start x in cm, scalar or ``[n]`` (broadcast against ``angle``); the start line is
        y = -20 cm.  Values outside [-15, 15] are allowed (the arena is [-25, 25]) but must leave the
        ball inside the walls: ``|x0| <= 23.5``.
    :param angle: launch angle in degrees counter-clockwise from +x, scalar or ``[n]``; any finite
        value (taken modulo 360).
    :param speed: launch speed in m/s (> 0).
    :param horizon: maximum simulated time in seconds (> 0).
    :param stop_speed: the shot ends when the ball is slower than this (m/s, >= 0).
    :param return_trajectory: also return ``[T, 2]`` ball-centre positions (cm) per shot.
    :param backend: ``"rollout"`` (``mujoco.rollout``, C) or ``"loop"`` (``mj_step`` in Python).
    :param nthread: threads for ``mujoco.rollout`` (1 = calling thread).
    :param chunk_steps: steps simulated between checks for finished shots.
    :param block_size: at most this many shots are simulated at once (bounds memory).
    :returns: :class:`BatchResult` with arrays of length ``n``.
    """
    x0 = _as_1d("x0", x0)
    angle = _as_1d("angle", angle)
    try:
        x0, angle = np.broadcast_arrays(x0, angle)
    except ValueError:
        raise ValueError(
            f"x0 and angle must broadcast, got shapes {x0.shape} and {angle.shape}"
        ) from None
    x0 = np.array(x0, dtype=np.float64)
    angle = np.array(angle, dtype=np.float64)
    lim = ARENA_HALF_CM - BALL_RADIUS_CM
    if np.any(np.abs(x0) > lim):
        bad = x0[np.argmax(np.abs(x0))]
        raise ValueError(f"x0 must lie in [-{lim}, {lim}] cm (ball inside the walls), got {bad}")
    if not (np.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be a positive number of m/s, got {speed!r}")
    if not (np.isfinite(horizon) and horizon > 0):
        raise ValueError(f"horizon must be a positive number of seconds, got {horizon!r}")
    if not (np.isfinite(stop_speed) and stop_speed >= 0):
        raise ValueError(f"stop_speed must be >= 0 m/s, got {stop_speed!r}")
    if backend not in ("rollout", "loop"):
        raise ValueError(f"backend must be 'rollout' or 'loop', got {backend!r}")
    if backend == "rollout" and _rollout is None:  # pragma: no cover
        backend = "loop"
    if int(nthread) < 1:
        raise ValueError(f"nthread must be >= 1, got {nthread!r}")
    if int(chunk_steps) < 1:
        raise ValueError(f"chunk_steps must be >= 1, got {chunk_steps!r}")
    if int(block_size) < 1:
        raise ValueError(f"block_size must be >= 1, got {block_size!r}")

    model = load_model()
    n = x0.shape[0]
    success = np.zeros(n, dtype=bool)
    hit = np.zeros(n, dtype=bool)
    steps = np.zeros(n, dtype=np.int64)
    paths = np.empty(n, dtype="<U5")
    trajs: list[np.ndarray] | None = [None] * n if return_trajectory else None  # type: ignore[list-item]

    stepper = _Stepper(model, backend, int(nthread))
    try:
        for start in range(0, n, int(block_size)):
            idx = np.arange(start, min(n, start + int(block_size)))
            _simulate_block(
                stepper, idx, x0, angle, speed, horizon, stop_speed, int(chunk_steps),
                success, hit, steps, paths, trajs,
            )
    finally:
        stepper.close()
    return BatchResult(x0, angle, success, hit, paths, steps, trajs)


def _first(mask: np.ndarray, missing: int) -> np.ndarray:
    """Index of the first True per row of ``mask`` ``[a, T]``, ``missing`` where none."""
    return np.where(mask.any(1), mask.argmax(1), missing)


def _simulate_block(stepper, idx, x0, angle, speed, horizon, stop_speed, chunk_steps,
                    success, hit, steps, paths, trajs) -> None:
    model = stepper.model
    dt = float(model.opt.timestep)
    total_steps = int(round(horizon / dt))
    m = len(idx)
    theta = np.deg2rad(angle[idx])
    state = np.zeros((m, _NSTATE))
    state[:, 1] = x0[idx] / _CM
    state[:, 2] = START_Y_CM / _CM
    state[:, 3] = speed * np.cos(theta)
    state[:, 4] = speed * np.sin(theta)

    half_w, half_h = TARGET_SIZE_CM[0] / 2 / _CM, TARGET_SIZE_CM[1] / 2 / _CM
    tx, ty = TARGET_CENTER_CM[0] / _CM, TARGET_CENTER_CM[1] / _CM
    ox, oy = OBSTACLE_CENTER_CM[0] / _CM, OBSTACLE_CENTER_CM[1] / _CM
    touch2 = ((BALL_RADIUS_CM + OBSTACLE_RADIUS_CM) / _CM) ** 2
    wall = (ARENA_HALF_CM - BALL_RADIUS_CM) / _CM
    stop2 = stop_speed**2

    events = [""] * m
    # wall-contact flags (R, L, T, B) at the last sampled position; the start is contact-free
    zone_prev = np.zeros((m, 4), dtype=bool)
    active = np.arange(m)  # positions into idx of shots still running
    pieces: list[list[np.ndarray]] | None = None
    if trajs is not None:
        pieces = [[state[i, 1:3].copy()[None, :]] for i in range(m)]
    done_steps = 0
    letters = np.array(list("RLTB"))
    while active.size and done_steps < total_steps:
        nstep = min(chunk_steps, total_steps - done_steps)
        out = stepper(state[active], nstep)  # [a, nstep, 5]
        pos = out[:, :, 1:3]
        vel = out[:, :, 3:5]
        x, y = pos[..., 0], pos[..., 1]
        in_target = (np.abs(x - tx) <= half_w) & (np.abs(y - ty) <= half_h)
        on_obst = (x - ox) ** 2 + (y - oy) ** 2 < touch2
        stopped = (vel**2).sum(-1) < stop2
        zone = np.stack([x > wall, x < -wall, y > wall, y < -wall], axis=-1)  # [a, nstep, 4]
        prev = np.concatenate([zone_prev[active][:, None, :], zone[:, :-1, :]], axis=1)
        entries = zone & ~prev

        big = nstep + 1
        t_succ, t_obst, t_stop = (_first(mk, big) for mk in (in_target, on_obst, stopped))
        t_end = np.minimum(np.minimum(t_succ, t_obst), t_stop)
        finished = t_end < big
        if done_steps + nstep >= total_steps:
            finished[:] = True

        a_idx, t_idx, k_idx = np.nonzero(entries)
        keep = t_idx < t_end[a_idx]
        a_idx, t_idx, k_idx = a_idx[keep], t_idx[keep], k_idx[keep]
        order = np.lexsort((k_idx, t_idx, a_idx))
        for j in order:
            events[active[a_idx[j]]] += letters[k_idx[j]]

        for j in np.nonzero(finished)[0]:
            i = active[j]
            s = bool(t_succ[j] < big and t_succ[j] <= t_obst[j])
            gi = idx[i]
            success[gi] = s
            hit[gi] = bool(t_obst[j] < big and t_obst[j] < t_succ[j])
            last = int(min(t_end[j], nstep - 1))
            steps[gi] = done_steps + last + 1
            paths[gi] = _label(events[i], s)
            if pieces is not None:
                pieces[i].append(pos[j, : last + 1])
                trajs[gi] = np.concatenate(pieces[i]) * _CM
        running = ~finished
        if pieces is not None:
            for j in np.nonzero(running)[0]:
                pieces[active[j]].append(pos[j])
        zone_prev[active] = zone[:, -1, :]
        state[active] = out[:, -1, :]
        active = active[running]
        done_steps += nstep


def simulate_shot(
    x0: float,
    angle: float,
    *,
    return_trajectory: bool = False,
    **kwargs,
) -> ShotResult:
    """Simulate one shot from start x ``x0`` (cm) at launch angle ``angle`` (degrees).

    Same simulation as :func:`simulate_shots` (a batch of one), so the two always agree.
    Keyword arguments are passed on to :func:`simulate_shots`.
    """
    if np.ndim(x0) != 0 or np.ndim(angle) != 0:
        raise ValueError(
            f"x0 and angle must be scalars, got shapes {np.shape(x0)} and {np.shape(angle)}; "
            "use simulate_shots for batches"
        )
    return simulate_shots(x0, angle, return_trajectory=return_trajectory, **kwargs)[0]
