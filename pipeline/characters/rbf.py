"""Multiquadric radial basis function map: actor marker space -> character feature-point space.

Shapes: ``source (N, 3)`` actor neutral markers (head frame, mm), ``target (N, 3)`` character
feature points (character units), query ``points (..., Q, 3)`` in the source space.

The map is ``y(x) = sum_i w_i phi(|x - x_i|) [+ b_0 + B (x - shift) / scale]`` (lab paper
``000_*`` eq. 1-3; the optional linear term makes the map reproduce affine maps exactly). Kernels:

- ``"multiquadric"``: ``phi(r) = sqrt(1 + (epsilon r)^2)`` (lab paper eq. 2). Default
  ``epsilon = 1 / mean nearest-neighbour distance of the source points``, which makes the map
  independent of the unit the markers are in (scaling source and query together changes nothing).
- ``"multiquadric_c"``: ``phi(r) = sqrt(r^2 + c^2)`` with ``c`` the smallest distance between two
  source points (clustering paper ``001_*`` eq. 2-3). Since ``sqrt(r^2 + c^2) = c sqrt(1 +
  (r / c)^2)`` it is the multiquadric with ``epsilon = 1 / c`` times ``c``: the interpolant is the
  same, only the weights are divided by ``c``. ``epsilon`` given with this kernel means ``1 / c``.

Weights solve ``H W = T`` (augmented by the polynomial block) with ``scipy.linalg.solve``
(symmetric indefinite LDL^T), never an explicit inverse. The 2-norm condition number of the
system is always reported; above ``max_condition`` the map is flagged ``ill_conditioned`` and an
:class:`IllConditionedWarning` is issued.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.spatial.distance import cdist, pdist

__all__ = ["KERNELS", "IllConditionedWarning", "RBFMap", "apply_rbf", "default_epsilon", "fit_rbf"]

KERNELS = frozenset({"multiquadric", "multiquadric_c"})

# Points evaluated per block in apply_rbf: bounds the (block, N) distance matrix to a few MB.
_BLOCK_POINTS = 16384


class IllConditionedWarning(RuntimeWarning):
    """The RBF system matrix is ill-conditioned: the weights (not the fit at the centres) are
    unreliable. The message gives the condition number."""


@dataclass(frozen=True)
class RBFMap:
    """A fitted map. ``weights (N, 3)``, ``poly_coeffs (4, 3)`` or ``(0, 3)`` without the
    polynomial, applied to ``[1, (x - poly_shift) / poly_scale]``."""

    kernel: str
    epsilon: float                 # shape parameter of phi = sqrt(1 + (epsilon r)^2)
    kernel_scale: float            # phi is multiplied by this (c for "multiquadric_c", else 1)
    centers: np.ndarray            # (N, 3) source points
    weights: np.ndarray            # (N, 3)
    poly_coeffs: np.ndarray        # (4, 3) or (0, 3)
    poly_shift: np.ndarray         # (3,)
    poly_scale: np.ndarray         # (3,)
    condition_number: float
    ill_conditioned: bool

    @property
    def polynomial(self) -> bool:
        return self.poly_coeffs.shape[0] > 0

    def settings(self) -> dict:
        """JSON-able summary for artifact metadata."""
        return {
            "kernel": self.kernel,
            "epsilon": float(self.epsilon),
            "polynomial": self.polynomial,
            "condition_number": float(self.condition_number),
            "ill_conditioned": bool(self.ill_conditioned),
        }


def default_epsilon(source: np.ndarray) -> float:
    """``1 / mean nearest-neighbour distance`` of ``source (N, 3)`` (N >= 2)."""
    source = _check_points(source, "source")
    d = cdist(source, source)
    np.fill_diagonal(d, np.inf)
    nn = d.min(axis=1)
    mean_nn = float(nn.mean())
    if not np.isfinite(mean_nn) or mean_nn <= 0.0:
        raise ValueError("`source` has coincident points: nearest-neighbour distance is 0")
    return 1.0 / mean_nn


def fit_rbf(
    source: np.ndarray,
    target: np.ndarray,
    *,
    kernel: str = "multiquadric",
    epsilon: float | None = None,
    polynomial: bool = True,
    max_condition: float = 1e12,
) -> RBFMap:
    """Fit the map taking ``source (N, 3)`` onto ``target (N, 3)`` exactly.

    Parameters
    ----------
    source : (N, 3) array_like
        Distinct source points (actor neutral markers that drive the feature points).
    target : (N, 3) array_like
        Their images (character feature points).
    kernel : {"multiquadric", "multiquadric_c"}
    epsilon : float, optional
        Shape parameter; default ``1 / mean nearest-neighbour distance`` for ``"multiquadric"``
        and ``1 / min pairwise distance`` (``c``) for ``"multiquadric_c"``.
    polynomial : bool
        Add the linear polynomial term (needs N >= 4 points not in one plane).
    max_condition : float
        Condition number above which the map is flagged and a warning issued.

    Returns
    -------
    RBFMap

    Raises
    ------
    ValueError
        Bad shapes, unknown kernel, non-positive epsilon, coincident source points.

    Warns
    -----
    IllConditionedWarning
        When the condition number exceeds ``max_condition`` or the system is singular.
    """
    source, target, epsilon, kernel_scale = _fit_inputs(source, target, kernel, epsilon, polynomial)
    n = source.shape[0]
    a, rhs, shift, scale = _system(source, target, epsilon, kernel_scale, polynomial)
    sol, condition, ill = _solve(a, rhs, max_condition)
    if ill:
        warnings.warn(
            f"RBF system is ill-conditioned (condition number {condition:.3g} > "
            f"{max_condition:.3g}, kernel={kernel}, epsilon={epsilon:.6g}, N={n}): the weights "
            "are unreliable; try a larger epsilon or fewer, better spread points",
            IllConditionedWarning,
            stacklevel=2,
        )
    return RBFMap(
        kernel=kernel,
        epsilon=epsilon,
        kernel_scale=kernel_scale,
        centers=source.copy(),
        weights=np.ascontiguousarray(sol[:n]),
        poly_coeffs=np.ascontiguousarray(sol[n:]) if polynomial else np.zeros((0, 3)),
        poly_shift=shift,
        poly_scale=scale,
        condition_number=condition,
        ill_conditioned=ill,
    )


def _fit_inputs(
    source: np.ndarray, target: np.ndarray, kernel: str, epsilon: float | None, polynomial: bool
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Checked ``(source, target, epsilon, kernel_scale)`` of :func:`fit_rbf` (defaults resolved)."""
    if kernel not in KERNELS:
        raise ValueError(f"`kernel` must be one of {sorted(KERNELS)}, got {kernel!r}")
    source = _check_points(source, "source")
    target = np.asarray(target, dtype=np.float64)
    if target.shape != source.shape:
        raise ValueError(
            f"`target` must have shape {source.shape} like `source`, got {target.shape}"
        )
    if not np.all(np.isfinite(target)):
        raise ValueError("`target` contains NaN or inf")
    n = source.shape[0]
    if polynomial and n < 4:
        raise ValueError(f"`source` needs at least 4 points with polynomial=True, got {n}")

    min_dist = float(pdist(source).min())
    if min_dist <= 0.0:
        raise ValueError("`source` has coincident points: the interpolation is not defined")
    if epsilon is None:
        epsilon = 1.0 / min_dist if kernel == "multiquadric_c" else default_epsilon(source)
    epsilon = float(epsilon)
    if not np.isfinite(epsilon) or epsilon <= 0.0:
        raise ValueError(f"`epsilon` must be a positive finite number, got {epsilon}")
    kernel_scale = 1.0 / epsilon if kernel == "multiquadric_c" else 1.0
    return source, target, epsilon, kernel_scale


