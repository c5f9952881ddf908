"""Blend-weight solvers (pipeline/characters/blendshapes.py) on known answers and oracles:
frames built from known weights are recovered, NNLS matches scipy.optimize.nnls, the convex QP
matches SLSQP, smoothing reduces weight change, the generated basis reproduces its frames."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize, nnls

from pipeline.characters.blendshapes import METHODS, choose_basis, distance_weights, solve_weights

K, M = 12, 33


def _basis(seed: int = 0, k: int = K, m: int = M) -> np.ndarray:
    return np.random.default_rng(seed).normal(scale=5.0, size=(k, m, 3))


def _sparse_weights(rng: np.random.Generator, frames: int, k: int = K, total: float = 0.9) -> np.ndarray:
    w = rng.random((frames, k)) * (rng.random((frames, k)) < 0.4)
    w[:, 0] += 0.05   # no all-zero row
    return total * w / w.sum(axis=1, keepdims=True)


def _objective(w: np.ndarray, basis: np.ndarray, targets: np.ndarray) -> np.ndarray:
    b = basis.reshape(basis.shape[0], -1)
    return ((w @ b - targets.reshape(targets.shape[0], -1)) ** 2).sum(axis=1)


@pytest.mark.parametrize("method", ["lstsq", "nnls", "convex"])
def test_exact_methods_recover_known_weights(method: str) -> None:
    basis = _basis()
    w_true = _sparse_weights(np.random.default_rng(1), 30)          # sums 0.9 <= 1
    targets = np.einsum("fk,kmc->fmc", w_true, basis)
    got = solve_weights(targets, basis, method=method)
    np.testing.assert_allclose(got.weights, w_true, atol=1e-9)
    np.testing.assert_allclose(got.reconstruct(), targets, atol=1e-8)
    if method == "convex":
        np.testing.assert_allclose(got.basis, basis, atol=1e-8)   # nothing to correct


def test_flat_layout_is_the_same_problem() -> None:
    basis = _basis()
    targets = np.einsum("fk,kmc->fmc", _sparse_weights(np.random.default_rng(2), 5), basis)
    a = solve_weights(targets, basis, method="nnls").weights
    b = solve_weights(targets.reshape(5, -1), basis.reshape(K, -1), method="nnls").weights
    np.testing.assert_array_equal(a, b)


def _noisy_problem(seed: int, frames: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """A take that drifts slowly (so warm starts matter) with noise no weights can fit."""
    rng = np.random.default_rng(seed)
    basis = _basis(seed)
    walk = np.cumsum(rng.normal(scale=0.15, size=(frames, K)), axis=0)
    targets = np.einsum("fk,kmc->fmc", walk, basis) + rng.normal(scale=3.0, size=(frames, M, 3))
    return basis, targets


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_nnls_matches_scipy_and_is_never_negative(seed: int) -> None:
    basis, targets = _noisy_problem(seed)
    got = solve_weights(targets, basis, method="nnls").weights
    assert got.min() >= 0.0
    b = basis.reshape(K, -1).T
    ref = np.array([nnls(b, t)[0] for t in targets.reshape(len(targets), -1)])
    ours, theirs = _objective(got, basis, targets), _objective(ref, basis, targets)
    np.testing.assert_allclose(ours, theirs, rtol=1e-8)
    assert (got == 0).any()   # the bounds were active: a real test of the active set


@pytest.mark.parametrize("seed", [6, 7])
def test_convex_matches_slsqp(seed: int) -> None:
    basis, targets = _noisy_problem(seed, frames=12)
    got = solve_weights(targets, basis, method="convex", correction_iterations=0).weights
    assert got.min() >= 0.0
    assert (got.sum(axis=1) <= 1.0 + 1e-12).all()
    b = basis.reshape(K, -1)
    on_face = 0
    for w, t in zip(got, targets.reshape(len(targets), -1), strict=True):
        scale = float(t @ t)   # SLSQP's ftol is absolute: give it an objective of order 1
        res = minimize(lambda x, t=t, s=scale: float(((x @ b - t) ** 2).sum()) / s,
                       np.full(K, 1.0 / K),
                       jac=lambda x, t=t, s=scale: 2.0 * b @ (x @ b - t) / s, method="SLSQP",
                       bounds=[(0.0, None)] * K,
                       constraints=[{"type": "ineq", "fun": lambda x: 1.0 - x.sum(),
                                     "jac": lambda x: -np.ones_like(x)}],
                       options={"ftol": 1e-15, "maxiter": 1000})
        # status 8 ("positive directional derivative") is SLSQP at its precision limit
        assert res.success or res.status == 8, res.message
        assert res.x.min() >= -1e-9 and res.x.sum() <= 1 + 1e-6
        ours = float(((w @ b - t) ** 2).sum()) / scale
        assert ours <= res.fun + 1e-9                     # never worse than the oracle
        assert ours == pytest.approx(res.fun, rel=1e-6)
        on_face += abs(w.sum() - 1.0) < 1e-9
    assert on_face > 0   # the sum constraint was active somewhere


def test_convex_below_the_face_is_nnls() -> None:
    basis, targets = _noisy_problem(8, frames=20)
    small = targets * 0.02       # weights far below a sum of 1
    a = solve_weights(small, basis, method="convex", correction_iterations=0).weights
    b = solve_weights(small, basis, method="nnls").weights
    assert a.sum(axis=1).max() < 1.0
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_geometric_correction_reduces_error_and_keeps_constraints() -> None:
    basis, targets = _noisy_problem(9, frames=80)
    targets = targets * 0.2
    plain = solve_weights(targets, basis, method="convex", correction_iterations=0)
    corrected = solve_weights(targets, basis, method="convex", correction_iterations=30,
                              correction_tol=1e-9)
    assert corrected.corrections > 0
    e0 = _objective(plain.weights, plain.basis, targets).sum()
    e1 = _objective(corrected.weights, corrected.basis, targets).sum()
    assert e1 < 0.9 * e0
    assert corrected.weights.min() >= 0.0
    assert (corrected.weights.sum(axis=1) <= 1.0 + 1e-12).all()
    assert not np.allclose(corrected.basis, basis)


@pytest.mark.parametrize("method", ["lstsq", "nnls", "convex"])
def test_smoothness_reduces_weight_change_and_zero_is_per_frame(method: str) -> None:
    basis, targets = _noisy_problem(10, frames=50)
    targets = targets * 0.1
    kw = {"correction_iterations": 0} if method == "convex" else {}
    per_frame = solve_weights(targets, basis, method=method, smoothness=0.0, **kw).weights
    one_by_one = np.vstack([solve_weights(t[None], basis, method=method, **kw).weights
                            for t in targets])
    np.testing.assert_allclose(per_frame, one_by_one, atol=1e-9)
    smooth = solve_weights(targets, basis, method=method, smoothness=2e4, **kw).weights
    change = lambda w: float(np.abs(np.diff(w, axis=0)).sum())  # noqa: E731
    assert change(smooth) < 0.7 * change(per_frame)
    if method != "lstsq":
        assert smooth.min() >= 0.0


def test_smooth_lstsq_solves_its_normal_equations() -> None:
    basis, targets = _noisy_problem(11, frames=7)
    lam = 37.0
    w = solve_weights(targets, basis, method="lstsq", smoothness=lam).weights
    b = basis.reshape(K, -1)
    t = targets.reshape(7, -1)
    grad = 2 * (w @ b - t) @ b.T                                   # data term
    dw = np.diff(w, axis=0)
    grad[1:] += 2 * lam * dw
    grad[:-1] -= 2 * lam * dw
    assert np.abs(grad).max() < 1e-8 * np.abs(2 * t @ b.T).max()


def test_generated_basis_reproduces_its_frames() -> None:
    rng = np.random.default_rng(12)
    # a "performance": 400 frames of 6 latent expressions plus small noise
    latent = np.abs(np.cumsum(rng.normal(size=(400, 6)), axis=0))
    modes = rng.normal(scale=2.0, size=(6, M * 3))
    perf = (latent @ modes + rng.normal(scale=0.1, size=(400, M * 3))).reshape(400, M, 3)
    perf[17, 4] = np.nan                                          # never chosen
    choice = choose_basis(perf, 9)
    assert choice.frames.size == 9 == np.unique(choice.frames).size
    assert 17 not in choice.frames
    assert choice.components.shape == (5, M * 3)
    np.testing.assert_allclose(choice.components @ choice.components.T, np.eye(5), atol=1e-10)
    # the chosen frames are the extremes of the PC projections
    finite = np.isfinite(perf).all(axis=(1, 2))
    proj = (perf.reshape(400, -1)[finite] - choice.mean) @ choice.components[0]
    idx = np.flatnonzero(finite)
    assert choice.frames[0] == idx[proj.argmin()] and choice.frames[1] == idx[proj.argmax()]
    basis = perf[choice.frames]
    for method in ("lstsq", "nnls", "convex"):
        # convex too: weight 1 on the shape itself lies on the face sum = 1
        got = solve_weights(basis, basis, method=method, correction_iterations=0).weights
        np.testing.assert_allclose(got, np.eye(9), atol=1e-9)


def test_distance_weights_are_the_papers_normalisation() -> None:
    basis = _basis(13, k=4)
    target = basis[2] + 0.01
    for method in ("euclidean", "pca"):
        w = distance_weights(target[None], basis, method=method, pca_variance=1.0)[0]
        assert w.min() == 0.0 and w.max() == 1.0 and w.argmax() == 2
        assert ((w >= 0) & (w <= 1)).all()
    d = np.linalg.norm((basis - target).reshape(4, -1), axis=1)
    np.testing.assert_allclose(distance_weights(target[None], basis)[0],
                               (d.max() - d) / (d.max() - d.min()), atol=1e-12)
    # with every component kept, PCA distances are the Euclidean ones less the part of the
    # target off the basis's span (the same for every shape): the same order
    many = basis[:, None] * np.linspace(0.2, 1.4, 7)[:, None, None] + 0.3
    for t in many.reshape(-1, M, 3):
        pca = distance_weights(t[None], basis, method="pca", pca_variance=1.0)[0]
        euc = distance_weights(t[None], basis)[0]
        np.testing.assert_array_equal(np.argsort(pca), np.argsort(euc))
    assert solve_weights(target[None], basis, method="pca").weights.shape == (1, 4)


@pytest.mark.parametrize(("targets", "basis", "kw", "message"), [
    (np.zeros((3, M, 2)), np.zeros((K, M, 3)), {}, "`targets` must be"),
    (np.zeros((3, M, 3)), np.zeros((K, 32)), {}, "`basis` must be"),
    (np.zeros((3, M - 1, 3)), _basis(), {}, "has 32 markers, the basis has 33"),
    (np.full((3, M, 3), np.nan), _basis(), {}, "NaN or inf in 3 rows"),
    (np.zeros((0, M, 3)), _basis(), {}, "N, M > 0"),
    (np.zeros((3, M, 3)), np.vstack([_basis(), _basis()[:1]]), {}, "rank-deficient"),
    (np.zeros((3, M, 3)), _basis(), {"method": "qp"}, "`method` must be one of"),
    (np.zeros((3, M, 3)), _basis(), {"smoothness": -1.0}, "`smoothness` must be"),
    (np.zeros((3, M, 3)), _basis(), {"smoothness": np.nan}, "`smoothness` must be"),
])
def test_bad_inputs_are_refused(targets: np.ndarray, basis: np.ndarray, kw: dict,
                                message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        solve_weights(targets, basis, **kw)


def test_bad_basis_request_is_refused() -> None:
    with pytest.raises(ValueError, match="`k` must be in"):
        choose_basis(np.zeros((5, M, 3)), 6)
    with pytest.raises(ValueError, match="`displacements` must be"):
        choose_basis(np.zeros((5, 4)), 2)


def test_methods_are_all_exercised() -> None:
    basis = _basis()
    targets = np.einsum("fk,kmc->fmc", _sparse_weights(np.random.default_rng(14), 3), basis)
    for method in sorted(METHODS):
        w = solve_weights(targets, basis, method=method).weights
        assert w.shape == (3, K) and np.isfinite(w).all()


@pytest.mark.parametrize("smoothness", [0.0, 300.0])
@pytest.mark.parametrize("simplex", [False, True])
def test_reference_fallback_agrees_with_the_active_set(simplex: bool, smoothness: float) -> None:
    """The per-frame fallback (used when the active set does not finish) solves the same QP."""
    from pipeline.characters.blendshapes import _fallback

    basis, targets = _noisy_problem(15, frames=2)
    targets = targets * (3.0 if simplex else 1.0)
    b, t = basis.reshape(K, -1), targets.reshape(2, -1)
    method = "convex" if simplex else "nnls"
    kw = {"correction_iterations": 0} if simplex else {}
    got = solve_weights(targets, basis, method=method, smoothness=smoothness, **kw).weights
    if simplex:
        assert got[1].sum() == pytest.approx(1.0)   # the fallback's case: on the face
    ref = _fallback(b, t[1], got[0], smoothness, simplex)
    obj = lambda w: float(((w @ b - t[1]) ** 2).sum() + smoothness * ((w - got[0]) ** 2).sum())  # noqa: E731
    assert obj(ref) == pytest.approx(obj(got[1]), rel=1e-6)
