"""CLEAN stage: swaps, spikes, gap filling, zero-phase filtering and head stabilisation.

Works in (F, M, 3) float64 millimetres with NaN where missing and a (F, M) bool validity mask.
Order of operations in :func:`clean_take`:

1. label swaps detected from jumps that two markers explain by trading places, un-swapped;
2. spikes (far from a running median and from a cubic through their neighbours) removed;
3. head markers: rigid-body fill from the other head markers, then short spline fill;
4. a provisional head pose from smoothed head markers (Kabsch against the neutral frame); the
   face markers go into the head frame;
5. face gaps, in the head frame: by default every gap up to ``max_gap_s`` from the other face
   markers (PCA regression, :mod:`pipeline.mocap.gapfill`), the marker's own spline for gaps up to
   ``max_spline_gap_s`` where donors are lacking (``short_gap_method``); without head markers
   short gaps go to the spline first;
6. the head pose of the head markers low-passed at ``head_cutoff_hz``;
7. zero-phase Butterworth low-pass of the face in the head frame (cut-off from the parameters or
   chosen from the data), with a lower cut-off blended in where a marker rests; the cleaned
   actor-space markers are ``head_pose @ face``.

Every sample carries a status code (the module constants below) and a confidence in [0, 1].
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from pipeline.engine.item import ItemContext
from pipeline.errors import InputError, StageError
from pipeline.formats.artifacts import load_npz, save_json, save_npz
from pipeline.mocap import filtering as _filtering
from pipeline.mocap import gapfill as _gapfill

__all__ = [
    "FILLED_PCA",
    "FILLED_RIGID",
    "FILLED_SPLINE",
    "MEASURED",
    "MISSING",
    "REPAIRED_SPIKE",
    "REPAIRED_SWAP",
    "STATUS_NAMES",
    "CleanParams",
    "CleanTake",
    "clean_take",
    "find_spikes",
    "fix_swaps",
    "head_poses",
    "report",
    "run_item",
]

MEASURED = 0
FILLED_SPLINE = 1
FILLED_PCA = 2
FILLED_RIGID = 3
REPAIRED_SPIKE = 4
REPAIRED_SWAP = 5
MISSING = 255
SHORT_GAP_METHODS = frozenset({"auto", "pca", "spline"})
_POSE_SMOOTH_HZ = 5.0  # head markers' low-pass for the provisional pose used while filling
STATUS_NAMES = {
    MEASURED: "measured",
    FILLED_SPLINE: "filled_spline",
    FILLED_PCA: "filled_pca",
    FILLED_RIGID: "filled_rigid",
    REPAIRED_SPIKE: "repaired_spike",
    REPAIRED_SWAP: "repaired_swap",
    MISSING: "missing",
}


@dataclass(frozen=True)
class CleanParams:
    """Parameters of :func:`clean_take` (the ``parameters`` of manifests/stages/clean.yaml)."""

    max_spline_gap_s: float = 0.2       # longest gap filled from the marker's own trajectory
    max_gap_s: float = 1.0              # longer gaps stay missing (spline and PCA)
    rigid_max_gap_s: float | None = None  # head markers: None = any length while 3 others seen
    spline_degree: int = 3              # 3 cubic or 5 quintic
    short_gap_method: str = "auto"      # pca: donors first, spline where donors lack | spline |
                                        # auto: pca with head stabilisation, spline without
    min_donors: int = 6                 # PCA fill needs this many donor markers over the gap
    pca_variance: float = 0.999         # share of donor variance kept in the regression
    pca_max_train: int = 3000           # training frames (evenly subsampled)
    pca_min_train: int = 50
    spike_k: float = 8.0                # robust sigmas (1.4826 MAD) above the median residual
    spike_min_mm: float = 2.0           # and at least this far from the running median
    spike_window: int = 7               # running-median window, frames (odd)
    swap_min_mm: float = 4.0            # a jump this large may be a swap
    swap_ratio: float = 0.3             # swapped cost below this share of the identity cost
    swap_window: int = 5                # compare with the last sample at most this many frames back
    cutoff_hz: float | None = None      # None: chosen per take from the data
    cutoff_method: str = "autocorr"     # autocorr | residual
    cutoff_min_hz: float = 3.0
    cutoff_max_hz: float = 20.0
    filter_order: int = 4
    head_cutoff_hz: float = 3.0         # head markers' low-pass for the head pose
    still_cutoff_hz: float | None = 3.0  # still markers get this cut-off (None: off)
    still_speed_mm_s: tuple[float, float] = (3.0, 6.0)  # still below, moving above (blend between)
    neutral_frame: int | None = None    # None: ctx.take["neutral_frame"] or automatic
    neutral_search_s: float = 2.0       # automatic neutral frame: lowest motion in this window
    head_labels: tuple[str, ...] | None = None  # None: the markerset's head labels

    @classmethod
    def from_dict(cls, params: Mapping[str, Any] | None) -> CleanParams:
        params = dict(params or {})
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(params) - names)
        if unknown:
            raise ValueError(f"params: unknown clean parameters {unknown}; known: {sorted(names)}")
        if "still_speed_mm_s" in params:
            params["still_speed_mm_s"] = tuple(params["still_speed_mm_s"])
        if params.get("head_labels") is not None:
            params["head_labels"] = tuple(params["head_labels"])
        out = cls(**params)
        if out.cutoff_method not in _filtering.CUTOFF_METHODS:
            raise ValueError(
                f"params.cutoff_method must be one of {sorted(_filtering.CUTOFF_METHODS)}, "
                f"got {out.cutoff_method!r}"
            )
        if out.short_gap_method not in SHORT_GAP_METHODS:
            raise ValueError(
                f"params.short_gap_method must be one of {sorted(SHORT_GAP_METHODS)}, "
                f"got {out.short_gap_method!r}"
            )
        lo, hi = out.still_speed_mm_s
        if not 0 <= lo < hi:
            raise ValueError(f"params.still_speed_mm_s must be [lo, hi] with 0 <= lo < hi, "
                             f"got {list(out.still_speed_mm_s)}")
        if out.spline_degree not in (3, 5):
            raise ValueError(f"params.spline_degree must be 3 or 5, got {out.spline_degree}")
        if not 0 < out.max_spline_gap_s <= out.max_gap_s:
            raise ValueError("params: need 0 < max_spline_gap_s <= max_gap_s")
        return out


@dataclass(frozen=True)
class CleanTake:
    """Result of :func:`clean_take`.

    markers : (F, M, 3) cleaned, actor space, NaN where still missing
    face : (F, M, 3) head-stabilised (``markers == head_pose @ face``)
    head_pose : (F, 4, 4) head transform per frame (identity without head markers, NaN where
        fewer than 3 head markers are known)
    status : (F, M) uint8 status codes; confidence : (F, M) float32 in [0, 1]
    """

    markers: np.ndarray
    face: np.ndarray
    head_pose: np.ndarray
    status: np.ndarray
    confidence: np.ndarray
    labels: tuple[str, ...]
    rate: float
    neutral_frame: int
    head_labels: tuple[str, ...]
    cutoff_hz: float
    head_rms_mm: np.ndarray        # (F,) head fit residual, NaN without a pose
    n_swaps: int
    n_spikes: int
    left_missing: tuple[dict[str, Any], ...]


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
        # re-evaluate on the current (partly un-swapped) data
        ok_t = np.isfinite(x[t]).all(axis=1)
        lastv = np.array([_last_before(ok, x, int(t), m, window) for m in range(n_markers)])
        have = ok_t & (lastv >= 0)
        if have.sum() < 2:
            continue
        prev = x[np.maximum(lastv, 0), np.arange(n_markers)]
        cur = x[t]
        step_t = np.where(have, np.linalg.norm(cur - prev, axis=1), 0.0)
        done: set[int] = set()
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
    swapped = perm != np.arange(n_markers)
    return x, swapped, n_swaps


def _last_before(ok: np.ndarray, x: np.ndarray, t: int, m: int, window: int) -> int:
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
# head


def head_poses(
    markers: np.ndarray, head: Sequence[int], reference: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rigid head pose of each frame against a reference head shape.

    Parameters
    ----------
    markers : (F, M, 3) ndarray
    head : sequence of K int
        Head marker indices.
    reference : (K, 3) ndarray
        Head marker positions in the head frame.

    Returns
    -------
    pose : (F, 4, 4) ndarray
        ``actor = pose @ head_frame``; NaN where fewer than 3 head markers are present.
    rms : (F,) ndarray
        Fit residual (mm), NaN without a pose.
    """
    pts = np.asarray(markers, dtype=float)[:, list(head)]
    ok = np.isfinite(pts).all(axis=2)
    rot, trans, rms = _gapfill.kabsch(reference, pts, ok.astype(float))
    pose = np.zeros((pts.shape[0], 4, 4))
    pose[:, :3, :3] = rot
    pose[:, :3, 3] = trans
    pose[:, 3, 3] = 1.0
    bad = ok.sum(axis=1) < 3
    pose[bad] = np.nan
    rms[bad] = np.nan
    return pose, rms


