"""Gap filling on real markers, with gaps cut where the truth is known.

Three real takes of ``shared/data/c3d``: Vicon (whole body, 100 Hz), Qualisys (whole body walking,
200 Hz) and the OptiTrack ARENA facial take (a person singing, 100 Hz, head markers ``root-1..4``).
The markers a take never loses are the truth; gaps of known lengths are cut into several of them
at once at seeded positions, the take goes through :func:`pipeline.mocap.cleaning.clean_take` at
its default parameters (the real fillers: PCA from donors with its 0.999 variance threshold, the
marker's own spline, in the head frame where there are head markers), and the filled samples are
compared with what was cut out. The baseline is the marker's own cubic spline through every sample
left (:func:`pipeline.mocap.gapfill.spline_fill` at any length), in actor space.

The bounds are the figures measured at the defaults (listed beside each) with about 25 % headroom,
below what a PCA keeping 90 % of the donor variance gives (also listed): on the long gaps of the
whole-body takes the donors' minor components carry the limbs' own motion, and on the face the lips'.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from pipeline.artifacts import RawTake
from pipeline.formats.c3d import read_c3d
from pipeline.mocap import gapfill
from pipeline.mocap.cleaning import CleanParams, clean_take
from pipeline.mocap.status import Status

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "c3d"
ARENA = "arena-facial-sing-first-half.c3d"
FILLED = (Status.FILLED_SPLINE, Status.FILLED_PCA, Status.FILLED_RIGID)

pytestmark = pytest.mark.skipif(not (DATA / ARENA).is_file(), reason=f"real C3D files not found at {DATA}")


@dataclass(frozen=True)
class Case:
    """One real take: its head markers, the gaps to cut and the bounds (RMSE, mm, 3-D)."""

    head: tuple[str, ...]
    long_s: float               # the long gaps' length
    n_long: int
    n_short: int                # short gaps are 0.1 s
    short_mm: float             # bound on the short gaps' RMSE
    long_mm: float              # bound on the long gaps' RMSE
    long_vs_spline: float       # bound on the long gaps' RMSE over the spline baseline's
    seed: int


# measured at the defaults on these seeds, RMSE mm: stage (spline baseline; stage at PCA variance 0.9)
CASES = {
    # whole body: the spline fills the short gaps (no head markers), PCA the long ones
    # short 0.35 (0.35; 0.35), long 39.4 (52.4; 66.9)
    "Vicon.c3d": Case(head=(), long_s=1.0, n_long=3, n_short=3, short_mm=0.45, long_mm=48.0,
                      long_vs_spline=0.9, seed=1),
    # walking at 200 Hz: over 1 s the spline overshoots by decimetres, the donors hold
    # short 0.98 (0.98; 0.98), long 46.1 (291.5; 246.9)
    "Qualisys.c3d": Case(head=(), long_s=1.0, n_long=1, n_short=2, short_mm=1.25, long_mm=58.0,
                         long_vs_spline=0.2, seed=0),
    # the face in the head frame: PCA fills every gap
    # short 0.18 (0.46; 0.83), long 0.56 (15.6; 2.03)
    ARENA: Case(head=("root-1", "root-2", "root-3", "root-4"), long_s=1.0, n_long=4, n_short=4,
                short_mm=0.25, long_mm=0.75, long_vs_spline=0.05, seed=0),
}


@dataclass(frozen=True)
class Cut:
    """Gaps cut into a gap-free take: the mask and the events ``(start, length, columns)``."""

    mask: np.ndarray            # (F, M) bool
    short: tuple[tuple[int, int, tuple[int, ...]], ...]
    long: tuple[tuple[int, int, tuple[int, ...]], ...]


def cut_gaps(n_frames: int, columns: list[int], n_markers: int, lengths: list[tuple[int, int]],
             rng: np.random.Generator, *, per_event: int = 3, margin: int = 10,
             spacing: int = 20) -> list[tuple[int, int, tuple[int, ...]]]:
    """Events of ``(length, count)`` in ``per_event`` markers at once, apart in time and from the edges.

    Returns ``(start, length, columns)`` per event, longest first; refuses a plan that does not fit.
    """
    events: list[tuple[int, int, tuple[int, ...]]] = []
    for length, count in sorted(lengths, reverse=True):
        placed = 0
        for _ in range(2000):
            if placed == count:
                break
            s = int(rng.integers(margin, n_frames - margin - length))
            if any(s < t + n + spacing and t < s + length + spacing for t, n, _ in events):
                continue
            cols = tuple(sorted(int(c) for c in rng.choice(columns, size=per_event, replace=False)))
            events.append((s, length, cols))
            placed += 1
        if placed < count:
            raise ValueError(f"{count} gaps of {length} frames do not fit in {n_frames} frames")
    assert all(c < n_markers for _, _, cols in events for c in cols)
    return events


def _mask(shape: tuple[int, ...], events) -> np.ndarray:
    mask = np.zeros(shape[:2], dtype=bool)
    for s, length, cols in events:
        mask[s : s + length, list(cols)] = True
    return mask


@functools.cache
def truth(name: str) -> tuple[np.ndarray, tuple[str, ...], float]:
    """The markers the take never loses, their labels, the rate."""
    data = read_c3d(DATA / name)
    keep = data.valid.all(axis=0)
    return data.markers[:, keep], tuple(np.asarray(data.labels)[keep]), float(data.rate)


@functools.cache
def cut(name: str) -> Cut:
    case = CASES[name]
    markers, labels, rate = truth(name)
    head = [labels.index(h) for h in case.head]
    columns = [m for m in range(len(labels)) if m not in head]
    long_len, short_len = round(case.long_s * rate), round(0.1 * rate)
    events = cut_gaps(markers.shape[0], columns, len(labels),
                      [(long_len, case.n_long), (short_len, case.n_short)], np.random.default_rng(case.seed))
    return Cut(mask=_mask(markers.shape, events),
               short=tuple(e for e in events if e[1] == short_len),
               long=tuple(e for e in events if e[1] == long_len))


def holed(name: str) -> np.ndarray:
    """The take with the gaps cut (NaN)."""
    return np.where(cut(name).mask[..., None], np.nan, truth(name)[0])


@functools.cache
def cleaned(name: str, **params: float) -> tuple[np.ndarray, np.ndarray]:
    """``clean_take`` of the holed take: (markers, status)."""
    _, labels, rate = truth(name)
    x, mask = holed(name), cut(name).mask
    raw = RawTake(markers=x, valid=~mask, analogs=np.zeros((0, 0)), audio=np.zeros(0, np.float32),
                  labels=labels, rate=rate, frames=x.shape[0])
    result = clean_take(raw, CleanParams.from_mapping(params), head_labels=CASES[name].head)
    return result.markers, result.status


@functools.cache
def spline(name: str) -> np.ndarray:
    x = holed(name)
    out, _ = gapfill.spline_fill(x, x.shape[0])
    return out


def rmse(filled: np.ndarray, name: str, events) -> float:
    """3-D RMSE (mm) over the cut samples of ``events``."""
    mask = _mask(filled.shape, events)
    return float(np.sqrt(np.mean(np.sum((filled - truth(name)[0])[mask] ** 2, axis=-1))))


# ------------------------------------------------------------------------------------------------


def test_the_cuts_are_several_markers_at_once_and_long_and_short():
    for name, case in CASES.items():
        c, (markers, labels, _) = cut(name), truth(name)
        assert np.isfinite(markers).all() and markers.shape[1] >= 30, name
        assert len(c.long) == case.n_long and len(c.short) == case.n_short, name
        assert all(len(cols) == 3 for _, _, cols in c.long + c.short)
        assert not c.mask[:, [labels.index(h) for h in case.head]].any()
        assert not c.mask[:10].any() and not c.mask[-10:].any()


@pytest.mark.parametrize("name", list(CASES))
def test_every_cut_sample_is_filled(name):
    markers, status = cleaned(name)
    mask = cut(name).mask
    assert np.isin(status[mask], FILLED).all(), np.unique(status[mask])
    assert np.isfinite(markers[mask]).all()
    # what was never cut stays measured (a few real spikes are repaired: 35 samples of the walk)
    kept = status[~mask]
    assert np.isin(kept, (Status.MEASURED, Status.REPAIRED_SPIKE)).all()
    assert (kept == Status.REPAIRED_SPIKE).mean() < 0.005


@pytest.mark.parametrize("name", list(CASES))
def test_long_gaps_are_filled_within_the_measured_bound_and_against_the_spline(name):
    case = CASES[name]
    markers, _ = cleaned(name)
    err, base = rmse(markers, name, cut(name).long), rmse(spline(name), name, cut(name).long)
    assert err <= case.long_mm, (err, base)
    assert err <= case.long_vs_spline * base, (err, base)


@pytest.mark.parametrize("name", list(CASES))
def test_short_gaps_are_filled_within_the_measured_bound(name):
    case = CASES[name]
    markers, _ = cleaned(name)
    err, base = rmse(markers, name, cut(name).short), rmse(spline(name), name, cut(name).short)
    assert err <= case.short_mm, (err, base)
    # where there are no head markers the short gaps are the spline's: the filter may not spoil it
    assert err <= (1.1 if not case.head else 0.5) * base, (err, base)


def test_pca_fill_at_its_default_variance_beats_the_spline_on_a_long_real_gap():
    """The domain function's own default (not the stage's), on the gaps the stage gives it: the
    Qualisys walk's 1 s gap, unfiltered: 55.2 mm (at variance 0.9, 247.4 mm; the spline 291.5 mm)."""
    name = "Qualisys.c3d"
    (markers, _, rate), x = truth(name), holed(name)
    columns = list(range(markers.shape[1]))
    min_len = round(CleanParams().max_spline_gap_s * rate)
    out, filled, _, left = gapfill.pca_fill(x, columns, columns, min_len=min_len, max_len=x.shape[0])
    assert not left and filled[_mask(filled.shape, cut(name).long)].all()
    err, base = rmse(out, name, cut(name).long), rmse(spline(name), name, cut(name).long)
    assert err <= 70.0 and err <= 0.25 * base, (err, base)


