"""Cleaning a take: swaps, spikes, gap filling, zero-phase filtering and head stabilisation.

Works in ``markers (F, M, 3)`` float64 millimetres with NaN where missing and a ``valid (F, M)``
bool mask, from a :class:`pipeline.artifacts.RawTake` to a :class:`pipeline.artifacts.CleanTake`.
The steps of :func:`clean_take`, each a function of this module:

1. label swaps detected from jumps that two markers explain by trading places, un-swapped
   (:func:`fix_swaps`); spikes (far from a running median and from a cubic through their
   neighbours) removed (:func:`find_spikes`);
2. head markers: rigid-body fill from the other head markers, then short spline fill
   (:func:`_fill_head`);
3. a provisional head pose from smoothed head markers (Kabsch against the neutral frame); the
   face markers go into the head frame (:func:`_provisional_frame`, :mod:`pipeline.mocap.headframe`);
4. face gaps, in the head frame (:func:`_fill_face`): by default every gap up to ``max_gap_s``
   from the other face markers (PCA regression, :mod:`pipeline.mocap.gapfill`), the marker's own
   spline for gaps up to ``max_spline_gap_s`` where donors are lacking (``short_gap_method``);
   without head markers short gaps go to the spline first;
5. the head pose of the head markers low-passed at ``head_cutoff_hz`` (:func:`_head_pose`);
6. zero-phase Butterworth low-pass of the face in the head frame (cut-off from the parameters or
   chosen from the data), with a lower cut-off blended in where a marker rests; the cleaned
   actor-space markers are ``head_pose @ face`` (:func:`_filter`);
7. every sample's status (:class:`pipeline.mocap.status.Status`) and confidence in [0, 1]
   (:func:`_provenance`).

:func:`cleaning_report` makes the stage's ``report.json`` from the raw validity and the result.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from pipeline.artifacts import CleanTake, RawTake
from pipeline.mocap import filtering, gapfill
from pipeline.mocap.headframe import find_neutral_frame, head_poses, to_actor, to_head
from pipeline.mocap.status import Status
from pipeline.params import StageParams, param

__all__ = ["SHORT_GAP_METHODS", "CleanParams", "clean_take", "cleaning_report", "find_spikes", "fix_swaps"]

SHORT_GAP_METHODS = frozenset({"auto", "pca", "spline"})
_POSE_SMOOTH_HZ = 5.0  # head markers' low-pass for the provisional pose used while filling


@dataclass(frozen=True)
class CleanParams(StageParams):
    """Parameters of :func:`clean_take` (the ``clean`` stage)."""

    max_spline_gap_s: float = param(
        0.2, help="gaps up to this long may be filled by a spline of the marker itself", above=0.0)
    max_gap_s: float = param(
        1.0, help="longer gaps stay missing (status 255) and are reported", above=0.0)
    rigid_max_gap_s: float | None = param(
        None, help="head markers: rigid fill from >= 3 other head markers; null = any length", above=0.0)
    spline_degree: int = param(3, help="3 cubic, 5 quintic", choices=frozenset({3, 5}))
    short_gap_method: str = param(
        "auto", help="pca: donors first for every gap, spline where donors lack | spline: spline up to "
        "max_spline_gap_s | auto: pca with head markers, spline without", choices=SHORT_GAP_METHODS)
    min_donors: int = param(
        6, help="PCA fill needs this many face markers present over the whole gap", min=1)
    pca_variance: float = param(
        0.999, help="share of donor variance kept by the PCA regression", above=0.0, max=1.0)
    pca_max_train: int = param(3000, help="training frames, evenly subsampled", min=1)
    pca_min_train: int = param(50, help="fewer training frames: no PCA fill", min=1)
    spike_k: float = param(
        8.0, help="robust sigmas (1.4826 MAD) for spikes and swap candidates", above=0.0)
    spike_min_mm: float = param(2.0, help="a spike is at least this far from its neighbours' fit", min=0.0)
    spike_window: int = param(7, help="frames of the running median (odd)", min=1)
    swap_min_mm: float = param(4.0, help="a jump at least this large may be a label swap", min=0.0)
    swap_ratio: float = param(
        0.3, help="swapped labels cost below this share of the kept labels' cost", above=0.0, max=1.0)
    swap_window: int = param(5, help="frames back to the last sample compared with", min=1)
    cutoff_hz: float | None = param(
        None, help="null: chosen per take from the data (cutoff_method)", above=0.0)
    cutoff_method: str = param(
        "autocorr", help="autocorr (whitest residual) | residual (Winter)", choices=filtering.CUTOFF_METHODS)
    cutoff_min_hz: float = param(3.0, help="lowest cut-off the data may choose", above=0.0)
    cutoff_max_hz: float = param(20.0, help="highest cut-off the data may choose", above=0.0)
    filter_order: int = param(4, help="Butterworth order of one pass (run forward and backward)", min=1)
    head_cutoff_hz: float = param(
        3.0, help="head markers are low-passed here before the head pose is fitted", above=0.0)
    still_cutoff_hz: float | None = param(
        3.0, help="markers at rest get this lower cut-off (null: off)", above=0.0)
    still_speed_mm_s: tuple[float, float] = param(
        (3.0, 6.0), help="at rest below, moving above (mm/s); blended in between")
    neutral_frame: int | None = param(
        None, help="null: the take's neutral_frame from the corpus, else automatic", min=0)
    neutral_search_s: float = param(
        2.0, help="automatic neutral frame: lowest motion in the first seconds", above=0.0)
    head_labels: tuple[str, ...] | None = param(None, help="null: the markerset's head labels")

    def check(self) -> None:
        """``still_speed_mm_s`` rises, ``max_spline_gap_s <= max_gap_s``, the cut-off range is a range."""
        lo, hi = self.still_speed_mm_s
        if not 0 <= lo < hi:
            raise ValueError(f"still_speed_mm_s: expected [lo, hi] with 0 <= lo < hi, "
                             f"got {list(self.still_speed_mm_s)}")
        if not self.max_spline_gap_s <= self.max_gap_s:
            raise ValueError(f"max_spline_gap_s, max_gap_s: expected max_spline_gap_s <= max_gap_s, "
                             f"got {self.max_spline_gap_s} > {self.max_gap_s}")
        if not self.cutoff_min_hz <= self.cutoff_max_hz:
            raise ValueError(f"cutoff_min_hz, cutoff_max_hz: expected min <= max, "
                             f"got {self.cutoff_min_hz} > {self.cutoff_max_hz}")


# ---------------------------------------------------------------------------------------------
# swaps and spikes


def _robust_threshold(values: np.ndarray, k: float, floor: float) -> np.ndarray:
    """Per column: median + k * 1.4826 * MAD of the finite values, at least ``floor``."""
    thr = np.full(values.shape[1], float(floor))
    for m in range(values.shape[1]):
        col = values[:, m][np.isfinite(values[:, m])]
        if col.size:
            med = np.median(col)
            thr[m] = max(med + k * 1.4826 * np.median(np.abs(col - med)), floor)
    return thr


def _last_valid(ok: np.ndarray) -> np.ndarray:
    """(F, M) index of the last valid frame strictly before each frame (-1 if none)."""
    idx = np.where(ok, np.arange(ok.shape[0])[:, None], -1)
    last = np.maximum.accumulate(idx, axis=0)
    return np.vstack([np.full((1, ok.shape[1]), -1), last[:-1]])


def fix_swaps(
    markers: np.ndarray,
    *,
    min_mm: float = 4.0,
    ratio: float = 0.3,
    window: int = 5,
    k: float = 8.0,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Detect and undo label swaps between pairs of markers.

    A frame ``t`` where marker ``i`` jumps (farther than ``min_mm`` and than ``k`` robust sigmas
    of its frame-to-frame steps from its last sample at most ``window`` frames back) is a swap
    with marker ``j`` when ``|x_j(t) - x_i(prev)| + |x_i(t) - x_j(prev)|`` is below ``ratio``
    times the cost of keeping the labels. The two columns are exchanged from ``t`` on; a swap
    back later exchanges them again.

    Parameters
    ----------
    markers : (F, M, 3) ndarray
        NaN where missing.

    Returns
    -------
    markers : (F, M, 3) ndarray
        Un-swapped copy.
    swapped : (F, M) bool
        Samples whose label was changed.
    n_swaps : int
        Number of swap events repaired.
    """
    x = np.array(markers, dtype=float)
    n_frames, n_markers = x.shape[:2]
    if n_frames < 3 or n_markers < 2:
        return x, np.zeros((n_frames, n_markers), dtype=bool), 0
    ok = np.isfinite(x).all(axis=2)
    last = _last_valid(ok)
    frames = np.arange(n_frames)[:, None]
    near = (last >= 0) & (frames - last <= window) & ok
    prev_pos = x[np.maximum(last, 0), np.arange(n_markers)]
    step = np.where(near, np.linalg.norm(x - prev_pos, axis=2), np.nan)
    thr = _robust_threshold(step, k, min_mm)
    candidates = np.flatnonzero((np.nan_to_num(step) > thr).any(axis=1))
    perm = np.tile(np.arange(n_markers), (n_frames, 1))
    n_swaps = 0
    for t in candidates:
        n_swaps += _unswap_frame(x, ok, perm, int(t), thr, ratio=ratio, window=window)
    swapped = perm != np.arange(n_markers)
    return x, swapped, n_swaps