def _to_head(markers: np.ndarray, pose: np.ndarray) -> np.ndarray:
    rot, trans = pose[:, :3, :3], pose[:, :3, 3]
    return np.einsum("fji,fmj->fmi", rot, markers - trans[:, None])


def _to_actor(face: np.ndarray, pose: np.ndarray) -> np.ndarray:
    rot, trans = pose[:, :3, :3], pose[:, :3, 3]
    return np.einsum("fij,fmj->fmi", rot, face) + trans[:, None]


def _auto_neutral(stable: np.ndarray, rate: float, search_s: float) -> int:
    """Lowest-motion frame among the most complete frames of the first ``search_s`` seconds."""
    n_frames = stable.shape[0]
    if n_frames < 3:
        return 0
    ok = np.isfinite(stable).all(axis=2)
    span = max(min(n_frames, round(search_s * rate)), 1)
    step = np.linalg.norm(np.diff(stable, axis=0), axis=2)
    good = np.isfinite(step)
    n_good = good.sum(axis=1)
    speed = np.where(good, step, 0.0).sum(axis=1) / np.maximum(n_good, 1)
    speed[n_good == 0] = 1e6
    speed = np.concatenate([speed[:1], speed])
    smooth = ndimage.uniform_filter1d(speed, max(round(0.1 * rate), 1), mode="nearest")
    count = ok[:span].sum(axis=1)
    cand = np.flatnonzero(count == count.max())
    return int(cand[np.argmin(smooth[cand])])


