"""Simulate swipe steps in the MuJoCo object-swiping scene.

Public units: object positions and actions are in **cm** in the table plane, origin at the table
centre C = (0, 0), +x right, +y up (seen from above).  MuJoCo works in metres; everything returned
here is converted back to cm.

**One swipe step** (TASKS.md): the pusher starts at the centre, makes a minimum-jerk move to the
target ``a = (ax, ay)`` in 0.12 s, a minimum-jerk move back to the centre in 0.2 s, and then holds
the centre while the scene settles for 0.4 s (720 steps of 1 ms).  The reference goes to two
position actuators; the pusher lags it by a few mm at speed and catches up at the end of each move.

**Swiped off.**  At the end of the step an object counts as swiped off the table when it has left
the table top: its centre is beyond the table radius (20 cm) in the table plane -- it then tips
over the edge -- or below the table surface.  An object whose centre is still over the table top
is stable there (the object is a flat disc), so the rule is unambiguous.

**Stateless steps.**  A step is a function of the positions of the objects still on the table and
the action: every step starts from the objects upright and at rest at the given (x, y), the pusher
at rest at the centre; objects that have fallen are parked, at rest, on the floor far from the
table, where nothing reaches them.  After the 0.4 s settle the objects on the table are at rest
again (their speed is checked in the tests) and the discs are symmetric about their axis, so
nothing but (x, y) is lost between steps: the observation is the whole state of the task.

**Sleeping.**  By default (``sleep=True``) MuJoCo's island sleeping is enabled: a body that has
been at rest for a few steps stops being simulated until an awake body touches it.  The objects
waiting on the table and the parked ones then cost almost nothing (what a step saves:
``docs/results/benchmarks.md``); the pusher is actuated and never sleeps, and an object it (or a pushed object) touches
wakes up.  Against ``sleep=False`` (every body simulated at every step) the outcomes agree (the
tests compare the fallen masks and the positions on a set of random and expert actions).

Each swipe is simulated with :func:`mujoco.rollout.rollout` in C from a freshly reset ``MjData``
(zero warm-start, no sleep state carried over), so a swipe's result does not depend on the batch
it is simulated in, and the pure Python :func:`mujoco.mj_step` loop (``backend="loop"``) gives the
same numbers.
"""

from __future__ import annotations

import functools
import pathlib
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import mujoco
import numpy as np

try:  # pragma: no cover - depends on the installed MuJoCo
    from mujoco import rollout as _rollout
except ImportError:  # pragma: no cover
    _rollout = None

__all__ = [
    "N_OBJECTS",
    "TABLE_RADIUS_CM",
    "TABLE_HEIGHT_CM",
    "OBJECT_RADIUS_CM",
    "OBJECT_HEIGHT_CM",
    "OBJECT_MASS_KG",
    "OBJECT_DISTANCE_CM",
    "OBJECT_ANGLES_DEG",
    "INITIAL_POSITIONS_CM",
    "TABLE_CENTER_CM",
    "PUSHER_RADIUS_CM",
    "ACTION_RANGE_CM",
    "OUT_TIME_S",
    "BACK_TIME_S",
    "SETTLE_TIME_S",
    "MODEL_PATH",
    "SwipeResult",
    "SwipeBatch",
    "load_model",
    "minimum_jerk",
    "pusher_reference",
    "remaining_from_positions",
    "simulate_swipe",
    "simulate_swipes",
]

MODEL_PATH = pathlib.Path(__file__).with_name("object_swiping.xml")

# Geometry (cm, kg); must agree with object_swiping.xml (checked in the tests).
N_OBJECTS = 5
TABLE_RADIUS_CM = 20.0
TABLE_HEIGHT_CM = 19.0
OBJECT_RADIUS_CM = 3.0
OBJECT_HEIGHT_CM = 1.5
OBJECT_MASS_KG = 0.05
OBJECT_DISTANCE_CM = 15.0
OBJECT_ANGLES_DEG = tuple(90.0 + 72.0 * k for k in range(N_OBJECTS))
INITIAL_POSITIONS_CM = np.array(
    [[OBJECT_DISTANCE_CM * np.cos(np.deg2rad(t)), OBJECT_DISTANCE_CM * np.sin(np.deg2rad(t))]
     for t in OBJECT_ANGLES_DEG]
).round(12) + 0.0  # exact 0 (not 9e-16) for x of object 0; + 0.0 turns -0.0 into 0.0
INITIAL_POSITIONS_CM.setflags(write=False)
TABLE_CENTER_CM = (0.0, 0.0)
PUSHER_RADIUS_CM = 6.0
PUSHER_HEIGHT_CM = 4.0
PUSHER_CLEARANCE_CM = 0.1
ACTION_RANGE_CM = (-10.0, 10.0)