def _unswap_frame(x: np.ndarray, ok: np.ndarray, perm: np.ndarray, t: int, thr: np.ndarray, *,
                  ratio: float, window: int) -> int:
    """Undo the swaps of frame ``t`` in place (``x``, ``ok``, ``perm`` from ``t`` on); their count.

    Re-evaluated on the current, partly un-swapped data: the markers that jump most are tried
    first, each against the partner whose exchange explains the jump best.
    """
    n_markers = x.shape[1]
    ok_t = np.isfinite(x[t]).all(axis=1)
    lastv = np.array([_last_before(ok, t, m, window) for m in range(n_markers)])
    have = ok_t & (lastv >= 0)
    if have.sum() < 2:
        return 0
    prev = x[np.maximum(lastv, 0), np.arange(n_markers)]
    cur = x[t]
    step_t = np.where(have, np.linalg.norm(cur - prev, axis=1), 0.0)
    done: set[int] = set()
    n_swaps = 0
    for i in np.argsort(-step_t):
        if step_t[i] <= thr[i] or i in done:
            continue
        cost_id = step_t[i] + step_t
        cost_sw = np.linalg.norm(cur - prev[i], axis=1) + np.linalg.norm(cur[i] - prev, axis=1)
        cost_sw[~have] = np.inf
        cost_sw[i] = np.inf
        cost_sw[list(done)] = np.inf
        j = int(np.argmin(cost_sw))
        if cost_sw[j] < ratio * cost_id[j]:
            x[t:, [i, j]] = x[t:, [j, i]]
            ok[t:, [i, j]] = ok[t:, [j, i]]
            perm[t:, [i, j]] = perm[t:, [j, i]]
            cur = x[t]
            done.update((int(i), j))
            n_swaps += 1
    return n_swaps