# ---------------------------------------------------------------------------------------------
# the stage


def clean_take(
    markers: np.ndarray,
    valid: np.ndarray,
    labels: Sequence[str],
    rate: float,
    *,
    params: CleanParams | Mapping[str, Any] | None = None,
    head_labels: Sequence[str] = (),
    neutral_frame: int | None = None,
) -> CleanTake:
    """Clean one take.

    Parameters
    ----------
    markers : (F, M, 3) ndarray
        Raw positions in mm (values where ``valid`` is False are ignored).
    valid : (F, M) bool ndarray
        Sample measured.
    labels : sequence of M str
    rate : float
        Capture rate in Hz.
    params : CleanParams or dict
    head_labels : sequence of str
        Head markers (rigid cluster) present in ``labels``; empty: no head stabilisation.
        ``params.head_labels``, when set, takes precedence.
    neutral_frame : int, optional
        Frame of the neutral head pose; ``params.neutral_frame`` takes precedence; None: auto.

    Returns
    -------
    CleanTake

    Raises
    ------
    ValueError
        On shapes that do not match or head labels not in ``labels``.
    """
    p = params if isinstance(params, CleanParams) else CleanParams.from_dict(params)
    raw = np.asarray(markers, dtype=float)
    valid = np.asarray(valid, dtype=bool)
    labels = tuple(labels)
    if raw.ndim != 3 or raw.shape[2] != 3:
        raise ValueError(f"markers must have shape (F, M, 3), got {raw.shape}")
    n_frames, n_markers = raw.shape[:2]
    if valid.shape != (n_frames, n_markers):
        raise ValueError(f"valid must have shape {(n_frames, n_markers)}, got {valid.shape}")
    if len(labels) != n_markers:
        raise ValueError(f"labels must have {n_markers} entries, got {len(labels)}")
    if not rate > 0:
        raise ValueError(f"rate must be positive, got {rate}")
    head_labels = tuple(p.head_labels if p.head_labels is not None else head_labels)
    missing_heads = [h for h in head_labels if h not in labels]
    if missing_heads:
        raise ValueError(f"head_labels {missing_heads} are not in labels")
    if head_labels and len(head_labels) < 3:
        raise ValueError(f"head_labels needs at least 3 markers, got {len(head_labels)}")
    head = [labels.index(h) for h in head_labels]
    face_idx = [m for m in range(n_markers) if m not in head]
    neutral_frame = p.neutral_frame if p.neutral_frame is not None else neutral_frame
    if neutral_frame is not None and not 0 <= neutral_frame < max(n_frames, 1):
        raise ValueError(f"neutral_frame must be in [0, {n_frames}), got {neutral_frame}")

    valid = valid & np.isfinite(raw).all(axis=2)
    x = np.where(valid[..., None], raw, np.nan)
    spline_len = max(round(p.max_spline_gap_s * rate), 1)
    max_len = max(round(p.max_gap_s * rate), spline_len)
    rigid_len = None if p.rigid_max_gap_s is None else max(round(p.rigid_max_gap_s * rate), 1)

    # 1-2. swaps, spikes
    x, swapped, n_swaps = fix_swaps(
        x, min_mm=p.swap_min_mm, ratio=p.swap_ratio, window=p.swap_window, k=p.spike_k
    )
    spikes = find_spikes(x, k=p.spike_k, min_mm=p.spike_min_mm, window=p.spike_window)
    x[spikes] = np.nan
    method = np.full((n_frames, n_markers), MISSING, dtype=np.uint8)
    method[np.isfinite(x).all(axis=2)] = MEASURED
    conf = np.zeros((n_frames, n_markers))

    # 3. head markers
    head_ref = None
    if head:
        head_ref = _gapfill.rigid_reference(x[:, head])
        if head_ref is None:
            raise ValueError("head markers are never all present together: no rigid reference")
        x, filled, rms = _gapfill.rigid_fill(x, head, head_ref, max_len=rigid_len)
        method[filled] = FILLED_RIGID
        fit_conf = 0.95 * np.exp(-np.nan_to_num(rms, nan=1.0) / 1.0)
        conf[filled] = np.broadcast_to(fit_conf[:, None], filled.shape)[filled]
        x, filled = _gapfill.spline_fill(x, spline_len, degree=p.spline_degree, columns=head)
        method[filled] = FILLED_SPLINE
        conf[filled] = _spline_confidence(filled, spline_len)[filled]

    # 4. provisional pose (reference: the rigid shape placed at the neutral frame). It is only
    # the frame the gaps are filled in, so it comes from smoothed head markers: a pose jittering
    # with the marker noise would put a lever-arm jitter on the face and spoil the fills.
    if head and head_ref is not None:
        head_smooth = x.copy()
        head_smooth[:, head] = _filtering.lowpass(
            x[:, head], rate, min(_POSE_SMOOTH_HZ, 0.4 * rate), order=2
        )
        pose0, _ = head_poses(head_smooth, head, head_ref)
        stable = _to_head(x, pose0)
    else:
        pose0 = np.tile(np.eye(4), (n_frames, 1, 1))
        stable = x
    if neutral_frame is None:
        neutral_frame = _auto_neutral(stable[:, face_idx] if face_idx else stable, rate,
                                      p.neutral_search_s) if n_frames else 0
    if head:
        if not np.isfinite(pose0[neutral_frame]).all():
            ok_pose = np.flatnonzero(np.isfinite(pose0).all(axis=(1, 2)))
            if ok_pose.size == 0:
                raise ValueError("no frame has 3 head markers: cannot stabilise the head")
            neutral_frame = int(ok_pose[np.argmin(np.abs(ok_pose - neutral_frame))])
        ref = (head_ref @ pose0[neutral_frame, :3, :3].T) + pose0[neutral_frame, :3, 3]
        pose0, _ = head_poses(head_smooth, head, ref)
        stable = _to_head(x, pose0)

    # 5. face markers in the head frame
    left: list[_gapfill.GapInfo] = []
    if face_idx:
        pca_kw: dict[str, Any] = dict(
            max_len=max_len, min_donors=p.min_donors, variance=p.pca_variance,
            max_train=p.pca_max_train, min_train=p.pca_min_train,
        )
        by_pca = np.zeros((n_frames, n_markers), dtype=bool)
        resid = np.full((n_frames, n_markers), np.nan)
        short = p.short_gap_method
        if short == "auto":
            # in the head frame the other face markers predict a gap far better than the
            # marker's own past (benchmarks/bench_clean.py); in actor space of whole-body takes
            # the spline wins on short gaps
            short = "pca" if head else "spline"
        if short == "pca":
            # donors first for every gap; the spline only where donors are lacking
            stable, by_pca, resid, _ = _gapfill.pca_fill(stable, face_idx, face_idx, min_len=0,
                                                        **pca_kw)
        stable, by_spline = _gapfill.spline_fill(
            stable, spline_len, degree=p.spline_degree, columns=face_idx
        )
        if short == "spline":
            stable, by_pca, resid, left = _gapfill.pca_fill(
                stable, face_idx, face_idx, min_len=spline_len, **pca_kw
            )
        else:
            left = _pca_left_after_spline(stable, face_idx, spline_len, max_len, p.min_donors)
        back = _to_actor(stable, pose0)
        # frames without a head pose cannot be filled in the head frame
        usable = ~np.isfinite(x).all(axis=2) & np.isfinite(back).all(axis=2)
        x[usable] = back[usable]
        by_spline &= usable
        by_pca &= usable
        method[by_spline] = FILLED_SPLINE
        conf[by_spline] = _spline_confidence(by_spline, spline_len)[by_spline]
        method[by_pca] = FILLED_PCA
        conf[by_pca] = (0.9 * np.exp(-np.nan_to_num(resid, nan=1.0) / 2.0))[by_pca]

    # 6. head pose from the head markers low-passed at head_cutoff_hz: the head is one rigid
    # body moving slowly, and pose noise reaches the face multiplied by the lever arm
    if head and n_frames:
        head_cut = p.head_cutoff_hz
        head_x = _filtering.lowpass(x[:, head], rate, min(head_cut, 0.45 * rate),
                                    order=p.filter_order)
        ref = np.where(np.isfinite(head_x[neutral_frame]), head_x[neutral_frame], ref)
        cluster = np.full_like(x, np.nan)
        cluster[:, head] = head_x
        pose, head_rms = head_poses(cluster, head, ref)
        work = _to_head(x, pose)
    else:
        pose = np.tile(np.eye(4), (n_frames, 1, 1))
        head_rms = np.full(n_frames, np.nan)
        work = x

    # 7. zero-phase low-pass of the face in the head frame (of everything without head markers)
    cutoff = p.cutoff_hz
    if cutoff is None:
        cutoff = _filtering.choose_cutoff(
            work[:, face_idx] if face_idx else work, rate, order=p.filter_order,
            method=p.cutoff_method, min_hz=p.cutoff_min_hz, max_hz=p.cutoff_max_hz,
        )
    face = _smooth(work, rate, cutoff, p) if n_frames else work.copy()
    if head and n_frames:
        face[:, head] = _to_head(cluster, pose)[:, head]
        actor = _to_actor(face, pose)
        no_pose = ~np.isfinite(pose).all(axis=(1, 2))
        if no_pose.any():
            # frames without a head pose keep their markers, filtered in actor space
            actor[no_pose] = _smooth(x, rate, cutoff, p)[no_pose]
        x = actor
    else:
        x = face.copy()

    # provenance
    status = method.copy()
    measured = status == MEASURED
    conf[measured] = 1.0
    swap_kept = swapped & measured
    status[swap_kept] = REPAIRED_SWAP
    conf[swap_kept] = 0.95
    spike_fixed = spikes & (status != MISSING)
    status[spike_fixed] = REPAIRED_SPIKE
    conf[spike_fixed] = np.minimum(conf[spike_fixed], 0.8)
    still = np.asarray(~np.isfinite(x).all(axis=2))
    status[still] = MISSING
    conf[still] = 0.0
    left_missing = _left_missing(still, left, labels, spline_len, max_len, set(head))
    return CleanTake(
        markers=x,
        face=face,
        head_pose=pose,
        status=status,
        confidence=np.clip(conf, 0.0, 1.0).astype(np.float32),
        labels=labels,
        rate=float(rate),
        neutral_frame=int(neutral_frame),
        head_labels=head_labels,
        cutoff_hz=float(cutoff),
        head_rms_mm=head_rms,
        n_swaps=int(n_swaps),
        n_spikes=int(spikes.sum()),
        left_missing=left_missing,
    )


