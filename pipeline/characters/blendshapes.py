"""Blend-weight solvers: head-stabilised marker displacements -> per-frame blendshape weights.

Shapes: ``targets (F, M, 3)`` (or ``(F, 3M)``) marker displacements from the neutral face, head
frame, mm; ``basis (K, M, 3)`` (or ``(K, 3M)``) the K basis shapes' marker displacements from the
same neutral; ``weights (F, K)``. A frame is modelled as ``t_f ~ sum_k w_fk b_k`` (the delta
blendshape model, framework paper ``004_*`` eq. 3-4, ``f = b_0 + B w``).

Methods (:data:`METHODS`), all from the course notes ``003_*`` and the framework paper ``004_*``:

- ``"lstsq"``: unconstrained least squares, one factorisation of ``B`` for every frame.
- ``"nnls"``: non-negative least squares (Chuang and Bregler, ``003_*`` "Chuang and Bregler [4]":
  negative weights are refused because large counterbalanced weights look wrong on the target).
  Solved on the ``K x K`` normal equations ``G = B^T B`` (formed once) by a Lawson-Hanson
  active-set method per frame, warm-started from the previous frame's support; frames whose
  unconstrained answer is already non-negative are finished in one vectorised step.
- ``"convex"``: ``w >= 0, sum w <= 1`` by quadratic programming (Choe and Ko, ``003_*`` "Choe and
  Ko [3]"), then their geometric correction (see :func:`solve_weights`), iterated to convergence.
- ``"euclidean"`` and ``"pca"``: the distance weightings of ``004_*`` section V "Redirection"
  (eq. 5), as baselines: see :func:`distance_weights`.

ICP and the Hausdorff distance (``004_*``'s other two schemes) are not offered: both exist to
match point clouds whose correspondence is unknown, while our markers are labelled, so the
nearest-point matching only throws away the known correspondence; and ICP's rigid fit is already
done by head stabilisation, where a per-shape rigid fit would absorb real expression motion (an
open jaw rotates the lower face). With known correspondence both reduce to the ``"euclidean"``
scheme (ICP) or to its maximum-over-markers variant (Hausdorff).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.linalg.lapack import dposv as _dposv

__all__ = ["METHODS", "BasisChoice", "WeightSolve", "check_rank", "choose_basis", "distance_weights",
           "solve_weights"]

METHODS = frozenset({"lstsq", "nnls", "convex", "euclidean", "pca"})

# Tolerance on the bound multipliers of the active-set solves, relative to max |B t| or max |G|.
_KKT_TOL = 1e-11


@dataclass(frozen=True)
class WeightSolve:
    """What :func:`solve_weights` found.

    Attributes
    ----------
    weights : (F, K) ndarray
        float64, one row per frame.
    basis : (K, M, 3) ndarray
        The basis the weights combine: the given one, or Choe and Ko's corrected one for
        ``"convex"`` with ``correction_iterations > 0``.
    method : str
    corrections : int
        Geometric-correction rounds run (0 for every method but ``"convex"``).
    converged : bool
        ``False`` only when the geometric correction stopped at ``correction_iterations``
        without reaching ``correction_tol``.
    """

    weights: np.ndarray
    basis: np.ndarray
    method: str
    corrections: int = 0
    converged: bool = True

    def reconstruct(self) -> np.ndarray:
        """``(F, M, 3)`` displacements ``sum_k w_fk b_k`` on :attr:`basis`."""
        return np.einsum("fk,kmc->fmc", self.weights, self.basis)


@dataclass(frozen=True)
class BasisChoice:
    """Chuang and Bregler's basis chosen from a performance (:func:`choose_basis`).

    Attributes
    ----------
    frames : (k,) ndarray
        int, the chosen frame indices, in the order min of PC 1, max of PC 1, min of PC 2, ...
    components : (P, 3M) ndarray
        The leading principal components used (unit rows), ``P = ceil(k / 2)``.
    mean : (3M,) ndarray
        The performance's mean frame the components are centred on.
    """

    frames: np.ndarray
    components: np.ndarray
    mean: np.ndarray


# --------------------------------------------------------------------------------------------
# Input checks


def _as_frames(x: np.ndarray, name: str, m: int | None = None) -> np.ndarray:
    """``(N, 3M)`` float64 from ``(N, M, 3)`` or ``(N, 3M)``; ValueError on shape or NaN."""
    a = np.asarray(x, dtype=float)
    if a.ndim == 3 and a.shape[2] == 3:
        a = a.reshape(a.shape[0], 3 * a.shape[1])
    elif a.ndim != 2:
        raise ValueError(f"`{name}` must be (N, M, 3) or (N, 3M), got shape {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0 or a.shape[1] % 3:
        raise ValueError(f"`{name}` must be (N, M, 3) or (N, 3M) with N, M > 0, got shape {a.shape}")
    if m is not None and a.shape[1] != 3 * m:
        raise ValueError(f"`{name}` has {a.shape[1] // 3} markers, the basis has {m}: "
                         f"shape {np.shape(x)}")
    bad = ~np.isfinite(a)
    if bad.any():
        rows = np.flatnonzero(bad.any(axis=1))
        raise ValueError(f"`{name}` has NaN or inf in {rows.size} rows (first: row {rows[0]}); "
                         "drop or gap-fill those frames first")
    return a


def check_rank(b: np.ndarray) -> None:
    """ValueError when the basis shapes ``(K, 3M)`` are linearly dependent (weights would not be
    unique): the singular values below ``s_max max(K, 3M) eps`` count as zero."""
    s = scipy.linalg.svdvals(b)
    rank = int(np.sum(s > s[0] * max(b.shape) * np.finfo(float).eps)) if s[0] > 0 else 0
    if rank < b.shape[0]:
        raise ValueError(f"`basis` is rank-deficient: rank {rank} < {b.shape[0]} shapes "
                         f"(K must be at most 3M = {b.shape[1]} and the shapes independent)")


# --------------------------------------------------------------------------------------------
# The active-set solver on the normal equations


def _active_set(g: np.ndarray, c: np.ndarray, w: np.ndarray, *, simplex: bool,
                tol: float, steps: int = 0) -> tuple[np.ndarray, float] | None:
    """Minimise ``0.5 w'Gw - c'w`` over ``w >= 0`` (and ``sum w = 1`` when ``simplex``).

    Lawson and Hanson's active-set method (their NNLS, ch. 23) on the normal equations: solve on
    the passive set, step back to feasibility when a weight would turn negative, free the bound
    with the most negative multiplier, until every multiplier is ``>= -tol``. With ``simplex``
    each passive-set solve also gives ``G_PP^-1 1`` (one Cholesky, two right-hand sides) and the
    equality's multiplier ``mu`` by elimination. ``w`` is a feasible start (its support is the
    first passive set). Returns the minimiser and ``mu`` (0 without ``simplex``); ``None`` when
    it has not converged in ``steps`` outer steps (default ``3K``) or a passive Gram block is
    not positive definite (the caller then falls back, see :func:`_fallback`).
    """
    k = g.shape[0]
    # the passive set as an index list (any order) with its weights: small arrays, few calls
    idx = (w > 0).nonzero()[0]
    wi = w[idx]
    rhs = np.column_stack([c, np.ones(k)]) if simplex else c
    zi, mu = wi, 0.0
    for _ in range(steps or 3 * k + 3):
        while True:   # inner loop: solve on the passive set, step back to feasibility
            if idx.size:
                _, sol, info = _dposv(g[idx[:, None], idx], rhs[idx])
                if info:
                    return None
                if simplex:
                    mu = (sol[:, 0].sum() - 1.0) / sol[:, 1].sum()
                    zi = sol[:, 0] - mu * sol[:, 1]
                else:
                    zi = sol
            else:
                zi = wi
            if not idx.size or zi.min() > 0:   # (numpy calls cost microseconds: few of them)
                break
            neg = zi <= 0
            gap = wi - zi
            ratio = np.where(neg, wi / np.where(neg & (gap > 0), gap, 1.0), np.inf)
            i = int(ratio.argmin())
            wi = wi + ratio[i] * (zi - wi)
            keep = wi > 0
            keep[i] = False   # exactly: round-off must not keep the blocking weight passive
            idx, wi = idx[keep], wi[keep]
        wi = zi
        out = np.zeros(k)
        out[idx] = zi
        # multipliers of the bounds: (G w - c + mu 1)_j, which must be >= 0 off the support
        dual = g.dot(out)
        dual -= c - mu if simplex else c
        dual[idx] = np.inf
        j = int(dual.argmin())
        if dual[j] >= -tol:
            return out, mu
        idx, wi = np.append(idx, j), np.append(wi, 0.0)
    return None


def _solve_frames(b: np.ndarray, t: np.ndarray, *, simplex_cap: bool, smoothness: float) -> np.ndarray:
    """``(F, K)`` non-negative weights (summing to at most 1 when ``simplex_cap``), frame by frame
    in time order, each warm-started from the previous frame's answer; ``smoothness`` adds
    ``lambda |w_f - w_{f-1}|^2`` to frame f's objective (folded into ``G`` and ``c``)."""
    nf, k = t.shape[0], b.shape[0]
    g = b @ b.T + smoothness * np.eye(k)
    c_all = t @ b.T
    tol = _KKT_TOL * max(float(np.abs(c_all).max()), float(np.abs(g).max()), np.finfo(float).tiny)
    out = np.zeros((nf, k))
    if smoothness == 0.0:
        # vectorised first pass: frames whose unconstrained optimum is feasible are done
        free = scipy.linalg.cho_solve(scipy.linalg.cho_factor(g), c_all.T).T
        ok = (free >= 0).all(axis=1)
        if simplex_cap:
            ok &= free.sum(axis=1) <= 1.0
        out[ok] = free[ok]
    else:
        ok = np.zeros(nf, dtype=bool)
    prev = np.zeros(k)
    for f, done in enumerate(ok.tolist()):
        if done:
            prev = out[f]
            continue
        c = c_all[f] + smoothness * prev if smoothness else c_all[f]
        w = None
        if simplex_cap and abs(prev.sum() - 1.0) < 1e-9:
            # the previous frame was on the face sum = 1: try it first; a multiplier mu >= 0
            # of the sum row proves the optimum of the inequality problem (KKT)
            found = _active_set(g, c, prev, simplex=True, tol=tol)
            if found is not None and found[1] >= -tol:
                w = found[0]
        if w is None:
            found = _active_set(g, c, prev, simplex=False, tol=tol)
            w = found[0] if found is not None else _fallback(b, t[f], prev, smoothness, False)
            if simplex_cap and w.sum() > 1.0:
                # the optimum over {w >= 0, sum <= 1} is on the face sum = 1 (G is definite)
                found = _active_set(g, c, w / w.sum(), simplex=True, tol=tol)
                w = found[0] if found is not None else _fallback(b, t[f], prev, smoothness, True)
        out[f] = w
        prev = w
    return out


