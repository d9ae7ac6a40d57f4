r"""Regularized Stokes kernels for the blob of the paper's supplementary material.

Blob (supplementary "Mathematical framework"):

.. math:: \phi_\varepsilon(r) = \frac{15\varepsilon^4}{8\pi (r^2+\varepsilon^2)^{7/2}},
   \qquad \int_{\mathbb R^3}\phi_\varepsilon = 1.

With :math:`R^2 = r^2 + \varepsilon^2` the exact Stokes solutions for a blob of force
``f`` and a blob of torque ``n`` (force density :math:`\tfrac12\nabla\times(n\phi)`) are
(Cortez, Fauci & Medovikov 2005; Olson, Lim & Cortez 2013, J. Comput. Phys. 238)

* regularized Stokeslet  :math:`u = \frac{(r^2+2\varepsilon^2) f + (f\cdot r) r}{8\pi\mu R^3}`
* regularized rotlet     :math:`u = \frac{2r^2+5\varepsilon^2}{16\pi\mu R^5}\, n\times r`
* rotation from a force  :math:`\omega = \tfrac12\nabla\times u
  = \frac{2r^2+5\varepsilon^2}{16\pi\mu R^5}\, f\times r`
* rotation from a torque :math:`\omega = \frac{(10\varepsilon^4-7\varepsilon^2r^2-2r^4)\,n
  + 3(2r^2+7\varepsilon^2)(n\cdot r)\,r}{32\pi\mu R^7}`

Derivation of the torque kernels (checked numerically in ``tests/test_sim_kernels.py``):
the torque forcing is divergence free, so the pressure is constant and
:math:`\mu\Delta u = -\tfrac12\nabla\times(n\phi)`, i.e. :math:`u = \frac{1}{2\mu} n\times\nabla G`
with :math:`\Delta G = \phi`, :math:`G'(r)/r = (2r^2+5\varepsilon^2)/(8\pi R^5)`.
Then :math:`\omega = \tfrac12\nabla\times u = \frac{1}{4\mu}[n\phi - (n\cdot\nabla)\nabla G]`,
which gives the last formula.  All kernels reduce to the singular Stokeslet, rotlet and
rotlet dipole for :math:`r \gg \varepsilon`.

``r = x - X_k`` is the vector from the source to the target.  Forces and torques are
those *exerted on the fluid*.

Units (one place for the whole simulator): lengths in µm, time in s, mass in g.
Hence viscosity is in g/(µm·s) (water, 1 mPa·s = 1e-6 g/(µm·s)), force in
g·µm/s² = 1e-9 N = 1 nN, and torque in g·µm²/s² = 1e-15 N·m = 1000 nN·nm.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "WATER_MU",
    "NNM_TO_CODE",
    "nnm_to_code",
    "code_to_nnm",
    "blob",
    "stokeslet_velocity",
    "stokeslet_matrix",
    "rotlet_velocity",
    "rotlet_matrix",
    "stokeslet_angular_velocity",
    "dipole_angular_velocity",
    "dipole_angular_matrix",
    "stokeslet_angular_matrix",
]

#: Viscosity of water, 1 mPa·s, in code units g/(µm·s).
WATER_MU: float = 1e-6
#: One nN·nm in code torque units (g·µm²/s² = 1000 nN·nm).
NNM_TO_CODE: float = 1e-3

_CHUNK = 2_000_000  # pair interactions per chunk in the matrix-free kernels


def nnm_to_code(torque_nnm: float) -> float:
    """Convert a torque in nN·nm into code units (g·µm²/s²).

    Parameters
    ----------
    torque_nnm : float
        Torque in nN·nm.

    Returns
    -------
    float
        Torque in g·µm²/s².
    """
    return float(torque_nnm) * NNM_TO_CODE


def code_to_nnm(torque_code: float) -> float:
    """Convert a torque in code units (g·µm²/s²) into nN·nm."""
    return float(torque_code) / NNM_TO_CODE


def _check(eps, mu: float) -> None:
    e = np.asarray(eps, dtype=np.float64)
    if not (np.all(np.isfinite(e)) and np.all(e > 0)):
        raise ValueError(f"regularization eps must be positive, got {eps!r}")
    if not (np.isfinite(mu) and mu > 0):
        raise ValueError(f"viscosity mu must be positive, got {mu!r}")


def _eps(eps, n: int):
    """Scalar ε, or one ε per source broadcast as a row (shape (1, N))."""
    e = np.asarray(eps, dtype=np.float64)
    if e.ndim == 0:
        return float(e)
    if e.shape != (n,):
        raise ValueError(f"eps must be a scalar or have one value per source ({n}), got {e.shape}")
    return e[None, :]


def _as_points(a: ArrayLike, name: str) -> NDArray[np.float64]:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 3:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {arr.shape}")
    return arr


def blob(r: ArrayLike, eps: float) -> NDArray[np.float64]:
    r"""Blob function :math:`\phi_\varepsilon(r) = 15\varepsilon^4/(8\pi(r^2+\varepsilon^2)^{7/2})`.

    Parameters
    ----------
    r : array_like
        Distances (any shape).
    eps : float
        Regularization parameter (µm).

    Returns
    -------
    ndarray
        Blob values, same shape as ``r`` (units 1/µm³).
    """
    r = np.asarray(r, dtype=np.float64)
    return 15.0 * eps**4 / (8.0 * np.pi * (r * r + eps * eps) ** 3.5)


def _chunks(m: int, n: int):
    step = max(1, _CHUNK // max(n, 1))
    for start in range(0, m, step):
        yield slice(start, min(m, start + step))


def stokeslet_velocity(
    targets: ArrayLike,
    sources: ArrayLike,
    forces: ArrayLike,
    *,
    eps: float,
    mu: float = WATER_MU,
) -> NDArray[np.float64]:
    """Velocity at ``targets`` induced by regularized point forces at ``sources``.

    Parameters
    ----------
    targets : array_like, shape (M, 3)
        Evaluation points (µm).
    sources : array_like, shape (N, 3)
        Force locations (µm).
    forces : array_like, shape (N, 3)
        Forces exerted on the fluid (nN = g·µm/s²).
    eps : float or array_like, shape (N,)
        Regularization parameter (µm), one value or one per source.
    mu : float, optional
        Dynamic viscosity in g/(µm·s); water by default.

    Returns
    -------
    ndarray, shape (M, 3)
        Velocities (µm/s).
    """
    _check(eps, mu)
    x = _as_points(targets, "targets")
    y = _as_points(sources, "sources")
    f = _as_points(forces, "forces")
    if f.shape != y.shape:
        raise ValueError("forces must have the same shape as sources")
    out = np.empty_like(x)
    e2 = _eps(eps, y.shape[0]) ** 2
    c = 1.0 / (8.0 * np.pi * mu)
    for sl in _chunks(x.shape[0], y.shape[0]):
        r = x[sl, None, :] - y[None, :, :]
        r2 = np.einsum("mnk,mnk->mn", r, r)
        inv = c / (r2 + e2) ** 1.5
        h1 = (r2 + 2.0 * e2) * inv
        fr = np.einsum("mnk,nk->mn", r, f)
        out[sl] = h1 @ f + np.einsum("mn,mnk->mk", fr * inv, r)
    return out


def stokeslet_matrix(
    targets: ArrayLike, sources: ArrayLike, *, eps: float, mu: float = WATER_MU
) -> NDArray[np.float64]:
    """Dense regularized Stokeslet matrix.

    Parameters
    ----------
    targets : array_like, shape (M, 3)
    sources : array_like, shape (N, 3)
    eps : float
        Regularization parameter (µm).
    mu : float, optional
        Viscosity in g/(µm·s).

    Returns
    -------
    ndarray, shape (3M, 3N)
        ``S`` with ``u.ravel() == S @ f.ravel()`` (point-major, xyz-minor ordering).
    """
    _check(eps, mu)
    x = _as_points(targets, "targets")
    y = _as_points(sources, "sources")
    m, n = x.shape[0], y.shape[0]
    r = x[:, None, :] - y[None, :, :]
    r2 = np.einsum("mnk,mnk->mn", r, r)
    e2 = _eps(eps, y.shape[0]) ** 2
    inv = 1.0 / (8.0 * np.pi * mu * (r2 + e2) ** 1.5)
    s = np.empty((m, 3, n, 3))
    for i in range(3):
        for j in range(3):
            s[:, i, :, j] = r[:, :, i] * r[:, :, j] * inv
        s[:, i, :, i] += (r2 + 2.0 * e2) * inv
    return s.reshape(3 * m, 3 * n)


def _cross_matrix_blocks(r: NDArray[np.float64], h: NDArray[np.float64]) -> NDArray[np.float64]:
    """Blocks ``A[m, :, n, :]`` with ``A @ v = h * (v x r)`` (v at source n)."""
    m, n = h.shape
    a = np.zeros((m, 3, n, 3))
    # (v x r)_i = eps_ijk v_j r_k  ->  A_ij = eps_ijk r_k = -[r]_x,ij
    a[:, 0, :, 1] = h * r[:, :, 2]
    a[:, 0, :, 2] = -h * r[:, :, 1]
    a[:, 1, :, 0] = -h * r[:, :, 2]
    a[:, 1, :, 2] = h * r[:, :, 0]
    a[:, 2, :, 0] = h * r[:, :, 1]
    a[:, 2, :, 1] = -h * r[:, :, 0]
    return a.reshape(3 * m, 3 * n)


def _rotlet_factor(r2: NDArray[np.float64], eps: float, mu: float) -> NDArray[np.float64]:
    e2 = eps * eps
    return (2.0 * r2 + 5.0 * e2) / (16.0 * np.pi * mu * (r2 + e2) ** 2.5)


def _cross_velocity(x, y, v, eps, mu) -> NDArray[np.float64]:
    out = np.empty_like(x)
    for sl in _chunks(x.shape[0], y.shape[0]):
        r = x[sl, None, :] - y[None, :, :]
        r2 = np.einsum("mnk,mnk->mn", r, r)
        h = _rotlet_factor(r2, _eps(eps, y.shape[0]), mu)
        out[sl] = np.einsum("mn,mnk->mk", h, np.cross(v[None, :, :], r))
    return out


def rotlet_velocity(
    targets: ArrayLike,
    sources: ArrayLike,
    torques: ArrayLike,
    *,
    eps: float,
    mu: float = WATER_MU,
) -> NDArray[np.float64]:
    """Velocity induced by regularized point torques (regularized rotlet).

    Parameters
    ----------
    targets : array_like, shape (M, 3)
    sources : array_like, shape (N, 3)
    torques : array_like, shape (N, 3)
        Torques exerted on the fluid (g·µm²/s²).
    eps : float
    mu : float, optional

    Returns
    -------
    ndarray, shape (M, 3)
        ``u = sum (2r²+5ε²)/(16πμ(r²+ε²)^{5/2}) n × r``.
    """
    _check(eps, mu)
    x = _as_points(targets, "targets")
    y = _as_points(sources, "sources")
    n = _as_points(torques, "torques")
    if n.shape != y.shape:
        raise ValueError("torques must have the same shape as sources")
    return _cross_velocity(x, y, n, eps, mu)


def rotlet_matrix(
    targets: ArrayLike, sources: ArrayLike, *, eps: float, mu: float = WATER_MU
) -> NDArray[np.float64]:
    """Dense matrix of :func:`rotlet_velocity`: ``u.ravel() = R @ n.ravel()``, shape (3M, 3N).

    The same matrix maps point forces to the angular velocity
    (:func:`stokeslet_angular_velocity`).
    """
    _check(eps, mu)
    x = _as_points(targets, "targets")
    y = _as_points(sources, "sources")
    r = x[:, None, :] - y[None, :, :]
    r2 = np.einsum("mnk,mnk->mn", r, r)
    return _cross_matrix_blocks(r, _rotlet_factor(r2, _eps(eps, y.shape[0]), mu))


def stokeslet_angular_velocity(
    targets: ArrayLike,
    sources: ArrayLike,
    forces: ArrayLike,
    *,
    eps: float,
    mu: float = WATER_MU,
) -> NDArray[np.float64]:
    """Local fluid rotation ω = ½∇×u induced by regularized point forces.

    Returns
    -------
    ndarray, shape (M, 3)
        ``ω = sum (2r²+5ε²)/(16πμ(r²+ε²)^{5/2}) f × r`` (rad/s).
    """
    _check(eps, mu)
    x = _as_points(targets, "targets")
    y = _as_points(sources, "sources")
    f = _as_points(forces, "forces")
    if f.shape != y.shape:
        raise ValueError("forces must have the same shape as sources")
    return _cross_velocity(x, y, f, eps, mu)


def dipole_angular_velocity(
    targets: ArrayLike,
    sources: ArrayLike,
    torques: ArrayLike,
    *,
    eps: float,
    mu: float = WATER_MU,
) -> NDArray[np.float64]:
    """Local fluid rotation ω = ½∇×u induced by regularized point torques.

    Returns
    -------
    ndarray, shape (M, 3)
        ``ω = sum [(10ε⁴−7ε²r²−2r⁴) n + 3(2r²+7ε²)(n·r) r] / (32πμ(r²+ε²)^{7/2})``.
    """
    _check(eps, mu)
    x = _as_points(targets, "targets")
    y = _as_points(sources, "sources")
    n = _as_points(torques, "torques")
    if n.shape != y.shape:
        raise ValueError("torques must have the same shape as sources")
    e2 = _eps(eps, y.shape[0]) ** 2
    c = 1.0 / (32.0 * np.pi * mu)
    out = np.empty_like(x)
    for sl in _chunks(x.shape[0], y.shape[0]):
        r = x[sl, None, :] - y[None, :, :]
        r2 = np.einsum("mnk,mnk->mn", r, r)
        inv = c / (r2 + e2) ** 3.5
        a = (10.0 * e2 * e2 - 7.0 * e2 * r2 - 2.0 * r2 * r2) * inv
        b = 3.0 * (2.0 * r2 + 7.0 * e2) * inv
        nr = np.einsum("mnk,nk->mn", r, n)
        out[sl] = a @ n + np.einsum("mn,mnk->mk", b * nr, r)
    return out


def dipole_angular_matrix(
    targets: ArrayLike, sources: ArrayLike, *, eps: float, mu: float = WATER_MU
) -> NDArray[np.float64]:
    """Dense matrix of :func:`dipole_angular_velocity`, shape (3M, 3N)."""
    _check(eps, mu)
    x = _as_points(targets, "targets")
    y = _as_points(sources, "sources")
    m, nn = x.shape[0], y.shape[0]
    r = x[:, None, :] - y[None, :, :]
    r2 = np.einsum("mnk,mnk->mn", r, r)
    e2 = _eps(eps, y.shape[0]) ** 2
    inv = 1.0 / (32.0 * np.pi * mu * (r2 + e2) ** 3.5)
    a = (10.0 * e2 * e2 - 7.0 * e2 * r2 - 2.0 * r2 * r2) * inv
    b = 3.0 * (2.0 * r2 + 7.0 * e2) * inv
    s = np.empty((m, 3, nn, 3))
    for i in range(3):
        for j in range(3):
            s[:, i, :, j] = b * r[:, :, i] * r[:, :, j]
        s[:, i, :, i] += a
    return s.reshape(3 * m, 3 * nn)


def stokeslet_angular_matrix(
    targets: ArrayLike, sources: ArrayLike, *, eps: float, mu: float = WATER_MU
) -> NDArray[np.float64]:
    """Dense matrix of :func:`stokeslet_angular_velocity` (identical to :func:`rotlet_matrix`)."""
    return rotlet_matrix(targets, sources, eps=eps, mu=mu)