def _pca_left_after_spline(
    stable: np.ndarray, face_idx: list[int], spline_len: int, max_len: int, min_donors: int
) -> list[_gapfill.GapInfo]:
    """Reasons for face gaps still open after PCA-then-spline (for the report)."""
    ok = np.isfinite(stable).all(axis=2)
    left = []
    for m in face_idx:
        for s, e in _gapfill.gaps(ok[:, m]):
            if e - s <= max_len:
                donors = sum(ok[s:e, d].all() for d in face_idx if d != m)
                why = (f"{donors} donors < min_donors {min_donors}" if donors < min_donors
                       else "too few training frames for the PCA fill")
                left.append(_gapfill.GapInfo(m, s, e, why))
    return left


def _smooth(x: np.ndarray, rate: float, cutoff: float, p: CleanParams) -> np.ndarray:
    """Butterworth low-pass, with the lower still cut-off blended in where markers rest."""
    filtered = _filtering.lowpass(x, rate, cutoff, order=p.filter_order)
    if p.still_cutoff_hz is not None and p.still_cutoff_hz < cutoff:
        smooth = _filtering.lowpass(x, rate, p.still_cutoff_hz, order=p.filter_order)
        filtered = _filtering.still_blend(
            filtered, smooth, rate, speed_lo=p.still_speed_mm_s[0], speed_hi=p.still_speed_mm_s[1]
        )
    return filtered


