"""Soil models: the interface every solver talks to, and its two implementations.

* :mod:`jaxpen.soil.interface`: :class:`AbstractSoil`, the parts all soil models share, the
  registry and :func:`load_soil`;
* :mod:`jaxpen.soil.grigoryan`: Grigoryan's sand, :class:`SandParams` (the default soil);
* :mod:`jaxpen.soil.tabulated`: :class:`TabulatedSoil`, a tabulated loading curve with
  Drucker–Prager strength.

Grigoryan's functions are this package's own names (``jaxpen.soil.loading_pressure``,
``jaxpen.soil.radial_return``, ...), as when ``jaxpen.soil`` was that one module.
"""

from . import interface, grigoryan, tabulated
from .grigoryan import *  # noqa: F403
from .grigoryan import __all__ as _grigoryan_names
from .interface import AbstractSoil, load_soil
from .tabulated import TabulatedSoil

__all__ = [*_grigoryan_names, "AbstractSoil", "TabulatedSoil", "load_soil"]


def __getattr__(name):
    # The rest of Grigoryan's module (e.g. ``jaxpen.soil._loading``) as before the split.
    try:
        return getattr(grigoryan, name)
    except AttributeError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None


def __dir__():
    return sorted(set(globals()) | set(dir(grigoryan)))
