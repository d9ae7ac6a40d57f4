"""Deferred ``scipy.stats`` under trackpy (bacttrack._imports)."""

import subprocess
import sys
import textwrap


def _fresh(code: str) -> str:
    res = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr
    return res.stdout.strip()


def test_linking_does_not_import_scipy_stats():
    out = _fresh(
        """
        import sys
        import bacttrack.link
        print("scipy.stats" in sys.modules)
        """
    )
    assert out == "False"


def test_deferred_stats_loads_on_first_use_and_gives_real_results():
    out = _fresh(
        """
        import sys
        import numpy as np
        import bacttrack.link
        import trackpy.utils as tu
        assert "scipy.stats" not in sys.modules
        # a trackpy helper that uses scipy.stats: the real module is loaded on demand
        print(float(tu.stats.mode(np.array([1, 2, 2, 3]), keepdims=False).mode))
        import scipy, scipy.stats
        print("scipy.stats" in sys.modules, type(scipy.stats).__name__)
        """
    )
    assert out.splitlines() == ["2.0", "True module"]


def test_already_imported_stats_is_left_alone():
    out = _fresh(
        """
        import scipy.stats, scipy
        real = scipy.stats
        from bacttrack._imports import defer_submodule, import_trackpy
        defer_submodule("scipy", "stats")
        import_trackpy()
        import trackpy.utils as tu
        print(scipy.stats is real, tu.stats is real)
        """
    )
    assert out == "True True"