def _spline_confidence(filled: np.ndarray, max_len: int) -> np.ndarray:
    """0.9 for a one-frame fill down to 0.5 at the longest spline gap."""
    conf = np.zeros(filled.shape)
    for m in np.flatnonzero(filled.any(axis=0)):
        for s, e in _filtering.valid_runs(filled[:, m]):
            conf[s:e, m] = 0.9 - 0.4 * min((e - s) / max_len, 1.0)
    return conf


def _left_missing(
    still: np.ndarray,
    pca_left: list[_gapfill.GapInfo],
    labels: tuple[str, ...],
    spline_len: int,
    max_len: int,
    head: set[int],
) -> tuple[dict[str, Any], ...]:
    reasons = {(g.marker, g.start, g.stop): g.reason for g in pca_left}
    n_frames = still.shape[0]
    out = []
    for m in map(int, np.flatnonzero(still.any(axis=0))):
        for s, e in _filtering.valid_runs(still[:, m]):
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
            out.append({"label": labels[m], "start": s, "stop": e, "reason": why})
    return tuple(out)


def _longest_gap(ok: np.ndarray) -> np.ndarray:
    out = np.zeros(ok.shape[1], dtype=int)
    for m in range(ok.shape[1]):
        runs = _gapfill.gaps(ok[:, m])
        out[m] = max((e - s for s, e in runs), default=0)
    return out


