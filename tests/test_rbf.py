"""The multiquadric RBF map against scipy.interpolate.RBFInterpolator and known answers."""

from __future__ import annotations

import re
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
    if polynomial:
        # The polynomial's frame (centre, half range) and its coefficients [1, x, y, z] are
        # scipy's too (the interpolant alone does not see an affine change of that frame).
        assert ref.powers.tolist() == [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
        np.testing.assert_allclose(ours.poly_shift, ref._shift, rtol=1e-12)
        np.testing.assert_allclose(ours.poly_scale, ref._scale, rtol=1e-12)
        np.testing.assert_allclose(ours.poly_coeffs, ref._coeffs[len(source):], rtol=1e-6, atol=1e-9)
    else:
        assert ours.poly_coeffs.shape == (0, 3)     # as documented: no polynomial, no rows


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


def test_multiquadric_c_with_c_equal_two() -> None:
    # epsilon = 1 / c = 0.5: phi = sqrt(r^2 + 4) = 2 sqrt(1 + (r / 2)^2), so the weights are half
    # the multiquadric's with epsilon 0.5 (and the interpolant the same).
    source = _markers()
    target = _targets(source)
    mc = fit_rbf(source, target, kernel="multiquadric_c", epsilon=0.5)
    m = fit_rbf(source, target, kernel="multiquadric", epsilon=0.5)
    assert mc.kernel_scale == 2.0
    np.testing.assert_allclose(mc.weights * 2.0, m.weights, rtol=1e-9, atol=1e-12)
    query = _markers(10, seed=3)
    np.testing.assert_allclose(apply_rbf(mc, query), apply_rbf(m, query), atol=1e-9)


def test_smallest_point_sets() -> None:
    """Two points without the polynomial, four (a tetrahedron) with it: the least each needs."""
    two = np.array([[0.0, 0.0, 0.0], [3.0, 4.0, 0.0]])
    y2 = np.array([[1.0, 2.0, 3.0], [-1.0, 0.5, 2.0]])
    m2 = fit_rbf(two, y2, polynomial=False)
    query = np.array([[1.0, 1.0, 1.0], [2.0, -1.0, 0.5]])
    ref2 = RBFInterpolator(two, y2, kernel="multiquadric", epsilon=m2.epsilon, degree=-1)
    np.testing.assert_allclose(apply_rbf(m2, query), ref2(query), rtol=0, atol=1e-12)
    tet = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    y4 = tet @ np.array([[2.0, 0.0, 0.0], [0.1, 1.0, 0.0], [0.0, 0.3, 0.5]]) + [1.0, -2.0, 0.5]
    m4 = fit_rbf(tet, y4)
    ref4 = RBFInterpolator(tet, y4, kernel="multiquadric", epsilon=m4.epsilon, degree=1)
    np.testing.assert_allclose(apply_rbf(m4, query), ref4(query), rtol=0, atol=1e-12)


def test_inputs_of_any_real_dtype_are_computed_in_float64() -> None:
    source = _markers()
    target = _targets(source)
    query = _markers(9, seed=6)
    want = apply_rbf(fit_rbf(source.astype(np.float32).astype(np.float64), target), query)
    m = fit_rbf(source.astype(np.float32), target)
    assert m.centers.dtype == np.float64 and m.poly_shift.dtype == np.float64
    np.testing.assert_allclose(apply_rbf(m, query), want, rtol=0, atol=1e-12)
    for q in (query.astype(np.float32), np.rint(query).astype(np.int64)):
        got = apply_rbf(m, q)
        assert got.dtype == np.float64
        np.testing.assert_allclose(got, apply_rbf(m, q.astype(np.float64)), rtol=0, atol=1e-12)


def test_apply_many_points_in_several_blocks() -> None:
    # 33 000 points: more than two of apply_rbf's blocks of 16 384, every one checked against scipy.
    source = _markers()
    target = _targets(source)
    m = fit_rbf(source, target)
    query = _markers(33_000, seed=12)
    ref = RBFInterpolator(source, target, kernel="multiquadric", epsilon=m.epsilon, degree=1)
    np.testing.assert_allclose(apply_rbf(m, query.reshape(6, 5500, 3)).reshape(-1, 3), ref(query),
                               rtol=0, atol=1e-9)


def test_planar_source_with_polynomial_is_solved_by_least_squares() -> None:
    """Markers all in one plane z = 90 with the linear term: the z column of the polynomial block
    is 0, the system singular (condition number inf), flagged and solved in the least-squares
    sense. The fit still interpolates, z gets no coefficient, and in the plane the map is scipy's
    2-D interpolant of the same data (the distances are the same)."""
    source = _markers()
    source[:, 2] = 90.0
    target = _targets(source)
    with pytest.warns(IllConditionedWarning, match=r"condition number inf > 1e\+12"):
        m = fit_rbf(source, target)
    assert m.ill_conditioned is True and m.settings()["ill_conditioned"] is True
    assert m.condition_number == np.inf
    np.testing.assert_allclose(apply_rbf(m, source), target, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(m.poly_coeffs[3], 0.0)
    # the flat axis is scaled by 1, as scipy does (scipy fits these points with degree 0)
    ref0 = RBFInterpolator(source, target, kernel="multiquadric", epsilon=m.epsilon, degree=0)
    np.testing.assert_array_equal(m.poly_scale, ref0._scale)
    np.testing.assert_array_equal(m.poly_shift, ref0._shift)
    query = source + np.random.default_rng(2).normal(scale=3.0, size=source.shape)
    query[:, 2] = 90.0
    ref = RBFInterpolator(source[:, :2], target, kernel="multiquadric", epsilon=m.epsilon, degree=1)
    np.testing.assert_allclose(apply_rbf(m, query), ref(query[:, :2]), rtol=0, atol=1e-9)


def test_default_epsilon_is_scale_invariant() -> None:
    source = _markers()
    target = _targets(source)
    query = _markers(20, seed=4)
    m1 = fit_rbf(source, target)
    m2 = fit_rbf(source * 1000.0, target)  # mm -> um
    np.testing.assert_allclose(apply_rbf(m2, query * 1000.0), apply_rbf(m1, query), atol=1e-9)
    m3 = fit_rbf(source / 1000.0, target)  # mm -> m: every distance below 1
    np.testing.assert_allclose(apply_rbf(m3, query / 1000.0), apply_rbf(m1, query), atol=1e-9)
    assert m1.epsilon == pytest.approx(default_epsilon(source), rel=1e-15)
    assert m3.epsilon == pytest.approx(1000.0 * m1.epsilon, rel=1e-12)


def test_default_epsilon_known_answer() -> None:
    # On a line at 0, 0.1, 0.3 m the nearest neighbours are 0.1, 0.1, 0.2 away: mean 2/15, eps 7.5.
    line = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.3, 0.0, 0.0]])
    assert default_epsilon(line) == pytest.approx(7.5, rel=1e-12)
    assert default_epsilon(line + np.array([5.0, -2.0, 1.0])) == pytest.approx(7.5, rel=1e-12)
    # the default of fit_rbf for "multiquadric" (not the smallest distance, c, as for "multiquadric_c")
    assert fit_rbf(line, line, polynomial=False).epsilon == pytest.approx(7.5, rel=1e-12)
    assert fit_rbf(line, line, polynomial=False, kernel="multiquadric_c").epsilon == pytest.approx(10.0)