OUT_TIME_S = 0.12
BACK_TIME_S = 0.2
SETTLE_TIME_S = 0.4

_CM = 100.0
# Positions closer than this to the pusher (at the centre) or to each other are rejected.
_OVERLAP_TOL_CM = 0.1
# Parking spots of fallen objects on the floor (cm): a row far outside the table.
_PARK_CM = np.array([[100.0 + 10.0 * k, 100.0] for k in range(N_OBJECTS)])


@functools.lru_cache(maxsize=2)
def load_model(sleep: bool = True) -> mujoco.MjModel:
    """Compile ``object_swiping.xml`` once per process and return the (shared) model.

    :param sleep: enable MuJoCo's island sleeping (``mjENBL_SLEEP``) in this copy of the model.
    """
    model = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    if sleep:
        model.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_SLEEP
    size = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    if size != 1 + model.nq + model.nv or model.nu != 2:  # pragma: no cover - guards XML edits
        raise RuntimeError(f"unexpected state layout (size {size}, nu {model.nu}) in {MODEL_PATH}")
    return model


@functools.lru_cache(maxsize=1)
def _layout() -> dict:
    """qpos / qvel addresses of the pusher joints and the objects' free joints."""
    m = load_model(sleep=False)
    px, py = (int(m.jnt_qposadr[m.joint(n).id]) for n in ("pusher_x", "pusher_y"))
    obj = np.array([int(m.jnt_qposadr[m.joint(f"object{k}").id]) for k in range(N_OBJECTS)])
    return {"pusher": np.array([px, py]), "object": obj, "nq": m.nq, "nv": m.nv}


def minimum_jerk(tau):
    """Minimum-jerk profile s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5, tau clipped to [0, 1]."""
    t = np.clip(np.asarray(tau, dtype=np.float64), 0.0, 1.0)
    return t**3 * (10.0 + t * (-15.0 + 6.0 * t))


def pusher_reference(action, times) -> np.ndarray:
    """The pusher's reference position (cm) at ``times`` (s) of a step towards ``action`` (cm).

    Out to ``action`` in :data:`OUT_TIME_S`, back to the centre in :data:`BACK_TIME_S`, then at
    the centre.  :returns: ``[len(times), 2]``.
    """
    a = np.asarray(action, dtype=np.float64).reshape(2)
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    s = np.where(t <= OUT_TIME_S, minimum_jerk(t / OUT_TIME_S),
                 1.0 - minimum_jerk((t - OUT_TIME_S) / BACK_TIME_S))
    return np.asarray(TABLE_CENTER_CM) + s[:, None] * a[None, :]


def _step_count(model) -> int:
    """Number of 1 ms steps of a swipe (720)."""
    dt = float(model.opt.timestep)
    return int(round((OUT_TIME_S + BACK_TIME_S + SETTLE_TIME_S) / dt))


@dataclass(frozen=True)
class SwipeResult:
    """Outcome of one swipe step.

    ``positions`` ``[5, 2]`` (cm) are the objects' positions after the step, 0 for objects no
    longer on the table (the observation convention); ``remaining`` ``[5]`` which are still on
    the table; ``fallen`` ``[5]`` which were swiped off *in this step*.  ``trajectory`` (if
    requested) is a dict with ``time`` ``[T]`` (s), ``pusher`` ``[T, 2]`` (cm) and ``objects``
    ``[T, 5, 3]`` (cm, z measured from the table top), starting with the initial state.
    """

    positions: np.ndarray
    remaining: np.ndarray
    fallen: np.ndarray
    action: np.ndarray
    trajectory: dict | None = None

    @property
    def n_fallen(self) -> int:
        return int(self.fallen.sum())


