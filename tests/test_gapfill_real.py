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