def _last_before(ok: np.ndarray, t: int, m: int, window: int) -> int:
    lo = max(t - window, 0)
    idx = np.flatnonzero(ok[lo:t, m])
    return int(lo + idx[-1]) if idx.size else -1


def find_spikes(
    markers: np.ndarray, *, k: float = 8.0, min_mm: float = 2.0, window: int = 7
) -> np.ndarray:
    """Samples that jump implausibly away from their neighbours.

    Candidates are samples farther from a running median (``window`` frames) than ``k`` robust
    sigmas (1.4826 MAD of that distance, per marker) and ``min_mm``. A candidate is confirmed
    when it is also that far from a cubic fitted to its non-candidate neighbours (``window``
    frames each side, at least two on each side), which spares the extremes of fast smooth
    motion where a median lags behind.

    Parameters
    ----------
    markers : (F, M, 3) ndarray
        NaN where missing (bridged linearly for the median only).

    Returns
    -------
    (F, M) bool
        Spike samples.
    """
    x = np.asarray(markers, dtype=float)
    n_frames = x.shape[0]
    ok = np.isfinite(x).all(axis=2)
    if n_frames < window:
        return np.zeros(ok.shape, dtype=bool)
    bridged = x.copy()
    t = np.arange(n_frames)
    for m in np.flatnonzero(~ok.all(axis=0) & (ok.sum(axis=0) >= 2)):
        good = ok[:, m]
        for c in range(3):
            bridged[~good, m, c] = np.interp(t[~good], t[good], x[good, m, c])
    med = ndimage.median_filter(bridged, size=(window, 1, 1), mode="nearest")
    resid = np.where(ok, np.linalg.norm(x - med, axis=2), np.nan)
    thr = _robust_threshold(resid, k, min_mm)
    cand = np.nan_to_num(resid) > thr
    ct, cm = np.nonzero(cand)
    if ct.size == 0:
        return cand
    half = max(window // 2, 2)
    offsets = np.concatenate([np.arange(-half, 0), np.arange(1, half + 1)])
    rows = ct[:, None] + offsets
    inside = (rows >= 0) & (rows < n_frames)
    rows_c = np.clip(rows, 0, n_frames - 1)
    cols = np.broadcast_to(cm[:, None], rows.shape)
    use = inside & ok[rows_c, cols] & ~cand[rows_c, cols]
    enough = ((use & (offsets < 0)).sum(axis=1) >= 2) & ((use & (offsets > 0)).sum(axis=1) >= 2)
    design = np.vander(offsets / half, 4, increasing=True)
    w = use.astype(float)
    y = np.where(use[..., None], x[rows_c, cols], 0.0)
    normal = np.einsum("ck,ki,kj->cij", w, design, design) + 1e-9 * np.eye(4)
    rhs = np.einsum("ck,ki,ckd->cid", w, design, y)
    coef = np.linalg.solve(normal, rhs)
    dist = np.linalg.norm(x[ct, cm] - coef[:, 0], axis=1)
    spikes = np.zeros_like(cand)
    spikes[ct, cm] = enough & (dist > thr[cm])
    return spikes


# ---------------------------------------------------------------------------------------------
# the take, step by step


@dataclass(frozen=True)
class _Layout:
    """What the steps share about the take: its labels, head and face columns, gap lengths."""

    labels: tuple[str, ...]
    head_labels: tuple[str, ...]
    head: list[int]                 # head marker columns (empty: no head stabilisation)
    face_idx: list[int]             # every other column
    rate: float
    n_frames: int
    n_markers: int
    spline_len: int                 # frames: longest spline gap
    max_len: int                    # frames: longest gap filled at all
    rigid_len: int | None           # frames: longest rigid head gap (None: any)


@dataclass
class _Work:
    """The take being cleaned: actor-space markers and each sample's status and confidence so far."""

    x: np.ndarray                   # (F, M, 3), NaN where missing
    method: np.ndarray              # (F, M) uint8 Status
    conf: np.ndarray                # (F, M) float


@dataclass(frozen=True)
class _Frame:
    """The provisional head frame the gaps are filled in."""

    pose: np.ndarray                # (F, 4, 4), from smoothed head markers (identity without)
    stable: np.ndarray              # (F, M, 3) markers in that frame
    neutral_frame: int
    reference: np.ndarray | None    # (K, 3) head shape placed at the neutral frame


def clean_take(
    take: RawTake,
    params: CleanParams,
    *,
    head_labels: Sequence[str] = (),
    neutral_frame: int | None = None,
) -> CleanTake:
    """Clean one take (the steps are in the module docstring).

    Parameters
    ----------
    take : RawTake
        ``markers (F, M, 3)`` mm (values where ``valid`` is False are ignored), ``valid (F, M)``,
        ``labels``, ``rate`` (Hz).
    params : CleanParams
    head_labels : sequence of str
        Head markers (rigid cluster) present in ``labels``; empty: no head stabilisation.
        ``params.head_labels``, when set, takes precedence.
    neutral_frame : int, optional
        Frame of the neutral head pose; ``params.neutral_frame`` takes precedence; None: auto.

    Returns
    -------
    CleanTake
        with the head-fit residual ``head_rms_mm (F,)``, the swap and spike counts and the gaps
        left missing (with their reasons) for :func:`cleaning_report`.

    Raises
    ------
    ValueError
        On shapes that do not match, head labels not in ``labels``, a neutral frame outside the
        take, or head markers that never give a pose.
    """
    p = params
    lay, neutral_frame = _layout(take, p, head_labels, neutral_frame)
    raw = np.asarray(take.markers, dtype=float)
    valid = np.asarray(take.valid, dtype=bool) & np.isfinite(raw).all(axis=2)
    x = np.where(valid[..., None], raw, np.nan)
    x, swapped, n_swaps = fix_swaps(x, min_mm=p.swap_min_mm, ratio=p.swap_ratio, window=p.swap_window, k=p.spike_k)
    spikes = find_spikes(x, k=p.spike_k, min_mm=p.spike_min_mm, window=p.spike_window)
    x[spikes] = np.nan
    method = np.full((lay.n_frames, lay.n_markers), Status.MISSING, dtype=np.uint8)
    method[np.isfinite(x).all(axis=2)] = Status.MEASURED
    work = _Work(x, method, np.zeros((lay.n_frames, lay.n_markers)))

    head_ref = _fill_head(work, lay, p)
    frame = _provisional_frame(work.x, lay, p, head_ref, neutral_frame)
    left = _fill_face(work, lay, p, frame)
    pose, head_rms, cluster = _head_pose(work.x, lay, p, frame)
    face, markers, cutoff = _filter(work.x, lay, p, pose, cluster)
    status, conf = _provenance(work, markers, swapped, spikes)
    still = ~np.isfinite(markers).all(axis=2)
    return CleanTake(
        markers=markers,
        face=face,
        head_pose=pose,
        status=status,
        confidence=np.clip(conf, 0.0, 1.0).astype(np.float32),
        labels=lay.labels,
        rate=float(lay.rate),
        neutral_frame=int(frame.neutral_frame),
        head_labels=lay.head_labels,
        cutoff_hz=float(cutoff),
        head_rms_mm=head_rms,
        n_swaps=int(n_swaps),
        n_spikes=int(spikes.sum()),
        left_missing=_left_missing(still, left, lay),
    )


def _layout(take: RawTake, p: CleanParams, head_labels: Sequence[str],
            neutral_frame: int | None) -> tuple[_Layout, int | None]:
    """The take's layout, every argument checked; and the neutral frame asked for (None: auto)."""
    raw = np.asarray(take.markers)
    valid = np.asarray(take.valid)
    labels = tuple(take.labels)
    rate = take.rate
    if raw.ndim != 3 or raw.shape[2] != 3:
        raise ValueError(f"markers must have shape (F, M, 3), got {raw.shape}")
    n_frames, n_markers = raw.shape[:2]
    if valid.shape != (n_frames, n_markers):
        raise ValueError(f"valid must have shape {(n_frames, n_markers)}, got {valid.shape}")
    if len(labels) != n_markers:
        raise ValueError(f"labels must have {n_markers} entries, got {len(labels)}")
    if not rate > 0:
        raise ValueError(f"rate must be positive, got {rate}")
    heads = tuple(p.head_labels if p.head_labels is not None else head_labels)
    missing_heads = [h for h in heads if h not in labels]
    if missing_heads:
        raise ValueError(f"head_labels {missing_heads} are not in labels")
    if heads and len(heads) < 3:
        raise ValueError(f"head_labels needs at least 3 markers, got {len(heads)}")
    head = [labels.index(h) for h in heads]
    neutral = p.neutral_frame if p.neutral_frame is not None else neutral_frame
    if neutral is not None and not 0 <= neutral < max(n_frames, 1):
        raise ValueError(f"neutral_frame must be in [0, {n_frames}), got {neutral}")
    spline_len = max(round(p.max_spline_gap_s * rate), 1)
    lay = _Layout(
        labels=labels, head_labels=heads, head=head,
        face_idx=[m for m in range(n_markers) if m not in head], rate=rate,
        n_frames=n_frames, n_markers=n_markers, spline_len=spline_len,
        max_len=max(round(p.max_gap_s * rate), spline_len),
        rigid_len=None if p.rigid_max_gap_s is None else max(round(p.rigid_max_gap_s * rate), 1),
    )
    return lay, neutral


def _fill_head(work: _Work, lay: _Layout, p: CleanParams) -> np.ndarray | None:
    """Head markers: rigid fill from the other head markers, then the short spline; the rigid shape."""
    if not lay.head:
        return None
    head = lay.head
    head_ref = gapfill.rigid_reference(work.x[:, head])
    if head_ref is None:
        raise ValueError("head markers are never all present together: no rigid reference")
    work.x, filled, rms = gapfill.rigid_fill(work.x, head, head_ref, max_len=lay.rigid_len)
    work.method[filled] = Status.FILLED_RIGID
    fit_conf = 0.95 * np.exp(-np.nan_to_num(rms, nan=1.0) / 1.0)
    work.conf[filled] = np.broadcast_to(fit_conf[:, None], filled.shape)[filled]
    work.x, filled = gapfill.spline_fill(work.x, lay.spline_len, degree=p.spline_degree, columns=head)
    work.method[filled] = Status.FILLED_SPLINE
    work.conf[filled] = _spline_confidence(filled, lay.spline_len)[filled]
    return head_ref


def _provisional_frame(x: np.ndarray, lay: _Layout, p: CleanParams, head_ref: np.ndarray | None,
                       neutral_frame: int | None) -> _Frame:
    """The head frame the gaps are filled in, placed at the neutral frame (found when not given).

    It is only the frame the gaps are filled in, so it comes from smoothed head markers: a pose
    jittering with the marker noise would put a lever-arm jitter on the face and spoil the fills.
    """
    head, rate = lay.head, lay.rate
    if not head or head_ref is None:
        pose0 = np.tile(np.eye(4), (lay.n_frames, 1, 1))
        if neutral_frame is None:
            neutral_frame = _auto_neutral(x, lay, p)
        return _Frame(pose0, x, neutral_frame, None)
    head_smooth = x.copy()
    head_smooth[:, head] = filtering.lowpass(x[:, head], rate, min(_POSE_SMOOTH_HZ, 0.4 * rate), order=2)
    pose0, _ = head_poses(head_smooth, head, head_ref)
    stable = to_head(x, pose0)
    if neutral_frame is None:
        neutral_frame = _auto_neutral(stable, lay, p)
    if not np.isfinite(pose0[neutral_frame]).all():
        ok_pose = np.flatnonzero(np.isfinite(pose0).all(axis=(1, 2)))
        if ok_pose.size == 0:
            raise ValueError("no frame has 3 head markers: cannot stabilise the head")
        neutral_frame = int(ok_pose[np.argmin(np.abs(ok_pose - neutral_frame))])
    ref = (head_ref @ pose0[neutral_frame, :3, :3].T) + pose0[neutral_frame, :3, 3]
    pose0, _ = head_poses(head_smooth, head, ref)
    return _Frame(pose0, to_head(x, pose0), neutral_frame, ref)


def _auto_neutral(stable: np.ndarray, lay: _Layout, p: CleanParams) -> int:
    if not lay.n_frames:
        return 0
    return find_neutral_frame(stable[:, lay.face_idx] if lay.face_idx else stable, lay.rate, p.neutral_search_s)


def _fill_face(work: _Work, lay: _Layout, p: CleanParams, frame: _Frame) -> list[gapfill.GapInfo]:
    """Face gaps filled in the provisional head frame (PCA from donors, the marker's own spline).

    Returns the gaps the PCA fill left open, with their reasons, for the report.
    """
    face_idx, spline_len, max_len = lay.face_idx, lay.spline_len, lay.max_len
    if not face_idx:
        return []
    pca_kw: dict[str, Any] = dict(
        max_len=max_len, min_donors=p.min_donors, variance=p.pca_variance,
        max_train=p.pca_max_train, min_train=p.pca_min_train,
    )
    stable = frame.stable
    by_pca = np.zeros((lay.n_frames, lay.n_markers), dtype=bool)
    resid = np.full((lay.n_frames, lay.n_markers), np.nan)
    left: list[gapfill.GapInfo] = []
    short = p.short_gap_method
    if short == "auto":
        # in the head frame the other face markers predict a gap far better than the
        # marker's own past (benchmarks/bench_clean.py); in actor space of whole-body takes
        # the spline wins on short gaps
        short = "pca" if lay.head else "spline"
    if short == "pca":
        # donors first for every gap; the spline only where donors are lacking
        stable, by_pca, resid, _ = gapfill.pca_fill(stable, face_idx, face_idx, min_len=0, **pca_kw)
    stable, by_spline = gapfill.spline_fill(stable, spline_len, degree=p.spline_degree, columns=face_idx)
    if short == "spline":
        stable, by_pca, resid, left = gapfill.pca_fill(stable, face_idx, face_idx, min_len=spline_len, **pca_kw)
    else:
        left = _pca_left_after_spline(stable, face_idx, spline_len, max_len, p.min_donors)
    back = to_actor(stable, frame.pose)
    # frames without a head pose cannot be filled in the head frame
    x = work.x
    usable = ~np.isfinite(x).all(axis=2) & np.isfinite(back).all(axis=2)
    x[usable] = back[usable]
    by_spline &= usable
    by_pca &= usable
    work.method[by_spline] = Status.FILLED_SPLINE
    work.conf[by_spline] = _spline_confidence(by_spline, spline_len)[by_spline]
    work.method[by_pca] = Status.FILLED_PCA
    work.conf[by_pca] = (0.9 * np.exp(-np.nan_to_num(resid, nan=1.0) / 2.0))[by_pca]
    return left


def _head_pose(x: np.ndarray, lay: _Layout, p: CleanParams,
               frame: _Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The head pose from the head markers low-passed at ``head_cutoff_hz``: ``(pose, rms, cluster)``.

    The head is one rigid body moving slowly, and pose noise reaches the face multiplied by the
    lever arm. ``cluster`` holds the low-passed head markers (NaN elsewhere); without head
    markers the pose is the identity, the residual NaN and the cluster None.
    """
    head, rate = lay.head, lay.rate
    if not (head and lay.n_frames) or frame.reference is None:
        return np.tile(np.eye(4), (lay.n_frames, 1, 1)), np.full(lay.n_frames, np.nan), None
    head_x = filtering.lowpass(x[:, head], rate, min(p.head_cutoff_hz, 0.45 * rate), order=p.filter_order)
    nf = frame.neutral_frame
    ref = np.where(np.isfinite(head_x[nf]), head_x[nf], frame.reference)
    cluster = np.full_like(x, np.nan)
    cluster[:, head] = head_x
    pose, head_rms = head_poses(cluster, head, ref)
    return pose, head_rms, cluster


def _filter(x: np.ndarray, lay: _Layout, p: CleanParams, pose: np.ndarray,
            cluster: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, float]:
    """Zero-phase low-pass of the face in the head frame (of everything without head markers).

    Returns ``(face, actor-space markers, cut-off)``.
    """
    rate, face_idx = lay.rate, lay.face_idx
    work = to_head(x, pose) if cluster is not None else x
    cutoff = p.cutoff_hz
    if cutoff is None:
        cutoff = filtering.choose_cutoff(
            work[:, face_idx] if face_idx else work, rate, order=p.filter_order,
            method=p.cutoff_method, min_hz=p.cutoff_min_hz, max_hz=p.cutoff_max_hz,
        )
    face = _smooth(work, rate, cutoff, p) if lay.n_frames else work.copy()
    if cluster is None:
        return face, face.copy(), cutoff
    face[:, lay.head] = to_head(cluster, pose)[:, lay.head]
    actor = to_actor(face, pose)
    no_pose = ~np.isfinite(pose).all(axis=(1, 2))
    if no_pose.any():
        # frames without a head pose keep their markers, filtered in actor space
        actor[no_pose] = _smooth(x, rate, cutoff, p)[no_pose]
    return face, actor, cutoff


def _provenance(work: _Work, markers: np.ndarray, swapped: np.ndarray,
                spikes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every sample's status and confidence: fills as made, repairs, and what is still missing."""
    status = work.method.copy()
    conf = work.conf
    measured = status == Status.MEASURED
    conf[measured] = 1.0
    swap_kept = swapped & measured
    status[swap_kept] = Status.REPAIRED_SWAP
    conf[swap_kept] = 0.95
    spike_fixed = spikes & (status != Status.MISSING)
    status[spike_fixed] = Status.REPAIRED_SPIKE
    conf[spike_fixed] = np.minimum(conf[spike_fixed], 0.8)
    still = np.asarray(~np.isfinite(markers).all(axis=2))
    status[still] = Status.MISSING
    conf[still] = 0.0
    return status, conf


def _pca_left_after_spline(
    stable: np.ndarray, face_idx: list[int], spline_len: int, max_len: int, min_donors: int
) -> list[gapfill.GapInfo]:
    """Reasons for face gaps still open after PCA-then-spline (for the report)."""
    ok = np.isfinite(stable).all(axis=2)
    left = []
    for m in face_idx:
        for s, e in gapfill.gaps(ok[:, m]):
            if e - s <= max_len:
                donors = sum(ok[s:e, d].all() for d in face_idx if d != m)
                why = (f"{donors} donors < min_donors {min_donors}" if donors < min_donors
                       else "too few training frames for the PCA fill")
                left.append(gapfill.GapInfo(m, s, e, why))
    return left


def _smooth(x: np.ndarray, rate: float, cutoff: float, p: CleanParams) -> np.ndarray:
    """Butterworth low-pass, with the lower still cut-off blended in where markers rest."""
    filtered = filtering.lowpass(x, rate, cutoff, order=p.filter_order)
    if p.still_cutoff_hz is not None and p.still_cutoff_hz < cutoff:
        smooth = filtering.lowpass(x, rate, p.still_cutoff_hz, order=p.filter_order)
        filtered = filtering.still_blend(
            filtered, smooth, rate, speed_lo=p.still_speed_mm_s[0], speed_hi=p.still_speed_mm_s[1]
        )
    return filtered


def _spline_confidence(filled: np.ndarray, max_len: int) -> np.ndarray:
    """0.9 for a one-frame fill down to 0.5 at the longest spline gap."""
    conf = np.zeros(filled.shape)
    for m in np.flatnonzero(filled.any(axis=0)):
        for s, e in filtering.valid_runs(filled[:, m]):
            conf[s:e, m] = 0.9 - 0.4 * min((e - s) / max_len, 1.0)
    return conf


def _left_missing(still: np.ndarray, pca_left: list[gapfill.GapInfo], lay: _Layout) -> tuple[dict[str, Any], ...]:
    """Every gap still open, with why: ``{"label", "start", "stop", "reason"}``."""
    reasons = {(g.marker, g.start, g.stop): g.reason for g in pca_left}
    n_frames, max_len, head = still.shape[0], lay.max_len, set(lay.head)
    out = []
    for m in map(int, np.flatnonzero(still.any(axis=0))):
        for s, e in filtering.valid_runs(still[:, m]):
            length = e - s
            if (m, s, e) in reasons:
                why = reasons[(m, s, e)]
            elif length > max_len:
                why = f"longer than max_gap ({length} > {max_len} frames)"
            elif m in head:
                why = "head marker without 3 other head markers, too long for a spline"
            elif length == n_frames:
                why = "never measured"
            else:
                why = "at the take's edge, no donors" if (s == 0 or e == n_frames) else "no fill"
            out.append({"label": lay.labels[m], "start": s, "stop": e, "reason": why})
    return tuple(out)


# ---------------------------------------------------------------------------------------------
# the report


def _longest_gap(ok: np.ndarray) -> np.ndarray:
    out = np.zeros(ok.shape[1], dtype=int)
    for m in range(ok.shape[1]):
        runs = gapfill.gaps(ok[:, m])
        out[m] = max((e - s for s, e in runs), default=0)
    return out


def cleaning_report(raw_valid: np.ndarray, take: CleanTake) -> dict[str, Any]:
    """JSON-able report (the stage's ``report.json``): gap shares and longest gaps before and after,
    samples per status, repairs, cut-off, head fit, the gaps left missing.

    Parameters
    ----------
    raw_valid : (F, M) bool ndarray
        The raw take's validity (``RawTake.valid``).
    take : CleanTake
        :func:`clean_take`'s result.
    """
    after_ok = take.status != Status.MISSING
    rate = take.rate
    longest_before = _longest_gap(raw_valid)
    longest_after = _longest_gap(after_ok)
    per_marker = {
        label: {
            "gap_share_before": float(1.0 - raw_valid[:, m].mean()) if raw_valid.size else 0.0,
            "gap_share_after": float(1.0 - after_ok[:, m].mean()) if after_ok.size else 0.0,
            "longest_gap_before_s": float(longest_before[m] / rate),
            "longest_gap_after_s": float(longest_after[m] / rate),
        }
        for m, label in enumerate(take.labels)
    }
    counts = {code.label: int((take.status == code).sum()) for code in Status}
    head_rms = take.head_rms_mm if take.head_rms_mm is not None else np.full(take.status.shape[0], np.nan)
    rms = head_rms[np.isfinite(head_rms)]
    return {
        "frames": int(take.status.shape[0]),
        "markers": len(take.labels),
        "rate": rate,
        "gap_share_before": float(1.0 - raw_valid.mean()) if raw_valid.size else 0.0,
        "gap_share_after": float(1.0 - after_ok.mean()) if after_ok.size else 0.0,
        "longest_gap_before_s": float(longest_before.max(initial=0) / rate),
        "longest_gap_after_s": float(longest_after.max(initial=0) / rate),
        "samples_by_status": counts,
        "spikes": take.n_spikes,
        "swaps": take.n_swaps,
        "cutoff_hz": take.cutoff_hz,
        "neutral_frame": take.neutral_frame,
        "head_labels": list(take.head_labels),
        "head_fit_rms_mm": {
            "mean": float(np.sqrt(np.mean(rms**2))) if rms.size else None,
            "p95": float(np.percentile(rms, 95)) if rms.size else None,
            "max": float(rms.max()) if rms.size else None,
            "frames_without_pose": int(np.sum(~np.isfinite(take.head_pose).all(axis=(1, 2)))),
        },
        "left_missing": list(take.left_missing[:200]),
        "left_missing_count": len(take.left_missing),
        "per_marker": per_marker,
    }
