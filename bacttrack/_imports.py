"""Import trackpy without paying for the parts of SciPy it never uses in a run.

trackpy's ``utils`` does ``from scipy import stats`` at import time, for two helpers
(``stats.mode``, ``stats.linregress``) that linking never calls. Importing
``scipy.stats`` is about half of trackpy's import (0.5 s of 1.5 s here). Before trackpy
is imported, the ``scipy`` package is given a stand-in ``stats`` attribute that imports
the real ``scipy.stats`` on its first attribute access, so the cost is paid only if a
helper is ever called. ``sys.modules`` is not touched: ``import scipy.stats`` anywhere
imports the real module (which then replaces the stand-in on the package).
"""

from __future__ import annotations

import importlib
import sys
import threading
import types
from typing import Any

_lock = threading.Lock()


class _Deferred(types.ModuleType):
    """A module attribute that imports the real module when first used."""

    def __getattr__(self, name: str) -> Any:
        # only attributes a plain module lacks reach here; import_module holds the
        # import lock, so concurrent first uses are safe
        return getattr(importlib.import_module(self.__name__), name)


def defer_submodule(package: str, name: str) -> None:
    """Give ``package`` a stand-in attribute ``name`` unless the submodule is loaded."""
    full = f"{package}.{name}"
    with _lock:
        if full in sys.modules:
            return
        pkg = importlib.import_module(package)
        if name not in vars(pkg):
            setattr(pkg, name, _Deferred(full))


def import_trackpy() -> types.ModuleType:
    """``import trackpy``, with ``scipy.stats`` deferred (see the module docstring)."""
    if "trackpy" not in sys.modules:
        defer_submodule("scipy", "stats")
    return importlib.import_module("trackpy")