def report(raw_valid: np.ndarray, take: CleanTake) -> dict[str, Any]:
    """JSON-able report: gap shares and longest gaps before/after, fills, repairs, fit."""
    after_ok = take.status != MISSING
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
    counts = {name: int((take.status == code).sum()) for code, name in STATUS_NAMES.items()}
    rms = take.head_rms_mm[np.isfinite(take.head_rms_mm)]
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


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Engine entry point: ``raw/raw.npz`` -> ``clean.npz``, ``clean.c3d``, ``report.json``."""
    from pipeline.formats import c3d as c3d_io

    raw_path = Path(ctx.inputs["raw"]) / "raw.npz"
    take_id = (ctx.take or {}).get("id")
    # errors name the take's C3D (the file a user can open), and raw.npz in the message
    source = (ctx.take or {}).get("c3d") or raw_path
    try:
        arrays, meta = load_npz(raw_path)
        markers, valid = arrays["markers"], arrays["valid"]
        labels, rate = list(meta["labels"]), float(meta["rate"])
    except (OSError, KeyError, ValueError) as exc:
        raise InputError(
            source, f"cannot read the ingested take {raw_path}: {exc}", take=take_id
        ) from exc
    params = dict(ctx.params)
    head_labels = params.pop("head_labels", None)
    if head_labels is None:
        head_labels = list(ctx.markerset.get("head", ()))
    head_labels = [h for h in head_labels if h in labels]
    neutral = params.get("neutral_frame")
    if neutral is None and ctx.take:
        neutral = ctx.take.get("neutral_frame")
    params["neutral_frame"] = neutral
    try:
        result = clean_take(markers, valid, labels, rate, params=params, head_labels=head_labels)
    except ValueError as exc:
        raise StageError(
            ctx.stage, ctx.item, f"cleaning {raw_path}: {exc}", file=source
        ) from exc
    rep = report(np.asarray(valid, dtype=bool), result)
    if take_id:
        rep["take"] = take_id
    out = ctx.out_dir
    save_npz(out / "clean.npz", _npz_meta(result), **_npz_arrays(result))
    # In a child process: ezc3d's writer leaks ~1.5 MB per file, and a worker cleans many takes.
    c3d_io.write_c3d_isolated(
        out / "clean.c3d", result.markers, list(result.labels), result.rate, units="mm",
        status=result.status,
    )
    save_json(out / "report.json", rep)
    return {
        "frames": rep["frames"],
        "gap_share_before": rep["gap_share_before"],
        "gap_share_after": rep["gap_share_after"],
        "spikes": rep["spikes"],
        "swaps": rep["swaps"],
        "cutoff_hz": rep["cutoff_hz"],
        "head_fit_rms_mm": rep["head_fit_rms_mm"]["mean"],
    }


def _npz_arrays(take: CleanTake) -> dict[str, np.ndarray]:
    return {
        "markers": take.markers,
        "face": take.face,
        "head_pose": take.head_pose,
        "status": take.status,
        "confidence": take.confidence,
    }


def _npz_meta(take: CleanTake) -> dict[str, Any]:
    return {
        "labels": list(take.labels),
        "rate": take.rate,
        "neutral_frame": take.neutral_frame,
        "head_labels": list(take.head_labels),
        "cutoff_hz": take.cutoff_hz,
    }
