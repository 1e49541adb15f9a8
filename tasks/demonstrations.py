"""Saving and loading demonstration sets as ``.npz`` files (no pickles), shared by every task."""

from __future__ import annotations

import json
import pathlib

import numpy as np

__all__ = ["save_demonstrations", "load_demonstrations"]


def save_demonstrations(path, states, actions, *, state_dim: int, action_dim: int,
                        seed: int | None = None, settings: dict | None = None,
                        extras: dict[str, tuple[object, str]] | None = None) -> pathlib.Path:
    """Write ``states`` ``[n, state_dim]`` and ``actions`` ``[n, action_dim]`` to ``path``.

    :param seed: the seed the set was drawn with (stored; -1 when unknown).
    :param settings: a JSON-serialisable dict stored with the data.
    :param extras: optional per-row arrays ``name -> (values [n], numpy dtype)``; ``None`` values
        are skipped.
    """
    states = np.asarray(states, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != state_dim:
        raise ValueError(f"states must have shape [n, {state_dim}], got {states.shape}")
    n = states.shape[0]
    if actions.shape != (n, action_dim):
        raise ValueError(f"actions must have shape [{n}, {action_dim}], got {actions.shape}")
    if seed is not None:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {seed!r}")
        seed = int(seed)
    try:
        settings_json = json.dumps(settings or {}, sort_keys=True)
    except TypeError as err:
        raise ValueError(f"settings must be JSON-serialisable: {err}") from None
    arrays = {
        "states": states,
        "actions": actions,
        "seed": np.array(-1 if seed is None else seed, dtype=np.int64),
        "settings": np.array(settings_json),
    }
    for name, (value, dtype) in (extras or {}).items():
        if value is None:
            continue
        arr = np.asarray(value, dtype=dtype)
        if arr.shape != (n,):
            raise ValueError(f"{name} must have shape [{n}], got {arr.shape}")
        arrays[name] = arr
    path = pathlib.Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"path must end in .npz, got {str(path)!r}")
    np.savez(path, **arrays)
    return path


def load_demonstrations(path, extras: tuple[str, ...] = ()) -> dict:
    """Read a set written by :func:`save_demonstrations`: ``states``, ``actions``, ``seed``
    (int or None), ``settings`` (dict) and whichever of ``extras`` were saved."""
    with np.load(path, allow_pickle=False) as z:
        out = {
            "states": z["states"],
            "actions": z["actions"],
            "seed": None if int(z["seed"]) < 0 else int(z["seed"]),
            "settings": json.loads(str(z["settings"])),
        }
        for name in extras:
            if name in z.files:
                out[name] = z[name]
    return out