def _fallback(b: np.ndarray, t: np.ndarray, prev: np.ndarray, smoothness: float,
              simplex: bool) -> np.ndarray:
    """One frame the warm-started active set did not finish (cycling; not seen in practice).

    NNLS: :func:`scipy.optimize.nnls` on the system with the smoothness term as extra rows.
    On the face ``sum w = 1``: the active set again from a cold start (the best vertex) with
    ``50 K`` steps; ArithmeticError if even that does not finish.
    """
    from scipy.optimize import nnls

    k = b.shape[0]
    r = np.sqrt(smoothness)
    aug_b, aug_t = np.hstack([b, r * np.eye(k)]), np.append(t, r * prev)
    if not simplex:
        return nnls(aug_b.T, aug_t)[0]
    g, c = aug_b @ aug_b.T, aug_b @ aug_t
    start = np.zeros(k)
    start[int(np.argmax(c - 0.5 * np.diag(g)))] = 1.0
    tol = _KKT_TOL * max(float(np.abs(c).max()), float(np.abs(g).max()), np.finfo(float).tiny)
    found = _active_set(g, c, start, simplex=True, tol=tol, steps=50 * k)
    if found is None:
        raise ArithmeticError("the convex weight QP did not converge (50 K active-set steps)")
    return found[0]