def test_defaults_fit_the_polynomial() -> None:
    source = _markers()
    a = np.array([[1.2, 0.1, 0.0], [-0.2, 0.9, 0.3], [0.05, 0.0, 1.1]])
    m = fit_rbf(source, source @ a.T)                        # no options: the linear term is on
    assert m.polynomial and m.settings()["polynomial"] is True
    query = _markers(20, seed=9)
    np.testing.assert_allclose(apply_rbf(m, query), query @ a.T, atol=1e-9)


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


def test_ill_conditioned_warning_text_points_at_the_caller() -> None:
    source = _markers()
    with pytest.warns(IllConditionedWarning) as record:
        m = fit_rbf(source, _targets(source), epsilon=1e-5)
    assert len(record) == 1
    assert str(record[0].message) == (
        f"RBF system is ill-conditioned (condition number {m.condition_number:.3g} > 1e+12, "
        f"kernel=multiquadric, epsilon=1e-05, N=13): the weights are unreliable; try a larger "
        "epsilon or fewer, better spread points"
    )
    # stacklevel: the warning names the line that called fit_rbf (unless fit_rbf is wrapped, as
    # mutmut's trampoline does: then the caller's frame is the wrapper's)
    if not hasattr(fit_rbf, "__wrapped__"):
        assert record[0].filename == __file__


def test_max_condition_is_exceeded_strictly() -> None:
    source = _markers()
    target = _targets(source)
    cond = fit_rbf(source, target).condition_number
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert fit_rbf(source, target, max_condition=cond).ill_conditioned is False
    with pytest.warns(IllConditionedWarning):
        assert fit_rbf(source, target, max_condition=float(np.nextafter(cond, 0.0))).ill_conditioned is True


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


def _nan_at(a: np.ndarray, value: float = np.nan) -> np.ndarray:
    a = a.copy()
    a[3, 1] = value
    return a


_SOURCE = _markers()


@pytest.mark.parametrize(("call", "message"), [
    (lambda: default_epsilon(np.zeros((5, 2))), "`source` must have shape (N, 3) with N >= 2, got (5, 2)"),
    (lambda: fit_rbf(_SOURCE[:, :2], _SOURCE[:, :2]), "`source` must have shape (N, 3) with N >= 2, got (13, 2)"),
    (lambda: fit_rbf(_SOURCE[:1], _SOURCE[:1], polynomial=False),
     "`source` must have shape (N, 3) with N >= 2, got (1, 3)"),
    (lambda: fit_rbf(_nan_at(_SOURCE), _SOURCE), "`source` contains NaN or inf"),
    (lambda: fit_rbf(_SOURCE, _nan_at(_SOURCE, np.inf)), "`target` contains NaN or inf"),
    (lambda: fit_rbf(_SOURCE[:3], _SOURCE[:3]), "`source` needs at least 4 points with polynomial=True, got 3"),
    (lambda: fit_rbf(np.vstack([_SOURCE, _SOURCE[4:5]]), np.vstack([_SOURCE, _SOURCE[4:5]])),
     "`source` has coincident points: the interpolation is not defined"),
    (lambda: fit_rbf(_SOURCE, _SOURCE, epsilon=0.0), "`epsilon` must be a positive finite number, got 0.0"),
    (lambda: default_epsilon(np.zeros((2, 3))),
     "`source` has coincident points: nearest-neighbour distance is 0"),
], ids=["eps-shape", "shape", "one-point", "nan-source", "inf-target", "three-points", "coincident",
        "eps-zero", "eps-coincident"])
def test_refusals_name_the_argument_and_the_cause(call, message: str) -> None:
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        call()