# ------------------------------------------------------------------------------------------------
# Synthetic known answers for the fillers' contracts (fast; written against mutants that the tests
# above let through: the spline's gap rules, kabsch's weights, the reference of a long take,
# rigid_fill's max_len and single frames, the PCA regression's rank, units and training residual).


def _traj(n_frames: int, n_markers: int) -> np.ndarray:
    t = np.arange(n_frames, dtype=float)[:, None, None]
    k = np.arange(n_markers, dtype=float)[None, :, None] + np.array([1.0, 2.0, 3.0])
    return 400.0 + 30.0 * np.sin(0.21 * t * k / 3 + k) + 0.05 * t * k


@pytest.mark.parametrize("degree", [3, 5])
def test_spline_fill_is_scipys_spline_on_exactly_the_interior_gaps_up_to_max_len(degree):
    """Against scipy's own splines; the gap rules at their boundaries (a gap starting at frame 1,
    one of exactly max_len, one of max_len + 1, one touching each end); float32 in, float64 out."""
    from scipy.interpolate import CubicSpline, make_interp_spline

    truth_ = _traj(40, 2)
    x = truth_.astype(np.float32)
    gaps_ = {0: [(1, 3), (10, 15), (20, 26), (37, 40)], 1: [(0, 2), (5, 8)]}
    for m, spans in gaps_.items():
        for s, e in spans:
            x[s:e, m] = np.nan
    out, filled = gapfill.spline_fill(x, 5, degree=degree)
    assert out.dtype == np.float64
    want = {0: [(1, 3), (10, 15)], 1: [(5, 8)]}
    for m in range(2):
        expect = np.zeros(40, bool)
        for s, e in want[m]:
            expect[s:e] = True
        assert (filled[:, m] == expect).all(), (m, np.flatnonzero(filled[:, m]))
        t = np.flatnonzero(np.isfinite(x[:, m]).all(axis=1))
        y = x[t, m].astype(np.float64)
        sp = CubicSpline(t, y, axis=0) if degree == 3 else make_interp_spline(t, y, k=degree, axis=0)
        idx = np.flatnonzero(expect)
        np.testing.assert_allclose(out[idx, m], sp(idx), rtol=0, atol=1e-9)
        # what was measured stays, what was not filled stays missing
        np.testing.assert_array_equal(out[t, m], y)
        assert np.isnan(out[~expect & ~np.isfinite(x[:, m]).all(axis=1), m]).all()