# --------------------------------------------------------------------------------------------
# Unconstrained least squares


def _lstsq(b: np.ndarray, t: np.ndarray, smoothness: float) -> np.ndarray:
    """``(F, K)`` least-squares weights; with ``smoothness`` the whole take at once.

    ``min sum_f |B^T w_f - t_f|^2 + lambda sum_f |w_f - w_{f-1}|^2`` has normal equations
    ``(I_F (x) G + lambda L (x) I_K) w = c`` with ``L`` the path-graph Laplacian (tridiagonal).
    In the eigenbasis ``G = V diag(s) V^T`` they split into K tridiagonal systems
    ``(s_k I + lambda L) u_k = (C V)_k``, each solved with :func:`scipy.linalg.solve_banded`.
    """
    if smoothness == 0.0:
        return scipy.linalg.lstsq(b.T, t.T, lapack_driver="gelsy")[0].T
    nf = t.shape[0]
    s, v = scipy.linalg.eigh(b @ b.T)
    rhs = (t @ b.T) @ v                                # (F, K)
    lap_diag = np.full(nf, 2.0)
    lap_diag[[0, -1]] = 1.0
    if nf == 1:
        lap_diag[:] = 0.0
    u = np.empty_like(rhs)
    ab = np.zeros((3, nf))
    for j in range(s.size):
        ab[0, 1:] = -smoothness
        ab[1] = s[j] + smoothness * lap_diag
        ab[2, :-1] = -smoothness
        u[:, j] = scipy.linalg.solve_banded((1, 1), ab, rhs[:, j])
    return u @ v.T


