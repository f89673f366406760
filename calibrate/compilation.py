"""JAX's persistent compilation cache for the calibration commands, and a count of their XLA
compilations.

Half of a first ``make demo`` on CPU is XLA compiling the MPM programs; the programs are the same
on the next run, so :func:`enable_cache` keeps them on disk and a second run loads them instead.
:class:`CompilationCounter` counts the compilations and how many the cache served, from the
events of :mod:`jax.monitoring` (``/jax/core/compile/backend_compile_duration`` for every XLA
compilation, hit or not; ``/jax/compilation_cache/cache_hits`` just before it for a hit).

Example::

    directory = enable_cache()          # $JAXPEN_CACHE_DIR, else ./.cache/jax
    with CompilationCounter(directory) as counter:
        ...
    print(counter.counts().line())  # compilations: 11 (2 from the cache in .cache/jax, ...

JAX writes no program that calls back to Python (``jax.debug.callback``, ``pure_callback``, and
so ``equinox.error_if`` under ``EQX_ON_ERROR=raise``, its default); those compile every time
(the MPM model's runs check their velocities before tracing, :func:`jaxpen.simulate_sweep`).
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
import warnings

__all__ = ["CACHE_ENV", "DEFAULT_CACHE_DIR", "MIN_COMPILE_TIME_S", "CompilationCounter",
           "CompilationCounts", "cache_directory", "enable_cache"]

#: the environment variable naming the cache's folder; set but empty, the cache is off
CACHE_ENV = "JAXPEN_CACHE_DIR"
#: the folder without it, relative to the working directory (the repository under ``make``,
#: which ``make clean`` empties)
DEFAULT_CACHE_DIR = os.path.join(".cache", "jax")
#: programs compiling faster than this, s, are not written: reading one back would save little
#: and the folder would fill with the solver's many small helper programs
MIN_COMPILE_TIME_S = 0.5

_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
_HIT_EVENT = "/jax/compilation_cache/cache_hits"
_SAVED_EVENT = "/jax/compilation_cache/compile_time_saved_sec"


def cache_directory(directory: str | None = None) -> str | None:
    """The cache's folder, absolute: ``directory``, else ``$JAXPEN_CACHE_DIR``, else
    ``.cache/jax`` under the working directory; ``None`` when ``$JAXPEN_CACHE_DIR`` is set but
    empty (the cache off)."""
    return setting_folder(directory, CACHE_ENV, DEFAULT_CACHE_DIR)


def shown_folder(path: str) -> str:
    """``path`` as a command prints it: relative to the working directory where it lies
    below it, else absolute."""
    where = os.path.relpath(path)
    return path if where.startswith(os.pardir) else where


def setting_folder(directory: str | None, env: str, default: str) -> str | None:
    """A folder setting, absolute: ``directory``, else ``$env``, else ``default``; ``None`` when
    ``$env`` is set but empty (the feature off)."""
    if directory is None:
        directory = os.environ.get(env, default)
    return os.path.abspath(os.path.expanduser(directory)) if directory else None


def enable_cache(directory: str | None = None, *,
                 min_compile_time_s: float = MIN_COMPILE_TIME_S) -> str | None:
    """Turn on JAX's persistent compilation cache in :func:`cache_directory` ``(directory)``
    and return that folder, or ``None`` where the cache is off.

    Call it before the first compilation: what compiled before is neither read nor written.
    Programs that compile in under ``min_compile_time_s`` seconds are not written.  A folder
    that cannot be created or written is a warning, not an error: the run compiles everything,
    as without the cache.  Entries are keyed by the program, the XLA flags and the jaxlib and
    XLA versions, so a stale entry is never loaded; the folder only grows (``make clean``
    removes ``.cache/jax``).
    """
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    path = cache_directory(directory)
    if path is None:
        return None
    try:
        os.makedirs(path, exist_ok=True)
        problem = None if os.access(path, os.W_OK | os.X_OK) else "not writable"
    except OSError as err:
        problem = err.strerror or str(err)
    if problem:
        warnings.warn(f"compilation cache off: cannot create or write {path} ({problem}); set "
                      f"{CACHE_ENV} to a writable folder, or to nothing to silence this",
                      stacklevel=2)
        return None
    previous = jax.config.jax_compilation_cache_dir
    if previous is not None and os.path.abspath(previous) != path:
        compilation_cache.reset_cache()  # JAX opens its cache once, at the first compilation
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    # -1: every entry, however small, and JAX may not raise the floor for the filesystem
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return path


@dataclasses.dataclass(frozen=True)
class CompilationCounts:
    """What a :class:`CompilationCounter` saw.

    Attributes:
        compilations: XLA compilations, those the persistent cache served included.
        from_cache: of these, the ones loaded from the persistent cache.
        compile_s: seconds compiling the others (wall clock).
        saved_s: seconds the cache's programs took to compile when written (JAX keeps whole
            seconds), less reading them back.
        directory: the cache's folder, or ``None`` when it is off.
        large: of the others, those that took at least :data:`MIN_COMPILE_TIME_S` (the
            solver's programs; the rest are single operations run eagerly and small helpers).
        wall_s: wall-clock seconds with at least one compilation under way (less than
            ``compile_s`` where threads compiled side by side).
    """

    compilations: int = 0
    from_cache: int = 0
    compile_s: float = 0.0
    saved_s: float = 0.0
    directory: str | None = None
    large: int = 0
    wall_s: float = 0.0

    def line(self) -> str:
        """One line for a command's output, e.g. ``compilations: 14 (9 from the cache in
        .cache/jax, 150 s saved); 4 s compiling the other 5``."""
        large = f"{self.large} over {MIN_COMPILE_TIME_S:g} s; " if self.large else ""
        wall = (f", {self.wall_s:.0f} s of wall time" if 0 < self.wall_s < self.compile_s - 0.5
                else "")
        if self.directory is None:
            return (f"compilations: {self.compilations} ({large}no persistent cache); "
                    f"{self.compile_s:.0f} s compiling{wall}")
        where = shown_folder(self.directory)
        line = (f"compilations: {self.compilations} ({large}{self.from_cache} from the cache in "
                f"{where}, {max(self.saved_s, 0.0):.0f} s saved)")
        others = self.compilations - self.from_cache
        return line + (f"; {self.compile_s:.0f} s compiling the other {others}{wall}" if others
                       else "")


class CompilationCounter:
    """Counts the XLA compilations made while it is active (a context manager, or
    :meth:`start` / :meth:`stop`), in every thread; :meth:`counts` reads them at any time.

    ``directory`` is only reported, the cache's folder from :func:`enable_cache` (``None``: no
    cache).  Programs JAX already holds in memory are not compiled again and not counted.
    """

    def __init__(self, directory: str | None = None):
        self.directory = directory
        self._lock = threading.Lock()
        # a hit's event comes just before its compilation's, in the thread compiling it
        self._pending = threading.local()
        self._counts = CompilationCounts(directory=directory)
        self._spans: list[tuple[float, float]] = []  # (start, end) of each compilation, s
        self._listeners = (self._on_event, self._on_duration)
        self._active = False

    def start(self) -> CompilationCounter:
        from jax import monitoring

        if not self._active:
            monitoring.register_event_listener(self._listeners[0])
            monitoring.register_event_duration_secs_listener(self._listeners[1])
            self._active = True
        return self

    def stop(self) -> None:
        from jax import monitoring

        if self._active:
            monitoring.unregister_event_listener(self._listeners[0])
            monitoring.unregister_event_duration_listener(self._listeners[1])
            self._active = False

    def __enter__(self) -> CompilationCounter:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def counts(self) -> CompilationCounts:
        with self._lock:
            return dataclasses.replace(self._counts, wall_s=_union_length(self._spans))

    def _on_event(self, event: str, **_) -> None:
        if event == _HIT_EVENT:
            self._pending.hit = True

    def _on_duration(self, event: str, duration: float, **_) -> None:
        if event == _SAVED_EVENT:
            self._pending.saved = getattr(self._pending, "saved", 0.0) + duration
        elif event == _COMPILE_EVENT:
            hit, saved = getattr(self._pending, "hit", False), getattr(self._pending, "saved", 0.0)
            self._pending.hit, self._pending.saved = False, 0.0
            end = time.perf_counter()
            with self._lock:
                c = self._counts
                self._counts = dataclasses.replace(
                    c, compilations=c.compilations + 1, from_cache=c.from_cache + hit,
                    compile_s=c.compile_s + (0.0 if hit else duration),
                    saved_s=c.saved_s + saved,
                    large=c.large + (not hit and duration >= MIN_COMPILE_TIME_S))
                if not hit:
                    self._spans.append((end - duration, end))


def _union_length(spans) -> float:
    """Total length of the union of ``(start, end)`` intervals."""
    total, reach = 0.0, -float("inf")
    for start, end in sorted(spans):
        if end > reach:
            total += end - max(start, reach)
            reach = end
    return total
