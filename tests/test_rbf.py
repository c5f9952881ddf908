"""The multiquadric RBF map against scipy.interpolate.RBFInterpolator and known answers."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.interpolate import RBFInterpolator
from scipy.spatial.distance import pdist

from pipeline.characters.rbf import IllConditionedWarning, apply_rbf, default_epsilon, fit_rbf


def _markers(n: int = 13, seed: int = 0) -> np.ndarray:
    """A mouth-sized cloud of markers in mm (spread ~ 30 mm, head-frame magnitudes ~ 100 mm)."""
    rng = np.random.default_rng(seed)
    return rng.normal(scale=15.0, size=(n, 3)) + np.array([0.0, -60.0, 90.0])


def _targets(source: np.ndarray, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # A non-linear character shape: scaled, bent, shifted.
    s = source / 100.0
    return np.c_[1.7 * s[:, 0], s[:, 1] + 0.3 * s[:, 0] ** 2, 0.5 * s[:, 2]] + rng.normal(
        scale=0.01, size=source.shape
    )


@pytest.mark.parametrize("polynomial", [False, True])
def test_equals_scipy_rbfinterpolator(polynomial: bool) -> None:
    source = _markers()
    target = _targets(source)
    eps = default_epsilon(source)
    ours = fit_rbf(source, target, epsilon=eps, polynomial=polynomial)
    ref = RBFInterpolator(
        source, target, kernel="multiquadric", epsilon=eps, degree=1 if polynomial else -1
    )
    rng = np.random.default_rng(5)
    query = source[None] + rng.normal(scale=4.0, size=(40, *source.shape))  # 40 "frames"
    got = apply_rbf(ours, query)
    want = ref(query.reshape(-1, 3)).reshape(query.shape)
    assert got.shape == query.shape
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    # scipy's multiquadric is -sqrt(1 + (eps r)^2): same interpolant, opposite weights.
    np.testing.assert_allclose(ours.weights, -ref._coeffs[: len(source)], rtol=1e-6, atol=1e-9)


def test_interpolates_centres_and_reports_condition() -> None:
    source = _markers()
    target = _targets(source)
    m = fit_rbf(source, target)
    np.testing.assert_allclose(apply_rbf(m, source), target, atol=1e-10)
    assert np.isfinite(m.condition_number) and m.condition_number > 1.0
    assert m.ill_conditioned is False
    assert m.settings()["kernel"] == "multiquadric"


def test_polynomial_reproduces_affine_maps() -> None:
    source = _markers()
    a = np.array([[1.2, 0.1, 0.0], [-0.2, 0.9, 0.3], [0.05, 0.0, 1.1]])
    b = np.array([3.0, -1.0, 0.5])
    m = fit_rbf(source, source @ a.T + b, polynomial=True)
    query = _markers(50, seed=9)
    np.testing.assert_allclose(apply_rbf(m, query), query @ a.T + b, atol=1e-9)
    np.testing.assert_allclose(m.weights, 0.0, atol=1e-9)


def test_multiquadric_c_is_scaled_multiquadric() -> None:
    source = _markers()
    target = _targets(source)
    c = float(pdist(source).min())
    mc = fit_rbf(source, target, kernel="multiquadric_c")
    m = fit_rbf(source, target, kernel="multiquadric", epsilon=1.0 / c)
    assert mc.epsilon == pytest.approx(1.0 / c)
    query = _markers(30, seed=3)
    np.testing.assert_allclose(apply_rbf(mc, query), apply_rbf(m, query), atol=1e-9)
    np.testing.assert_allclose(mc.weights * c, m.weights, rtol=1e-9, atol=1e-12)


def test_default_epsilon_is_scale_invariant() -> None:
    source = _markers()
    target = _targets(source)
    query = _markers(20, seed=4)
    m1 = fit_rbf(source, target)
    m2 = fit_rbf(source * 1000.0, target)  # mm -> um
    np.testing.assert_allclose(apply_rbf(m2, query * 1000.0), apply_rbf(m1, query), atol=1e-9)


def test_vector_result_equals_per_component() -> None:
    source = _markers()
    target = _targets(source)
    m = fit_rbf(source, target)
    query = _markers(7, seed=8)
    for axis in range(3):
        t = np.zeros_like(target)
        t[:, axis] = target[:, axis]
        np.testing.assert_allclose(
            apply_rbf(fit_rbf(source, t), query)[:, axis], apply_rbf(m, query)[:, axis], atol=1e-9
        )


def test_ill_conditioned_warns_with_condition_number() -> None:
    source = _markers()
    with pytest.warns(IllConditionedWarning, match="condition number"):
        m = fit_rbf(source, _targets(source), epsilon=1e-5)  # nearly flat kernel
    assert m.ill_conditioned
    assert m.condition_number > 1e12


def test_well_conditioned_does_not_warn() -> None:
    source = _markers()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fit_rbf(source, _targets(source))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"kernel": "gaussian"}, "kernel"),
        ({"epsilon": -1.0}, "epsilon"),
    ],
)
def test_bad_options(kwargs: dict, match: str) -> None:
    source = _markers()
    with pytest.raises(ValueError, match=match):
        fit_rbf(source, source, **kwargs)


def test_bad_shapes_and_duplicates() -> None:
    source = _markers()
    with pytest.raises(ValueError, match="target"):
        fit_rbf(source, source[:5])
    with pytest.raises(ValueError, match="source"):
        fit_rbf(source[:, :2], source[:, :2])
    with pytest.raises(ValueError, match="coincident"):
        fit_rbf(np.vstack([source, source[:1]]), np.vstack([source, source[:1]]))
    with pytest.raises(ValueError, match="points"):
        apply_rbf(fit_rbf(source, source), np.zeros((4, 2)))
