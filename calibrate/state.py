"""The saved state of a fit: written atomically after every iteration, checked on resume (another
fit's state, or a damaged file, is refused with the way to start over)."""

from __future__ import annotations

import json
import math
import os

import numpy as np

__all__ = ["StateMismatch", "StateFileError", "STATE_FILE", "OPTAX_FILE"]

STATE_FILE = "fit_state.json"
OPTAX_FILE = "optax_state.npz"


class StateMismatch(ValueError):
    """``resume`` found a saved state of a different fit (other data, model or constants)."""


class StateFileError(StateMismatch):
    """``resume`` found a state file that is empty, truncated, corrupted or not a fit state."""


def _write_json_atomic(path, obj):
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1)
    os.replace(tmp, path)  # a crash mid-write leaves the previous state intact


_RESTART = "run without --resume to start over (the new fit overwrites it)"


def _load_state(path, fingerprint, optimizer, n_free) -> dict:
    """The saved state of this fit, checked: ``StateFileError`` for an unreadable, truncated or
    foreign file, ``StateMismatch`` for the state of another fit; both name the file and say
    how to start over."""
    try:
        with open(path, encoding="utf-8") as fh:
            saved = json.load(fh)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        what = "empty" if isinstance(err, json.JSONDecodeError) and not err.doc.strip() else (
            f"not valid JSON, truncated or corrupted ({str(err).splitlines()[0]})")
        raise StateFileError(f"{path} is {what}; {_RESTART}") from None
    except OSError as err:
        raise StateFileError(f"cannot read {path} ({err.strerror or err}); {_RESTART}") from None
    keys = {"fingerprint", "u", "iteration", "history", "converged"}
    if optimizer == "lm":
        keys |= {"lam", "nu"}
    if not isinstance(saved, dict) or not keys <= set(saved):
        missing = sorted(keys - set(saved)) if isinstance(saved, dict) else []
        raise StateFileError(f"{path} is not a jaxpen-calibrate fit state"
                             f"{' (no ' + ', '.join(missing) + ')' if missing else ''}; {_RESTART}")
    if saved["fingerprint"] != json.loads(json.dumps(fingerprint)):
        raise StateMismatch(f"the state in {path} belongs to another fit (different data, model, "
                            f"free constants or optimizer); use another --out, or {_RESTART}")
    u, it = saved["u"], saved["iteration"]
    ok = (isinstance(u, list) and len(u) == n_free
          and all(isinstance(x, (int, float)) and math.isfinite(x) for x in u)
          and isinstance(it, int) and not isinstance(it, bool) and it >= 0
          and isinstance(saved["history"], list))
    if ok and optimizer == "lm":
        lam, nu = saved["lam"], saved["nu"]
        ok = (lam is None or (isinstance(lam, (int, float)) and lam > 0)) and (
            isinstance(nu, (int, float)) and nu > 0)
    if not ok:
        raise StateFileError(f"{path} has corrupted values (u, iteration, history or damping); "
                             f"{_RESTART}")
    return saved


def _fingerprint(tests, model, space, optimizer, options):
    base = {f: x for f, x in space.base.to_dict().items() if f not in space.free}
    return {"data": tests.fingerprint(), "model": model.describe(), "free": list(space.free),
            "fixed": base, "transforms": space.describe(), "optimizer": optimizer,
            "options": options}


def _new_state(fingerprint, u0, start_values):
    return {"fingerprint": fingerprint, "u": [float(x) for x in u0], "iteration": 0,
            "loss": None, "converged": False, "message": "", "history": [], "start": start_values}


def _save(state_path, state, callback):
    if state_path:
        _write_json_atomic(state_path, state)
    if callback is not None:
        callback(state["iteration"], np.asarray(state["u"]), state["loss"])