def _system(
    source: np.ndarray, target: np.ndarray, epsilon: float, kernel_scale: float, polynomial: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(A, rhs, poly_shift, poly_scale)``: ``H`` (N, N), bordered by the polynomial block."""
    n = source.shape[0]
    h = _phi(cdist(source, source), epsilon, kernel_scale)
    shift, scale = _poly_frame(source)
    if not polynomial:
        return h, target, shift, scale
    p = _poly_matrix(source, shift, scale)
    m = p.shape[1]
    a = np.zeros((n + m, n + m))
    a[:n, :n] = h
    a[:n, n:] = p
    a[n:, :n] = p.T
    rhs = np.zeros((n + m, 3))
    rhs[:n] = target
    return a, rhs, shift, scale


def _solve(a: np.ndarray, rhs: np.ndarray, max_condition: float) -> tuple[np.ndarray, float, bool]:
    """``(solution, 2-norm condition number, ill-conditioned)`` of ``A x = rhs``."""
    condition = float(np.linalg.cond(a))
    ill = not np.isfinite(condition) or condition > max_condition
    with warnings.catch_warnings():
        # scipy warns on its own estimate; we report the exact 2-norm figure instead.
        warnings.simplefilter("ignore", scipy.linalg.LinAlgWarning)
        try:
            sol = scipy.linalg.solve(a, rhs, assume_a="sym")
        except np.linalg.LinAlgError:
            sol = scipy.linalg.lstsq(a, rhs)[0]
            ill = True
    return sol, condition, ill


def apply_rbf(rbf_map: RBFMap, points: np.ndarray) -> np.ndarray:
    """Evaluate the map at ``points (..., Q, 3)`` (any leading axes, e.g. frames).

    All points of all frames go through one distance matrix and one matrix product (in blocks of
    a few thousand points to bound memory), never a Python loop per frame.

    Returns
    -------
    (..., Q, 3) float64 ndarray
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim < 2 or points.shape[-1] != 3:
        raise ValueError(f"`points` must have shape (..., Q, 3), got {points.shape}")
    flat = points.reshape(-1, 3)
    out = np.empty_like(flat)
    for start in range(0, flat.shape[0], _BLOCK_POINTS):
        block = flat[start:start + _BLOCK_POINTS]
        phi = _phi(cdist(block, rbf_map.centers), rbf_map.epsilon, rbf_map.kernel_scale)
        res = phi @ rbf_map.weights
        if rbf_map.polynomial:
            res += _poly_matrix(block, rbf_map.poly_shift, rbf_map.poly_scale) @ rbf_map.poly_coeffs
        out[start:start + _BLOCK_POINTS] = res
    return out.reshape(points.shape)


def _phi(r: np.ndarray, epsilon: float, kernel_scale: float) -> np.ndarray:
    phi = np.sqrt(1.0 + (epsilon * r) ** 2)
    if kernel_scale != 1.0:
        phi *= kernel_scale
    return phi


def _poly_frame(source: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # Centre and scale the polynomial's coordinates (as scipy does) so its block is well scaled.
    lo, hi = source.min(axis=0), source.max(axis=0)
    shift = (hi + lo) / 2.0
    scale = (hi - lo) / 2.0
    scale[scale == 0.0] = 1.0
    return shift, scale


def _poly_matrix(x: np.ndarray, shift: np.ndarray, scale: np.ndarray) -> np.ndarray:
    return np.hstack([np.ones((x.shape[0], 1)), (x - shift) / scale])


def _check_points(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 2:
        raise ValueError(f"`{name}` must have shape (N, 3) with N >= 2, got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError(f"`{name}` contains NaN or inf")
    return points