def test_spline_fill_refuses_a_degree_it_does_not_have():
    with pytest.raises(ValueError, match="degree must be 3 or 5, got 4"):
        gapfill.spline_fill(_traj(10, 1), 3, degree=4)


def _rigid_motion(n_frames: int, seed: int):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    rot = Rotation.from_rotvec(np.outer(np.arange(n_frames) * 0.01 + 0.3, [0.3, -0.5, 0.8])
                               + rng.normal(0, 0.05, 3))
    trans = np.stack([np.arange(n_frames) * 0.7, 20 * np.sin(np.arange(n_frames) / 50.0),
                      np.full(n_frames, -35.0)], axis=1) + 100.0
    return rot, trans


def test_kabsch_is_scipys_weighted_fit_with_small_float32_weights_and_an_empty_frame():
    """Weighted fit = scipy's align_vectors on the weighted-centred points; the weights are small
    (a total below 1), float32, one point has weight 0 (and is NaN), one frame has no weight at all
    (its rms is NaN and it does not spoil the others)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    ref = rng.normal(0, 40, (6, 3)) + 500.0
    rot, trans = _rigid_motion(4, 1)
    pts = np.einsum("fij,kj->fki", rot.as_matrix(), ref) + trans[:, None] + rng.normal(0, 1.0, (4, 6, 3))
    w = rng.uniform(0.02, 0.15, (4, 6)).astype(np.float32)
    w[1, 2] = 0
    pts[1, 2] = np.nan
    w[3] = 0
    pts[3] = np.nan
    r, t, rms = gapfill.kabsch(ref, pts, w)
    assert np.isnan(rms[3]) and np.isfinite(rms[:3]).all()
    for f in range(3):
        wf = w[f].astype(np.float64)
        keep = wf > 0
        cr, cp = wf[keep] @ ref[keep] / wf.sum(), wf[keep] @ pts[f, keep] / wf.sum()
        want, _ = Rotation.align_vectors(pts[f, keep] - cp, ref[keep] - cr, weights=wf[keep])
        np.testing.assert_allclose(r[f], want.as_matrix(), atol=1e-9)
        np.testing.assert_allclose(t[f], cp - want.as_matrix() @ cr, rtol=0, atol=1e-8)
        res = ref[keep] @ r[f].T + t[f] - pts[f, keep]
        np.testing.assert_allclose(rms[f], np.sqrt(wf[keep] @ np.sum(res**2, axis=1) / wf.sum()),
                                   rtol=1e-9)
        assert rms[f] > 0.5


def test_rigid_reference_of_a_long_take_is_the_shape_over_the_whole_take_in_its_first_pose():
    """2,500 complete frames (more than the 2,000 it averages) of a moving cluster whose size drifts
    by 2 % over the take: the reference is the mean size over the whole take, posed as frame 0."""
    n = 2500
    base = np.array([[0.0, 0, 0], [60, 0, 0], [0, 45, 0], [10, 20, 35]])
    centre = base.mean(axis=0)
    scale = 1 + 0.02 * np.arange(n) / (n - 1)
    shapes = centre + scale[:, None, None] * (base - centre)
    rot, trans = _rigid_motion(n, 2)
    cluster = np.einsum("fij,fkj->fki", rot.as_matrix(), shapes) + trans[:, None]
    got = gapfill.rigid_reference(cluster)
    want = (centre + scale.mean() * (base - centre)) @ rot.as_matrix()[0].T + trans[0]
    np.testing.assert_allclose(got, want, rtol=0, atol=0.01)


def test_rigid_reference_averages_the_noise_of_a_long_take():
    """With 0.5 mm of marker noise the mean of ~2,000 frames is within a few hundredths of a mm."""
    n = 2500
    rng = np.random.default_rng(4)
    base = np.array([[0.0, 0, 0], [60, 0, 0], [0, 45, 0], [10, 20, 35], [40, 40, 10]])
    rot, trans = _rigid_motion(n, 3)
    cluster = np.einsum("fij,kj->fki", rot.as_matrix(), base) + trans[:, None]
    got = gapfill.rigid_reference(cluster + rng.normal(0, 0.5, cluster.shape))
    _, _, rms = gapfill.kabsch(base, got[None], np.ones((1, len(base))))
    assert rms[0] < 0.03, rms


def _rigid_take(n_frames: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(F, 5, 3): a rigid cluster of markers 0, 1, 2, 4 (with 0.3 mm noise) and a free marker 3."""
    rng = np.random.default_rng(seed)
    base = np.array([[0.0, 0, 0], [60, 0, 0], [0, 45, 0], [10, 20, 35]])
    rot, trans = _rigid_motion(n_frames, seed)
    body = np.einsum("fij,kj->fki", rot.as_matrix(), base) + trans[:, None]
    x = np.empty((n_frames, 5, 3))
    x[:, [0, 1, 2, 4]] = body + rng.normal(0, 0.3, body.shape)
    x[:, 3] = rng.normal(0, 100, (n_frames, 3))
    return x, base


