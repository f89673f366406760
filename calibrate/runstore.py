"""A store of the solver's results on disk: an evaluation a calibration has made once is read
back, not run again.

A fit through the MPM solver evaluates deterministic programs (one per nose configuration and
batch of velocities, :meth:`calibrate.MPMModel.predictor`) at concrete constants.  The same
program at the same constants gives the same numbers on the same machine, so its output can be
kept, as an optimisation package keeps an evaluation cache or a restart file (Dakota's
``restart`` file is the classic one): a repeated ``make demo``, a fit resumed after an
interruption (:func:`calibrate.fit` recomputes its residuals on resume), a ``--one-more`` or
``--profile`` that starts where the fit ended, and the blind fit's first evaluation read the
runs they share with an earlier one instead of running them.

An entry is keyed by

- the program: the repr of its static configuration (``SimConfig``, the velocities, the
  observables, the filter width);
- the constants, bit for bit (every leaf of the ``SandParams`` pytree, its dtype and shape, and
  the tree's structure): the fit's constants come from its coordinates through
  transformations, so a point a step changes in the last bit is another point;
- what computes it: the source of :mod:`jaxpen` and :mod:`calibrate`, the JAX and jaxlib
  versions, ``XLA_FLAGS`` and the processor, so that a changed solver or machine never reads a
  stale entry.

The store is off unless :func:`enable_store` turns it on; ``make demo`` and
``jaxpen-calibrate`` do (``$JAXPEN_RUN_STORE``, else ``.cache/runs`` in the working directory;
``--no-cache`` or ``JAXPEN_RUN_STORE=`` turn it off, ``make clean`` empties it).  With traced
constants (``jit``, ``jacfwd``) a program runs as it is.
"""

from __future__ import annotations

import hashlib
import os
import platform
import tempfile
import threading
import warnings
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxpen._util import is_traced

from .compilation import setting_folder, shown_folder

__all__ = ["DEFAULT_STORE_DIR", "STORE_ENV", "RunStore", "active_store", "disable_store",
           "enable_store", "store_directory", "stored"]

#: the environment variable naming the store's folder; set but empty, the store is off
STORE_ENV = "JAXPEN_RUN_STORE"
#: the folder without it, relative to the working directory (``make clean`` removes it)
DEFAULT_STORE_DIR = os.path.join(".cache", "runs")

_STORE: RunStore | None = None
_CODE_DIGEST: str | None = None


def store_directory(directory: str | None = None) -> str | None:
    """The store's folder, absolute: ``directory``, else ``$JAXPEN_RUN_STORE``, else
    ``.cache/runs`` under the working directory; ``None`` when ``$JAXPEN_RUN_STORE`` is set but
    empty (the store off)."""
    return setting_folder(directory, STORE_ENV, DEFAULT_STORE_DIR)


class RunStore:
    """The results in one folder, one ``.npy`` file per program and constants; thread-safe
    (the runs of an evaluation go side by side in threads).

    Attributes:
        directory: the folder (absolute).
        read: results read back so far.
        written: results run and written so far.
    """

    def __init__(self, directory: str):
        self.directory = directory
        self.read = 0
        self.written = 0
        self._lock = threading.Lock()

    def _path(self, key: str) -> str:
        return os.path.join(self.directory, key[:2], key + ".npy")

    def get(self, key: str) -> np.ndarray | None:
        """The stored result of ``key``, or ``None``."""
        try:
            value = np.load(self._path(key), allow_pickle=False)
        except (OSError, ValueError):  # absent, or cut short by a killed writer
            return None
        with self._lock:
            self.read += 1
        return value

    def put(self, key: str, value) -> None:
        """Keep ``value`` (an array) under ``key``; written to a temporary file and renamed,
        so that a reader never sees half of it.  A folder that cannot be written is a warning:
        the result is then simply not kept."""
        path = self._path(key)
        try:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
            with os.fdopen(fd, "wb") as fh:
                np.save(fh, np.asarray(value), allow_pickle=False)
            os.replace(tmp, path)
        except OSError as err:
            warnings.warn(f"run store: cannot write {path} ({err.strerror or err}); the result "
                          f"is not kept (set {STORE_ENV} to a writable folder, or to nothing "
                          "to turn the store off)", stacklevel=3)
            return
        with self._lock:
            self.written += 1

    def line(self) -> str:
        """One line for a command's output, e.g. ``solver runs: 40 run, 12 read from the store
        in .cache/runs``."""
        return (f"solver runs: {self.written} run, {self.read} read from the store in "
                f"{shown_folder(self.directory)}")


def enable_store(directory: str | None = None) -> str | None:
    """Turn the store on in :func:`store_directory` ``(directory)`` and return that folder, or
    ``None`` where it is off (``$JAXPEN_RUN_STORE`` set but empty, or a folder that cannot be
    created: a warning)."""
    global _STORE
    path = store_directory(directory)
    if path is None:
        _STORE = None
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as err:
        warnings.warn(f"run store off: cannot create {path} ({err.strerror or err}); set "
                      f"{STORE_ENV} to a writable folder, or to nothing to silence this",
                      stacklevel=2)
        _STORE = None
        return None
    _STORE = RunStore(path)
    return path


def disable_store() -> None:
    """Turn the store off (results neither read nor written)."""
    global _STORE
    _STORE = None


def active_store() -> RunStore | None:
    """The store in use, or ``None``."""
    return _STORE


def _code_digest() -> str:
    """What computes a result: the packages' source, the versions, the flags, the processor."""
    global _CODE_DIGEST
    if _CODE_DIGEST is None:
        import jaxlib

        import calibrate
        import jaxpen
        h = hashlib.sha256()
        for package in (jaxpen, calibrate):
            root = os.path.dirname(package.__file__)
            for folder, dirs, files in sorted(os.walk(root)):
                dirs.sort()
                for name in sorted(files):
                    if name.endswith(".py"):
                        with open(os.path.join(folder, name), "rb") as fh:
                            h.update(name.encode() + b"\0" + fh.read())
        h.update(repr((jax.__version__, jaxlib.__version__, os.environ.get("XLA_FLAGS", ""),
                       platform.machine(), platform.processor(),
                       jax.devices()[0].device_kind)).encode())
        _CODE_DIGEST = h.hexdigest()
    return _CODE_DIGEST


def _key(identity: str, params) -> str:
    leaves, tree = jax.tree_util.tree_flatten(params)
    h = hashlib.sha256(_code_digest().encode())
    h.update(identity.encode())
    h.update(str(tree).encode())
    for leaf in leaves:
        a = np.asarray(leaf)
        h.update(f"{a.dtype.str}{a.shape}".encode() + a.tobytes())
    return h.hexdigest()


def stored(program: Callable, identity: str) -> Callable:
    """``program`` (``params -> array``) reading and writing the active store where
    ``params`` are concrete; ``identity`` names the program completely (its static
    configuration, without memory addresses).

    Raises:
        ValueError: ``identity`` holds an object's memory address, which would differ from
            one process to the next (the store would never be read).
    """
    if " at 0x" in identity:
        raise ValueError("a stored program's identity holds a memory address ("
                         f"{identity[max(0, identity.find(' at 0x') - 40):][:80]!r}): give the "
                         "objects in its configuration a repr of their values")

    def run(params):
        store = _STORE
        if store is None or is_traced(params):
            return program(params)
        key = _key(identity, params)
        value = store.get(key)
        if value is None:
            value = np.asarray(program(params))
            store.put(key, value)
        return jnp.asarray(value)

    run.identity = identity
    run.program = program
    return run