@dataclass
class SwipeBatch:
    """Outcomes of ``n`` swipe steps: ``positions`` ``[n, 5, 2]`` cm, ``remaining`` and ``fallen``
    ``[n, 5]`` bool, ``actions`` ``[n, 2]`` cm, ``trajectories`` a list of dicts or None."""

    positions: np.ndarray
    remaining: np.ndarray
    fallen: np.ndarray
    actions: np.ndarray
    trajectories: list | None = None

    def __len__(self) -> int:
        return self.positions.shape[0]

    def __getitem__(self, i: int) -> SwipeResult:
        return SwipeResult(
            positions=self.positions[i],
            remaining=self.remaining[i],
            fallen=self.fallen[i],
            action=self.actions[i],
            trajectory=None if self.trajectories is None else self.trajectories[i],
        )

    @property
    def n_fallen(self) -> np.ndarray:
        return self.fallen.sum(-1)


def remaining_from_positions(positions) -> np.ndarray:
    """The observation convention: an object is on the table unless its (x, y) is exactly (0, 0).

    :param positions: ``[..., 10]`` or ``[..., 5, 2]`` (cm).  :returns: bool ``[..., 5]``.
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.shape[-1] == 2 * N_OBJECTS:
        p = p.reshape(*p.shape[:-1], N_OBJECTS, 2)
    if p.shape[-2:] != (N_OBJECTS, 2):
        raise ValueError(f"positions must have shape [..., 10] or [..., 5, 2], got {p.shape}")
    return np.any(p != 0.0, axis=-1)


def _as_positions(positions) -> np.ndarray:
    try:
        p = np.array(positions, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"positions must be an array of numbers (cm), got {positions!r}") from None
    if p.ndim >= 1 and p.shape[-1] == 2 * N_OBJECTS:
        p = p.reshape(*p.shape[:-1], N_OBJECTS, 2)
    if p.ndim == 2:
        p = p[None]
    if p.ndim != 3 or p.shape[1:] != (N_OBJECTS, 2):
        raise ValueError(
            f"positions must have shape [5, 2], [10], [n, 5, 2] or [n, 10] (cm), got {np.shape(positions)}"
        )
    if not np.all(np.isfinite(p)):
        raise ValueError("positions must be finite")
    return p


def _check_scene(p: np.ndarray, remaining: np.ndarray) -> None:
    """Objects on the table must lie on it and overlap neither the pusher nor each other."""
    r = np.linalg.norm(p - np.asarray(TABLE_CENTER_CM), axis=-1)
    tol = _OVERLAP_TOL_CM
    bad = remaining & (r > TABLE_RADIUS_CM)
    if bad.any():
        b, k = np.argwhere(bad)[0]
        raise ValueError(
            f"positions: object {k} of swipe {b} is off the table (centre {r[b, k]:.2f} cm from C > "
            f"{TABLE_RADIUS_CM}); mark it as removed instead"
        )
    bad = remaining & (r < PUSHER_RADIUS_CM + OBJECT_RADIUS_CM - tol)
    if bad.any():
        b, k = np.argwhere(bad)[0]
        raise ValueError(
            f"positions: object {k} of swipe {b} overlaps the pusher at the centre "
            f"({r[b, k]:.2f} cm from C < {PUSHER_RADIUS_CM + OBJECT_RADIUS_CM})"
        )
    gap = np.linalg.norm(p[:, :, None, :] - p[:, None, :, :], axis=-1)
    both = remaining[:, :, None] & remaining[:, None, :]
    both &= ~np.eye(N_OBJECTS, dtype=bool)[None]
    bad = both & (gap < 2 * OBJECT_RADIUS_CM - tol)
    if bad.any():
        b, k, j = np.argwhere(bad)[0]
        raise ValueError(f"positions: objects {k} and {j} of swipe {b} overlap")


def _as_actions(actions, n: int) -> np.ndarray:
    try:
        a = np.array(actions, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"action must be an array of numbers (cm), got {actions!r}") from None
    if a.shape == (2,):
        a = a[None]
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"action must have shape [2] or [n, 2] (cm), got {np.shape(actions)}")
    if a.shape[0] == 1 and n > 1:
        a = np.repeat(a, n, axis=0)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action must be finite, got {actions!r}")
    if np.any(np.linalg.norm(a, axis=-1) > TABLE_RADIUS_CM):
        raise ValueError(f"action must keep the pusher on the table (|a| <= {TABLE_RADIUS_CM} cm)")
    return a


def _initial_states(p: np.ndarray, remaining: np.ndarray) -> np.ndarray:
    """Full-physics states [n, 1 + nq + nv]: objects at rest, upright; fallen ones parked."""
    lay = _layout()
    n = p.shape[0]
    state = np.zeros((n, 1 + lay["nq"] + lay["nv"]))
    qpos = state[:, 1 : 1 + lay["nq"]]
    z_table = TABLE_HEIGHT_CM + OBJECT_HEIGHT_CM / 2
    z_floor = OBJECT_HEIGHT_CM / 2
    for k, adr in enumerate(lay["object"]):
        on = remaining[:, k]
        qpos[:, adr] = np.where(on, p[:, k, 0], _PARK_CM[k, 0]) / _CM
        qpos[:, adr + 1] = np.where(on, p[:, k, 1], _PARK_CM[k, 1]) / _CM
        qpos[:, adr + 2] = np.where(on, z_table, z_floor) / _CM
        qpos[:, adr + 3] = 1.0  # identity quaternion
    return state


def _object_xyz(states: np.ndarray) -> np.ndarray:
    """Object centres in cm, z from the table top: ``states [..., nstate]`` -> ``[..., 5, 3]``."""
    lay = _layout()
    idx = 1 + lay["object"][:, None] + np.arange(3)[None, :]
    xyz = states[..., idx] * _CM
    xyz[..., 2] -= TABLE_HEIGHT_CM
    return xyz


class _Stepper:
    """Advance full-physics states under per-step controls, one swipe at a time.

    Every swipe starts from a freshly reset ``MjData`` (``mj_resetData``, then the state, zero
    warm-start), so no sleep counters or warm-starts carry over from the previous swipe and a
    swipe's result does not depend on the batch it is simulated in.  ``nthread > 1`` runs swipes
    in a thread pool, one ``MjData`` per thread (``mujoco.rollout`` releases the GIL).
    """

    def __init__(self, model: mujoco.MjModel, backend: str, nthread: int):
        self.model = model
        self.backend = backend
        self.nthread = nthread
        self._local = threading.local()

    def _data(self) -> mujoco.MjData:
        d = getattr(self._local, "data", None)
        if d is None:
            d = self._local.data = mujoco.MjData(self.model)
        return d

    def _one(self, state: np.ndarray, control: np.ndarray, out: np.ndarray) -> None:
        m, d = self.model, self._data()
        mujoco.mj_resetData(m, d)
        nstep = control.shape[0]
        if self.backend == "rollout":
            _rollout.rollout(m, d, state[None], control[None], nstep=nstep,
                             initial_warmstart=np.zeros((1, m.nv)), state=out[None])
            return
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        mujoco.mj_setState(m, d, state, spec)
        d.qacc_warmstart[:] = 0.0
        for t in range(nstep):
            d.ctrl[:] = control[t]
            mujoco.mj_step(m, d)
            mujoco.mj_getState(m, d, out[t], spec)

    def __call__(self, states: np.ndarray, control: np.ndarray) -> np.ndarray:
        """``states [b, nstate]``, ``control [b, T, 2]`` -> states after each step ``[b, T, nstate]``."""
        b, nstep = control.shape[:2]
        out = np.empty((b, nstep, states.shape[1]))
        if self.nthread > 1 and b > 1:
            with ThreadPoolExecutor(max_workers=self.nthread) as pool:
                list(pool.map(lambda i: self._one(states[i], control[i], out[i]), range(b)))
        else:
            for i in range(b):
                self._one(states[i], control[i], out[i])
        return out


def simulate_swipes(
    positions,
    actions,
    remaining=None,
    *,
    return_trajectory: bool = False,
    backend: str = "rollout",
    nthread: int = 1,
    block_size: int = 32,
    sleep: bool = True,
) -> SwipeBatch:
    """Simulate a batch of swipe steps.

    :param positions: object positions (cm), ``[n, 5, 2]`` or ``[n, 10]`` (a single ``[5, 2]`` or
        ``[10]`` is a batch of one).  Objects on the table must lie on it, at least 9 cm (pusher +
        object radius) from the centre and not overlap each other.
    :param actions: pusher targets (cm), ``[n, 2]`` or ``[2]``; a single row of ``positions`` or
        ``actions`` is broadcast against the other.  Any finite target with
        ``|a| <= 20`` cm (the environment clips to the action box [-10, 10]^2 first).
    :param remaining: bool ``[n, 5]``, which objects are on the table; default: those whose
        position is not (0, 0) (the observation convention).
    :param return_trajectory: also return the time series of every swipe (see
        :class:`SwipeResult`).
    :param backend: ``"rollout"`` (``mujoco.rollout``, C) or ``"loop"`` (``mj_step`` in Python).
    :param nthread: swipes simulated in parallel threads (1 = the calling thread).
    :param block_size: at most this many swipes are simulated at once (bounds memory: each swipe
        stores 720 states of 70 doubles).
    :param sleep: let bodies at rest sleep (MuJoCo's island sleeping; see the module docstring):
        the same outcomes at a lower cost; ``False`` simulates every body at every step.
    :returns: :class:`SwipeBatch`.
    """
    p = _as_positions(positions)
    a = _as_actions(actions, p.shape[0])
    if p.shape[0] == 1 and a.shape[0] > 1:
        p = np.repeat(p, a.shape[0], axis=0)
    n = p.shape[0]
    if a.shape[0] != n:
        raise ValueError(f"actions must have {n} rows like positions (or one), got {a.shape[0]}")
    if remaining is None:
        rem = remaining_from_positions(p)
    else:
        rem = np.array(remaining)
        if rem.shape == (N_OBJECTS,):
            rem = np.repeat(rem[None], n, axis=0)
        if rem.shape != (n, N_OBJECTS) or not (rem.dtype == bool or np.isin(rem, (0, 1)).all()):
            raise ValueError(f"remaining must be a bool array of shape [{n}, 5], got {rem.shape}")
        rem = rem.astype(bool)
    _check_scene(p, rem)
    if backend not in ("rollout", "loop"):
        raise ValueError(f"backend must be 'rollout' or 'loop', got {backend!r}")
    if backend == "rollout" and _rollout is None:  # pragma: no cover
        backend = "loop"
    if isinstance(nthread, bool) or int(nthread) < 1:
        raise ValueError(f"nthread must be an integer >= 1, got {nthread!r}")
    if isinstance(block_size, bool) or int(block_size) < 1:
        raise ValueError(f"block_size must be an integer >= 1, got {block_size!r}")

    model = load_model(sleep=bool(sleep))
    dt = float(model.opt.timestep)
    nstep = _step_count(model)
    times = dt * np.arange(1, nstep + 1)
    lay = _layout()
    init = _initial_states(p, rem)
    out_pos = np.zeros((n, N_OBJECTS, 2))
    out_rem = np.zeros((n, N_OBJECTS), dtype=bool)
    trajs: list | None = [] if return_trajectory else None
    stepper = _Stepper(model, backend, int(nthread))
    for start in range(0, n, int(block_size)):
        sl = slice(start, min(n, start + int(block_size)))
        control = np.stack([pusher_reference(act, times) for act in a[sl]]) / _CM  # [b, T, 2]
        states = stepper(init[sl], control)  # [b, T, nstate]
        final = _object_xyz(states[:, -1])  # [b, 5, 3], z from the table top
        r = np.linalg.norm(final[..., :2] - np.asarray(TABLE_CENTER_CM), axis=-1)
        on = rem[sl] & (r <= TABLE_RADIUS_CM) & (final[..., 2] >= 0.0)
        out_rem[sl] = on
        out_pos[sl] = np.where(on[..., None], final[..., :2], 0.0)
        if trajs is not None:
            full = np.concatenate([init[sl, None], states], axis=1)
            for j in range(full.shape[0]):
                trajs.append({
                    "time": np.concatenate([[0.0], times]),
                    "pusher": full[j][:, 1 + lay["pusher"]] * _CM,
                    "objects": _object_xyz(full[j]),
                })
    return SwipeBatch(out_pos, out_rem, rem & ~out_rem, a, trajs)


def simulate_swipe(positions, action, remaining=None, *, return_trajectory: bool = False,
                   **kwargs) -> SwipeResult:
    """Simulate one swipe step from object ``positions`` (``[5, 2]`` or ``[10]``, cm) towards the
    target ``action`` (``[2]``, cm).  Same simulation as :func:`simulate_swipes` (a batch of
    one); keyword arguments are passed on to it."""
    p = np.asarray(positions)
    if p.shape not in ((N_OBJECTS, 2), (2 * N_OBJECTS,)):
        raise ValueError(f"positions must have shape [5, 2] or [10] (cm), got {p.shape}; "
                         "use simulate_swipes for batches")
    if np.shape(action) != (2,):
        raise ValueError(f"action must have shape [2] (cm), got {np.shape(action)}")
    if remaining is not None:
        remaining = np.asarray(remaining)[None]
    return simulate_swipes(p[None], np.asarray(action)[None], remaining,
                           return_trajectory=return_trajectory, **kwargs)[0]