def test_rigid_fill_of_one_missing_sample_is_the_fit_of_the_others_and_keeps_them():
    """A single frame with one member missing (float32 input): the filled sample is the reference
    posed by scipy's fit of the three present members, in float64; the present ones are kept."""
    from scipy.spatial.transform import Rotation

    x64, base = _rigid_take(6, 5)
    x = x64.astype(np.float32)
    x[2, 1] = np.nan
    out, filled, rms = gapfill.rigid_fill(x, [0, 1, 2, 4], base)
    assert out.dtype == np.float64
    assert np.flatnonzero(filled.ravel()).tolist() == [2 * 5 + 1]
    pres = x[2, [0, 2, 4]].astype(np.float64)
    ref = base[[0, 2, 3]]
    want, _ = Rotation.align_vectors(pres - pres.mean(0), ref - ref.mean(0))
    expect = want.as_matrix() @ (base[1] - ref.mean(0)) + pres.mean(0)
    np.testing.assert_allclose(out[2, 1], expect, rtol=0, atol=1e-8)
    keep = ~filled
    np.testing.assert_array_equal(out[keep], x[keep].astype(np.float64))
    assert np.isfinite(rms[2]) and np.isnan(np.delete(rms, 2)).all()


def test_rigid_fill_fills_gaps_up_to_max_len_and_no_longer():
    x, base = _rigid_take(14, 6)
    x[1:4, 0] = np.nan      # 3 frames = max_len: filled
    x[6:10, 1] = np.nan     # 4 frames: left
    x[11:14, 2] = np.nan    # 3 frames at the end: filled
    out, filled, rms = gapfill.rigid_fill(x, [0, 1, 2, 4], base, max_len=3)
    expect = np.zeros(filled.shape, bool)
    expect[1:4, 0] = expect[11:14, 2] = True
    np.testing.assert_array_equal(filled, expect)
    assert np.isnan(out[6:10, 1]).all() and np.isfinite(out[expect]).all()
    np.testing.assert_array_equal(np.isfinite(rms), expect.any(axis=1))


