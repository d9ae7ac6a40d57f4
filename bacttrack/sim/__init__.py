"""Regularized-Stokeslet swimmer simulator (independent of the tracking code).

Submodules
----------
kernels
    Regularized Stokeslet / rotlet kernels of the paper's blob and the unit system.
geometry
    Cell body, helical flagellum and wrapped configuration.
rigid
    Rigid-body mobility problem in shear flow and the trajectory integrator.
project
    Projection of simulated trajectories into the frames.csv schema.
command
    The ``simulate`` click command.
"""

from __future__ import annotations

from .kernels import NNM_TO_CODE, WATER_MU

__all__ = ["NNM_TO_CODE", "WATER_MU"]