# --------------------------------------------------------------------------------------------
# Choe and Ko's geometric correction


def _correct_basis(b0: np.ndarray, w: np.ndarray, t: np.ndarray, stiffness: float) -> np.ndarray:
    """The basis ``B`` minimising ``|W B - T|^2 + stiffness |B - B0|^2``, the change of least norm
    (a shape no frame uses keeps its given position)."""
    r = t - w @ b0
    if stiffness > 0:
        k = b0.shape[0]
        a = np.vstack([w, np.sqrt(stiffness) * np.eye(k)])
        r = np.vstack([r, np.zeros((k, r.shape[1]))])
    else:
        a = w
    return b0 + scipy.linalg.lstsq(a, r, lapack_driver="gelsd")[0]


# --------------------------------------------------------------------------------------------
# The distance weightings of 004_*


def distance_weights(targets: np.ndarray, basis: np.ndarray, *, method: str = "euclidean",
                     pca_variance: float = 0.95) -> np.ndarray:
    """The framework paper's distance weightings (``004_*`` section V "Redirection", eq. 5).

    For each frame, the distance ``d_k`` between the captured face and blendshape ``k`` is
    "normalized between the values zero and one, the value one being the closest": we take
    ``w_k = (max_j d_j - d_k) / (max_j d_j - min_j d_j)`` (all ones when every distance is
    equal), and the face is ``neutral + sum_k w_k B_k`` (eq. 5). The paper gives no further
    normalisation, so the weights are not a fit and do not sum to one; this is a baseline.

    Parameters
    ----------
    targets : (F, M, 3) or (F, 3M) ndarray
    basis : (K, M, 3) or (K, 3M) ndarray
    method : {"euclidean", "pca"}
        ``"euclidean"``: ``d_k = |t - b_k|`` over all markers (both are displacements from the
        same neutral, so this is the distance between the faces). ``"pca"``: the same distance
        measured in the subspace of the basis's leading principal components (centred on the
        basis mean), "reducing the dimensionality with the least loss of information": as many
        components as hold ``pca_variance`` of the basis's variance.
    pca_variance : float
        In (0, 1].

    Returns
    -------
    (F, K) ndarray
        In [0, 1]; 1 for the nearest shape and 0 for the farthest, per frame.
    """
    b = _as_frames(basis, "basis")
    t = _as_frames(targets, "targets", b.shape[1] // 3)
    if method not in {"euclidean", "pca"}:
        raise ValueError(f"`method` must be 'euclidean' or 'pca', got {method!r}")
    if not 0 < pca_variance <= 1:
        raise ValueError(f"`pca_variance` must be in (0, 1], got {pca_variance}")
    if method == "pca":
        mean = b.mean(axis=0)
        _, s, vt = np.linalg.svd(b - mean, full_matrices=False)
        share = np.cumsum(s**2) / max(float(np.sum(s**2)), np.finfo(float).tiny)
        p = int(np.searchsorted(share, pca_variance - 1e-12) + 1)
        b, t = (b - mean) @ vt[:p].T, (t - mean) @ vt[:p].T
    d = np.sqrt(np.maximum((t**2).sum(1)[:, None] - 2 * t @ b.T + (b**2).sum(1)[None, :], 0.0))
    lo, hi = d.min(axis=1, keepdims=True), d.max(axis=1, keepdims=True)
    span = hi - lo
    return np.where(span > 0, (hi - d) / np.where(span > 0, span, 1.0), 1.0)


# --------------------------------------------------------------------------------------------
# The entry point


def solve_weights(targets: np.ndarray, basis: np.ndarray, *, method: str = "nnls",
                  smoothness: float = 0.0, correction_iterations: int = 20,
                  correction_tol: float = 1e-6, correction_stiffness: float = 0.0,
                  pca_variance: float = 0.95) -> WeightSolve:
    """Per-frame blend weights combining the basis shapes' markers into each frame's markers.

    Parameters
    ----------
    targets : (F, M, 3) or (F, 3M) ndarray
        Head-stabilised marker displacements from the neutral face, frames in time order.
    basis : (K, M, 3) or (K, 3M) ndarray
        The basis shapes' marker displacements from the same neutral.
    method : str
        One of :data:`METHODS` (see the module docstring).

        - ``"lstsq"``: ``min |B^T w - t|`` (:func:`scipy.linalg.lstsq`, one factorisation).
        - ``"nnls"``: the same with ``w >= 0`` (Chuang and Bregler, ``003_*``).
        - ``"convex"``: ``w >= 0, sum w <= 1`` (Choe and Ko, ``003_*``: "augmented with a
          convexity constraint ... solved using quadratic programming"). The notes say all
          weights "sum up to one"; with displacements from the neutral (the neutral is the
          all-zero weight vector) that becomes "at most one", the implicit neutral weight taking
          the rest, as the issue asks. The QP is the NNLS answer when it sums to at most 1,
          else an active-set QP on the face ``sum w = 1``.
          Then the geometric correction: "solving the same system for the position of the
          corresponding points", i.e. with the weights ``W`` fixed, the basis markers ``B``
          minimising ``sum_f |W_f B - t_f|^2`` over the frames given (least-norm change, plus
          ``correction_stiffness |B - B0|^2`` when that is positive: our addition, 0 by default
          as the notes have none), then the weights again on the corrected basis, "iterated until
          convergence": until the total squared error drops by less than ``correction_tol`` of
          itself, at most ``correction_iterations`` rounds (0: the QP alone). Each step is an
          exact minimisation, so the error never increases. The corrected basis is returned in
          :attr:`WeightSolve.basis`; the weights are meant for the target's (uncorrected)
          blendshapes, which is the point of Choe and Ko's method.
        - ``"euclidean"``, ``"pca"``: :func:`distance_weights`.
    smoothness : float
        ``lambda >= 0``, a penalty ``lambda |w_f - w_{f-1}|^2`` on the weight change between
        frames, in the units of ``|B w - t|^2`` (mm^2 per unit weight^2). ``"lstsq"``: over the
        whole take at once (a banded system, exact). ``"nnls"``/``"convex"``: folded into each
        frame's problem around the previous frame's answer (causal, frame 0 around zero weights):
        ``G + lambda I`` and ``c + lambda w_{f-1}``. Not used by the distance weightings.
    correction_iterations, correction_tol, correction_stiffness : int, float, float
        Choe and Ko's geometric correction (``"convex"`` only).
    pca_variance : float
        For ``"pca"``.

    Returns
    -------
    WeightSolve

    Raises
    ------
    ValueError
        A shape that is not ``(N, M, 3)``/``(N, 3M)``, marker counts that differ, NaN or inf, an
        unknown method, a negative ``smoothness``, or (fitting methods) linearly dependent basis
        shapes.

    Examples
    --------
    >>> basis = np.eye(6).reshape(6, 2, 3)[:4]
    >>> solve_weights(basis[[1, 3]] * 0.5, basis, method="nnls").weights.round(3)
    array([[0. , 0.5, 0. , 0. ],
           [0. , 0. , 0. , 0.5]])
    """
    if method not in METHODS:
        raise ValueError(f"`method` must be one of {sorted(METHODS)}, got {method!r}")
    if not np.isfinite(smoothness) or smoothness < 0:
        raise ValueError(f"`smoothness` must be a finite number >= 0, got {smoothness}")
    if correction_iterations < 0 or correction_tol < 0 or correction_stiffness < 0:
        raise ValueError("`correction_iterations`, `correction_tol` and `correction_stiffness` "
                         "must be >= 0")
    b = _as_frames(basis, "basis")
    m = b.shape[1] // 3
    t = _as_frames(targets, "targets", m)
    shaped = b.reshape(b.shape[0], m, 3)
    if method in {"euclidean", "pca"}:
        w = distance_weights(t, b, method=method, pca_variance=pca_variance)
        return WeightSolve(w, shaped, method)
    check_rank(b)
    if method == "lstsq":
        return WeightSolve(_lstsq(b, t, smoothness), shaped, method)
    if method == "nnls":
        return WeightSolve(_solve_frames(b, t, simplex_cap=False, smoothness=smoothness), shaped,
                           method)
    w = _solve_frames(b, t, simplex_cap=True, smoothness=smoothness)
    err = float(np.sum((w @ b - t) ** 2))
    rounds, converged = 0, correction_iterations == 0
    current = b
    while rounds < correction_iterations:
        corrected = _correct_basis(b, w, t, correction_stiffness)
        try:
            check_rank(corrected)
        except ValueError:
            break   # the correction collapsed shapes together: keep the last independent basis
        w_new = _solve_frames(corrected, t, simplex_cap=True, smoothness=smoothness)
        err_new = float(np.sum((w_new @ corrected - t) ** 2))
        rounds += 1
        current, w = corrected, w_new
        if err - err_new <= correction_tol * max(err, np.finfo(float).tiny):
            converged = True
            err = err_new
            break
        err = err_new
    return WeightSolve(w, current.reshape(b.shape[0], m, 3), method, rounds, converged)


# --------------------------------------------------------------------------------------------
# Choosing the basis from the performance


def choose_basis(displacements: np.ndarray, k: int) -> BasisChoice:
    """Chuang and Bregler's basis: the performance frames with the smallest and largest
    projection on the leading principal components (``003_*``, "Chuang and Bregler [4]": "taking
    the source frame point vectors that result in the smallest and largest projection on the
    leading eigenvectors of the source performance principal component model").

    Parameters
    ----------
    displacements : (F, M, 3) or (F, 3M) ndarray
        Head-stabilised face-marker displacements from the neutral, one row per frame. Frames
        with any NaN are never chosen (and do not enter the PCA).
    k : int
        Shapes wanted: the min and max frames of PCs 1 .. ceil(k/2) (only the max of the last PC
        when k is odd). A frame already chosen by an earlier PC is replaced by the next most
        extreme frame on the current PC, so the k frames are distinct.

    Returns
    -------
    BasisChoice

    Raises
    ------
    ValueError
        A bad shape; ``k`` not in ``1 .. min(finite frames, 3M)``.
    """
    x = np.asarray(displacements, dtype=float)
    if x.ndim == 3 and x.shape[2] == 3:
        x = x.reshape(x.shape[0], 3 * x.shape[1])
    if x.ndim != 2 or x.shape[0] == 0 or x.shape[1] == 0 or x.shape[1] % 3:
        raise ValueError(f"`displacements` must be (F, M, 3) or (F, 3M), got shape "
                         f"{np.shape(displacements)}")
    finite = np.flatnonzero(np.isfinite(x).all(axis=1))
    if not 1 <= k <= min(finite.size, x.shape[1]):
        raise ValueError(f"`k` must be in 1..{min(finite.size, x.shape[1])} (frames without NaN: "
                         f"{finite.size}, 3M = {x.shape[1]}), got {k}")
    data = x[finite]
    mean = data.mean(axis=0)
    n_pc = (k + 1) // 2
    _, _, vt = np.linalg.svd(data - mean, full_matrices=False)
    comps = vt[:n_pc]
    proj = (data - mean) @ comps.T
    chosen: list[int] = []
    for p in range(n_pc):
        order = np.argsort(proj[:, p], kind="stable")
        for ends in ((order, order[::-1]) if len(chosen) + 1 < k else (order[::-1],)):
            pick = next(int(i) for i in ends if int(finite[i]) not in chosen)
            chosen.append(int(finite[pick]))
    return BasisChoice(np.array(chosen, dtype=int), comps, mean)