def _pca_take(n_frames: int, seed: int, scale: float = 1.0):
    """Donors 0..3 driven by 12 latent signals of decaying amplitude (the 0.999 variance threshold
    keeps 5 of the 12 components), target 4 a linear map of all of them plus 0.1 mm noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames)[:, None]
    amps = np.array([30, 10, 5, 2, 1, 0.5, 0.2, 0.1, 0.05, 0.02, 0.01, 0.005])
    z = np.sin(t * rng.uniform(0.01, 0.2, 12) + rng.uniform(0, 6, 12)) * amps
    q, _ = np.linalg.qr(rng.normal(size=(12, 12)))
    x = np.empty((n_frames, 5, 3))
    x[:, :4] = (z @ q + rng.uniform(-500, 500, 12)).reshape(n_frames, 4, 3)
    x[:, 4] = z @ rng.normal(0, 1, (12, 3)) / amps.mean() * 5 + rng.normal(0, 0.1, (n_frames, 3)) + 300
    return x * scale


def _svd_regression(x: np.ndarray, rows: np.ndarray, variance: float):
    """The same regression by an SVD: (rank, training 3-D RMS residual)."""
    xs, ys = x[rows, :4].reshape(rows.size, -1), x[rows, 4]
    xc, yc = xs - xs.mean(0), ys - ys.mean(0)
    u, s, _ = np.linalg.svd(xc, full_matrices=False)
    rank = int(np.searchsorted(np.cumsum(s**2) / np.sum(s**2), variance) + 1)
    fit = u[:, :rank] @ (u[:, :rank].T @ yc)
    return rank, float(np.sqrt(np.mean(np.sum((yc - fit) ** 2, axis=1))))


def test_pca_fill_training_residual_is_the_truncated_regressions_and_min_train_is_enough():
    x = _pca_take(300, 7)
    x[100:130, 4] = np.nan
    rows = np.flatnonzero(np.isfinite(x[:, 4]).all(axis=1))
    rank, want = _svd_regression(x, rows, 0.999)
    assert rank == 5
    _, filled, residual, left = gapfill.pca_fill(x, [4], [0, 1, 2, 3], min_len=5, max_len=50,
                                                   min_train=rows.size)
    assert not left and filled[100:130, 4].all() and filled.sum() == 30
    np.testing.assert_allclose(residual[100:130, 4], want, rtol=1e-9)
    assert np.isnan(residual[~filled]).all()
    # one training frame short: refused, and the reason says so
    _, filled2, _, left2 = gapfill.pca_fill(x, [4], [0, 1, 2, 3], min_len=5, max_len=50,
                                            min_train=rows.size + 1)
    assert not filled2.any()
    assert [(g.marker, g.start, g.stop) for g in left2] == [(4, 100, 130)]
    assert left2[0].reason == f"fewer than {rows.size + 1} training frames"


def test_pca_fill_does_not_depend_on_the_unit():
    """The same take in metres (variances far below 1) fills as in millimetres, to rounding."""
    x = _pca_take(300, 8)
    x[150:200, 4] = np.nan
    mm = gapfill.pca_fill(x, [4], [0, 1, 2, 3], min_len=5, max_len=60)
    m = gapfill.pca_fill(x * 1e-3, [4], [0, 1, 2, 3], min_len=5, max_len=60)
    np.testing.assert_array_equal(mm[1], m[1])
    assert mm[1][150:200, 4].all()
    np.testing.assert_allclose(m[0][mm[1]] * 1e3, mm[0][mm[1]], rtol=1e-9)
    np.testing.assert_allclose(m[2][mm[1]] * 1e3, mm[2][mm[1]], rtol=1e-7)


def test_pca_fill_trains_on_frames_spread_over_the_whole_take():
    """max_train 200 of 940 training frames; the target is noisy (1 mm) only in the first 20 %
    of the take, so the training residual shows where the frames were taken from: the 200 give
    the residual of all 940 (1.05 mm) to within 15 %, not that of the first 200 frames (2.0 mm)
    or of the last 740 (0.65 mm, the truncation's alone)."""
    rng = np.random.default_rng(9)
    x = _pca_take(1000, 9)
    x[:200, 4] += rng.normal(0, 1.0, (200, 3))
    x[600:660, 4] = np.nan
    rows = np.flatnonzero(np.isfinite(x[:, 4]).all(axis=1))
    _, every = _svd_regression(x, rows, 0.999)
    _, filled, residual, left = gapfill.pca_fill(x, [4], [0, 1, 2, 3], min_len=5, max_len=100,
                                                 max_train=200)
    assert not left and filled[600:660, 4].all()
    assert abs(residual[600, 4] - every) < 0.15 * every, (residual[600, 4], every)


@pytest.mark.parametrize("motion", ["still", "one direction"])
def test_pca_fill_from_donors_of_rank_0_or_1_at_full_variance(motion):
    """Donors that never move, or move together along one line: the regression keeps the
    components that are there (none, or one) even at variance 1.0, and the fill stays finite and
    close (the target is 2 s(t) along x plus a 0.2 mm wobble the donors do not carry)."""
    n = 200
    t = np.arange(n)
    s = 20 * np.sin(t / 15.0) if motion == "one direction" else np.zeros(n)
    x = np.empty((n, 4, 3))
    x[:, :3] = np.array([[0.0, 0, 0], [50, 10, 0], [20, 60, 5]]) + s[:, None, None] * np.array([1.0, 2, 3]) / 3.7
    x[:, 3] = np.stack([2 * s, 0.2 * np.sin(t / 3.0), 0.2 * np.cos(t / 4.0)], axis=1) + 100
    truth_ = x[:, 3].copy()
    x[80:120, 3] = np.nan
    out, filled, residual, left = gapfill.pca_fill(x, [3], [0, 1, 2], min_len=5, max_len=50,
                                                   variance=1.0)
    assert not left and filled[80:120, 3].all()
    assert np.abs(out[80:120, 3] - truth_[80:120]).max() < 0.5
    # the training residual is what s(t) does not explain (least squares on [1, s]), no less
    rows = np.flatnonzero(np.isfinite(x[:, 3]).all(axis=1))
    basis = np.stack([np.ones(rows.size), s[rows]], axis=1)[:, : 2 if motion == "one direction" else 1]
    fit, *_ = np.linalg.lstsq(basis, x[rows, 3], rcond=None)
    want = np.sqrt(np.mean(np.sum((x[rows, 3] - basis @ fit) ** 2, axis=1)))
    np.testing.assert_allclose(residual[80:120, 3], want, rtol=1e-6)


def test_pca_fill_with_one_training_frame_more_than_components_interpolates_them():
    """Six training frames of two randomly moving donors (6 coordinates): the centred donors have
    rank 5 = frames - 1, and a regression on all 5 components reproduces the training frames (its
    residual is 0 to rounding)."""
    rng = np.random.default_rng(10)
    x = rng.normal(0, 20, (40, 3, 3)) + 200
    x[6:, 2] = np.nan
    _, filled, residual, left = gapfill.pca_fill(x, [2], [0, 1], min_len=5, max_len=40,
                                                 min_donors=2, min_train=6)
    assert not left and filled[6:, 2].all()
    assert residual[6, 2] < 1e-9, residual[6, 2]


def _ols_take(n_frames: int, seed: int) -> np.ndarray:
    """Donors 0..3 moving along 12 independent smooth signals (full rank), target 4 a linear map
    of them plus 0.3 mm noise: at variance 1.0 the regression is ordinary least squares."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames)[:, None]
    z = 10 * np.sin(t * rng.uniform(0.01, 0.2, 12) + rng.uniform(0, 6, 12))
    x = np.empty((n_frames, 5, 3))
    x[:, :4] = (z @ rng.normal(size=(12, 12)) + rng.uniform(-300, 300, 12)).reshape(n_frames, 4, 3)
    x[:, 4] = z @ rng.normal(0, 1, (12, 3)) + rng.normal(0, 0.3, (n_frames, 3)) + 250
    return x


def _ols_fill(x: np.ndarray, s: int, e: int, edge: int = 3) -> np.ndarray:
    """The documented fill of the target's gap [s, e) by hand: least squares of the target on the
    donors (with an intercept) over every frame where all are present, then the mean offset to
    the measurement over the ``edge`` frames on each side of the gap that have target and donors,
    ramped linearly from the one to the other ((k + 1) / (L + 1) of the way at the gap's k-th
    frame; one side only: its offset; neither: none)."""
    ok = np.isfinite(x).all(axis=2)
    rows = np.flatnonzero(ok.all(axis=1))
    design = np.c_[np.ones(rows.size), x[rows, :4].reshape(rows.size, -1)]
    beta, *_ = np.linalg.lstsq(design, x[rows, 4], rcond=None)
    frames = np.arange(x.shape[0])
    usable = ok[:, :4].all(axis=1) & ok[:, 4]
    pred = np.c_[np.ones(x.shape[0]), np.nan_to_num(x[:, :4].reshape(x.shape[0], -1))] @ beta
    sides = []
    for side in ((frames >= s - edge) & (frames < s), (frames >= e) & (frames < e + edge)):
        side &= usable
        sides.append((x[side, 4] - pred[side]).mean(axis=0) if side.any() else None)
    d0, d1 = sides
    k = np.arange(e - s)[:, None]
    if d0 is not None and d1 is not None:
        offset = d0 + (d1 - d0) * (k + 1) / (e - s + 1)
    else:
        offset = next((d for d in sides if d is not None), np.zeros(3)) * np.ones((e - s, 1))
    return pred[s:e] + offset


@pytest.mark.parametrize("case", ["interior", "at the start", "at the end", "two frames in",
                                  "one edge frame without a donor", "no edge frame with all donors"])
def test_pca_fill_meets_the_measured_ends_with_a_linear_ramp(case):
    """Against the documented rule by hand (_ols_fill), on gaps with both ends, one end (the take's
    first or last frame), only two frames before it, an edge frame whose donor is missing (that
    frame does not count), and no edge frame with all donors (the prediction as it is)."""
    x = _ols_take(300, 11)
    s, e = {"interior": (100, 130), "at the start": (0, 20), "at the end": (280, 300),
            "two frames in": (2, 30)}.get(case, (200, 230))
    if case == "one edge frame without a donor":
        x[[198, 231], 0] = np.nan
    if case == "no edge frame with all donors":
        x[197:200, 1] = x[230:233, 2] = np.nan
    x[s:e, 4] = np.nan
    out, filled, _, left = gapfill.pca_fill(x, [4], [0, 1, 2, 3], min_len=5, max_len=40,
                                            variance=1.0, min_train=50)
    assert not left and filled[s:e, 4].all() and filled.sum() == e - s
    np.testing.assert_allclose(out[s:e, 4], _ols_fill(x, s, e), rtol=0, atol=1e-6)
    measured = np.isfinite(x)
    np.testing.assert_array_equal(out[measured], x[measured])


def test_pca_fill_gap_lengths_reasons_and_later_gaps_of_the_same_marker():
    """Only gaps longer than min_len and at most max_len are filled; a gap without enough donors
    or training frames is listed with its reason and the marker's later gaps are still filled;
    float32 markers are filled in float64."""
    x = _ols_take(400, 12)
    x[10:15, 4] = np.nan     # exactly min_len (5): not this filler's (the spline's)
    x[30:36, 4] = np.nan     # min_len + 1: filled
    x[50:58, 4] = np.nan     # donors 1 and 2 missing over it: 2 donors < 3
    x[52:56, 1] = x[50:58, 2] = np.nan
    x[100:140, 4] = np.nan   # exactly max_len (40): filled
    x[200:241, 4] = np.nan   # max_len + 1: left for nobody (too long)
    x[300:320, 4] = np.nan   # filled
    out, filled, _, left = gapfill.pca_fill(x.astype(np.float32), [4], [0, 1, 2, 3], min_len=5,
                                            max_len=40)
    assert out.dtype == np.float64
    want = np.zeros(400, bool)
    for s, e in ((30, 36), (100, 140), (300, 320)):
        want[s:e] = True
    np.testing.assert_array_equal(filled[:, 4], want)
    assert not filled[:, :4].any()
    assert left == [gapfill.GapInfo(4, 50, 58, "2 donors < min_donors 3")]
    # the same take in float64 fills to float32's rounding of the input, not of the arithmetic
    out64, _, _, _ = gapfill.pca_fill(x.astype(np.float32).astype(np.float64), [4], [0, 1, 2, 3],
                                      min_len=5, max_len=40)
    np.testing.assert_allclose(out[want, 4], out64[want, 4], rtol=0, atol=1e-9)


@pytest.mark.parametrize("present", [50, 49])
def test_pca_fill_needs_min_train_frames_by_default_and_goes_on_to_later_gaps(present):
    """Donor 3 is there only in the take's first ``20 + present - 20`` frames beside the target:
    the first gap (all four donors) has exactly 50 (filled at the default min_train) or 49
    training frames (left, with the reason); the second gap, where donor 3 is missing, is filled
    from the other three either way."""
    x = _ols_take(400, 13)
    x[20:40, 4] = np.nan
    x[present + 20:, 3] = np.nan
    x[150:180, 4] = np.nan
    _, filled, _, left = gapfill.pca_fill(x, [4], [0, 1, 2, 3], min_len=5, max_len=40)
    assert filled[150:180, 4].all()
    if present == 50:
        assert not left and filled[20:40, 4].all()
    else:
        assert left == [gapfill.GapInfo(4, 20, 40, "fewer than 50 training frames")]
        assert not filled[20:40, 4].any()


@pytest.mark.parametrize("degree", [3, 5])
def test_spline_fill_needs_degree_plus_one_measured_samples(degree):
    """A marker with exactly degree + 1 measured samples is filled by scipy's spline through them;
    with one fewer it is left missing (no spline of that degree passes through them)."""
    from scipy.interpolate import CubicSpline, make_interp_spline

    truth_ = _traj(20, 1)
    for n in (degree + 1, degree):
        x = np.full_like(truth_, np.nan)
        t = np.linspace(0, 19, n).round().astype(int)
        x[t] = truth_[t]
        out, filled = gapfill.spline_fill(x, 20, degree=degree)
        if n < degree + 1:
            assert not filled.any() and np.isnan(out[~np.isin(np.arange(20), t)]).all()
            continue
        inner = np.setdiff1d(np.arange(20), t)
        assert filled[inner, 0].all() and filled.sum() == inner.size
        sp = (CubicSpline(t, x[t, 0], axis=0) if degree == 3
              else make_interp_spline(t, x[t, 0], k=degree, axis=0))
        np.testing.assert_allclose(out[inner, 0], sp(inner), rtol=0, atol=1e-9)


def test_gaps_are_the_runs_of_missing_frames_of_a_mask_of_any_dtype():
    mask = [1, 0, 0, 1, 1, 0]
    for dtype in (bool, np.int64, np.uint8, np.float64):
        assert gapfill.gaps(np.array(mask, dtype=dtype)) == [(1, 3), (5, 6)], dtype
    assert gapfill.gaps(np.ones(4, bool)) == [] and gapfill.gaps(np.zeros(3, bool)) == [(0, 3)]
