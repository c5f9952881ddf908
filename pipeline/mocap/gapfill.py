"""Gap filling of marker trajectories in (F, M, 3) form, NaN where missing.

Three fillers, each writing into a copy and returning the mask of samples it filled:

- :func:`spline_fill` — interior gaps up to a length, from the marker's own trajectory
  (an interpolating cubic or quintic spline through all its finite samples);
- :func:`pca_fill` — long gaps from the correlated motion of donor markers: a PCA-truncated
  linear regression of the missing marker on the donors, trained on every frame where both are
  present (the intercorrelation idea of Gløersen & Federolf 2016, as the best linear predictor
  rather than a reconstruction in PC space), followed by a gap-edge correction that removes the
  offset between prediction and measurement at both ends with a linear ramp;
- :func:`rigid_fill` — a marker of a rigid cluster (the head) from the cluster's other markers
  by a weighted Kabsch fit of the cluster's reference shape.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import interpolate

from pipeline.mocap.filtering import valid_runs

__all__ = ["GapInfo", "gaps", "kabsch", "pca_fill", "rigid_fill", "rigid_reference", "spline_fill"]


@dataclass(frozen=True)
class GapInfo:
    """A gap that was left missing, and why."""

    marker: int
    start: int
    stop: int
    reason: str


def gaps(ok: np.ndarray) -> list[tuple[int, int]]:
    """Runs of ``False`` in a (F,) mask as ``(start, stop)`` pairs."""
    return valid_runs(~np.asarray(ok, dtype=bool))


def spline_fill(
    markers: np.ndarray,
    max_len: int,
    *,
    degree: int = 3,
    columns: Sequence[int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Fill interior gaps of at most ``max_len`` frames with an interpolating spline.

    Parameters
    ----------
    markers : (F, M, 3) ndarray
        NaN where missing.
    max_len : int
        Longest gap (frames) to fill; gaps touching the first or last frame are never filled.
    degree : int
        3 (cubic, not-a-knot) or 5 (quintic).
    columns : sequence of int, optional
        Markers to fill (default all).

    Returns
    -------
    filled_markers : (F, M, 3) ndarray
    filled : (F, M) bool
        Samples that were filled.
    """
    if degree not in (3, 5):
        raise ValueError(f"degree must be 3 or 5, got {degree}")
    out = np.array(markers, dtype=float)
    n_frames = out.shape[0]
    ok = np.isfinite(out).all(axis=2)
    filled = np.zeros(ok.shape, dtype=bool)
    cols = range(out.shape[1]) if columns is None else columns
    for m in cols:
        todo = [
            (s, e) for s, e in gaps(ok[:, m]) if s > 0 and e < n_frames and e - s <= max_len
        ]
        t = np.flatnonzero(ok[:, m])
        if not todo or t.size < degree + 1:
            continue
        idx = np.concatenate([np.arange(s, e) for s, e in todo])
        if degree == 3:
            spline = interpolate.CubicSpline(t, out[t, m], axis=0)
        else:
            spline = interpolate.make_interp_spline(t, out[t, m], k=degree, axis=0)
        out[idx, m] = spline(idx)
        filled[idx, m] = True
    return out, filled


def kabsch(
    reference: np.ndarray, points: np.ndarray, weights: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame weighted rigid fit (rotation + translation, no scale) of a reference shape.

    Parameters
    ----------
    reference : (K, 3) ndarray
        The rigid shape.
    points : (F, K, 3) ndarray
        Observed positions (NaN allowed where the weight is 0).
    weights : (F, K) ndarray
        Non-negative weights, 0 for missing points; frames need 3 non-collinear points.

    Returns
    -------
    rotation : (F, 3, 3) ndarray
    translation : (F, 3) ndarray
        ``points ≈ reference @ rotation.T + translation`` per frame.
    rms : (F,) ndarray
        Weighted RMS fit residual (NaN where the total weight is 0).
    """
    w = np.asarray(weights, dtype=float)
    p = np.where(w[..., None] > 0, points, 0.0)
    total = w.sum(axis=1)
    safe = np.where(total > 0, total, 1.0)
    c_ref = np.einsum("fk,ki->fi", w, reference) / safe[:, None]
    c_pts = np.einsum("fk,fki->fi", w, p) / safe[:, None]
    a = reference[None] - c_ref[:, None]
    b = p - c_pts[:, None]
    cov = np.einsum("fk,fki,fkj->fij", w, a, b)
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(np.matmul(vt.transpose(0, 2, 1), u.transpose(0, 2, 1))))
    d[d == 0] = 1.0
    u[:, :, 2] *= d[:, None]
    rotation = np.matmul(vt.transpose(0, 2, 1), u.transpose(0, 2, 1))
    translation = c_pts - np.einsum("fij,fj->fi", rotation, c_ref)
    fitted = np.einsum("fij,kj->fki", rotation, reference) + translation[:, None]
    err = np.sum(w * np.sum((fitted - p) ** 2, axis=2), axis=1)
    rms = np.where(total > 0, np.sqrt(err / safe), np.nan)
    return rotation, translation, rms


def rigid_reference(cluster: np.ndarray) -> np.ndarray | None:
    """Mean rigid shape (K, 3) of a cluster (F, K, 3) over its complete frames, or None.

    Every complete frame is aligned to the first one and averaged (one Procrustes pass),
    which averages out marker noise.
    """
    complete = np.isfinite(cluster).all(axis=(1, 2))
    if not complete.any():
        return None
    frames = cluster[complete]
    if frames.shape[0] > 2000:
        frames = frames[np.linspace(0, frames.shape[0] - 1, 2000).astype(int)]
    first = frames[0]
    rot, trans, _ = kabsch(first, frames, np.ones(frames.shape[:2]))
    # invert each frame's fit to bring it onto the first frame
    back = np.einsum("fji,fkj->fki", rot, frames - trans[:, None])
    return back.mean(axis=0)


def rigid_fill(
    markers: np.ndarray,
    cluster: Sequence[int],
    reference: np.ndarray,
    *,
    max_len: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fill missing members of a rigid cluster from the members present (at least 3).

    Parameters
    ----------
    markers : (F, M, 3) ndarray
    cluster : sequence of K int
        Marker indices of the rigid cluster.
    reference : (K, 3) ndarray
        The cluster's rigid shape (:func:`rigid_reference`).
    max_len : int, optional
        Longest gap to fill (None: any length).

    Returns
    -------
    filled_markers : (F, M, 3) ndarray
    filled : (F, M) bool
    rms : (F,) ndarray
        Fit residual of the present members on filled frames (NaN elsewhere).
    """
    out = np.array(markers, dtype=float)
    cluster = list(cluster)
    pts = out[:, cluster]
    ok = np.isfinite(pts).all(axis=2)
    fillable = ~ok & (ok.sum(axis=1) >= 3)[:, None]
    if max_len is not None:
        for k in range(len(cluster)):
            for s, e in gaps(ok[:, k]):
                if e - s > max_len:
                    fillable[s:e, k] = False
    frames = np.flatnonzero(fillable.any(axis=1))
    filled = np.zeros(out.shape[:2], dtype=bool)
    rms_all = np.full(out.shape[0], np.nan)
    if frames.size == 0:
        return out, filled, rms_all
    rot, trans, rms = kabsch(reference, pts[frames], ok[frames].astype(float))
    fitted = np.einsum("fij,kj->fki", rot, reference) + trans[:, None]
    sub = pts[frames]
    mask = fillable[frames]
    sub[mask] = fitted[mask]
    pts[frames] = sub
    out[:, cluster] = pts
    filled[:, cluster] = fillable
    rms_all[frames] = rms
    return out, filled, rms_all


def pca_fill(
    markers: np.ndarray,
    targets: Sequence[int],
    donors: Sequence[int],
    *,
    min_len: int,
    max_len: int,
    min_donors: int = 3,
    variance: float = 0.999,
    max_train: int = 3000,
    min_train: int = 50,
    edge_frames: int = 3,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[GapInfo]]:
    """Fill gaps longer than ``min_len`` and at most ``max_len`` frames from donor markers.

    For each gap of a target marker, the donors are the markers of ``donors`` present over the
    whole gap. The target's coordinates are regressed on the donors' (centred, truncated to the
    principal components holding ``variance`` of the donor variance) over every frame where the
    target and all those donors are present (evenly subsampled to ``max_train``); the prediction
    in the gap is then shifted so that it meets the measured trajectory at both ends.

    Parameters
    ----------
    markers : (F, M, 3) ndarray
        NaN where missing.
    targets, donors : sequence of int
        Markers to fill, markers that may serve as donors.

    Returns
    -------
    filled_markers : (F, M, 3) ndarray
    filled : (F, M) bool
    residual : (F, M) ndarray
        Training RMS residual (mm) of the regression used for each filled sample, NaN elsewhere.
    left : list of GapInfo
        Gaps in range that could not be filled, with the reason.
    """
    src = np.asarray(markers, dtype=float)
    out = src.copy()
    n_frames = src.shape[0]
    ok = np.isfinite(src).all(axis=2)
    filled = np.zeros(ok.shape, dtype=bool)
    residual = np.full(ok.shape, np.nan)
    left: list[GapInfo] = []
    donors = list(donors)
    cache: dict[tuple[int, tuple[int, ...]], tuple | None] = {}
    for m in targets:
        for s, e in gaps(ok[:, m]):
            if not min_len < e - s <= max_len:
                continue
            use = tuple(d for d in donors if d != m and ok[s:e, d].all())
            if len(use) < min_donors:
                left.append(GapInfo(m, s, e, f"{len(use)} donors < min_donors {min_donors}"))
                continue
            key = (m, use)
            if key not in cache:
                cache[key] = _fit(src, ok, m, list(use), variance, max_train, min_train)
            model = cache[key]
            if model is None:
                left.append(GapInfo(m, s, e, f"fewer than {min_train} training frames"))
                continue
            mean_x, mean_y, coef, rms = model
            lo, hi = max(s - edge_frames, 0), min(e + edge_frames, n_frames)
            window = np.arange(lo, hi)
            xd = src[lo:hi][:, list(use)].reshape(hi - lo, -1)
            pred = (xd - mean_x) @ coef + mean_y
            offset = np.zeros((hi - lo, 3))
            pre = (window < s) & ok[lo:hi, m] & np.isfinite(xd).all(axis=1)
            post = (window >= e) & ok[lo:hi, m] & np.isfinite(xd).all(axis=1)
            d0 = (src[lo:hi, m][pre] - pred[pre]).mean(axis=0) if pre.any() else None
            d1 = (src[lo:hi, m][post] - pred[post]).mean(axis=0) if post.any() else None
            inside = (window >= s) & (window < e)
            if d0 is not None and d1 is not None:
                frac = ((window[inside] - s + 1) / (e - s + 1))[:, None]
                offset[inside] = d0 + (d1 - d0) * frac
            elif d0 is not None or d1 is not None:
                offset[inside] = d0 if d0 is not None else d1
            out[s:e, m] = (pred + offset)[inside]
            filled[s:e, m] = True
            residual[s:e, m] = rms
    return out, filled, residual, left


def _fit(
    src: np.ndarray,
    ok: np.ndarray,
    target: int,
    donors: list[int],
    variance: float,
    max_train: int,
    min_train: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
    rows = np.flatnonzero(ok[:, target] & ok[:, donors].all(axis=1))
    if rows.size < min_train:
        return None
    if rows.size > max_train:
        rows = rows[np.linspace(0, rows.size - 1, max_train).astype(int)]
    x = src[rows][:, donors].reshape(rows.size, -1)
    y = src[rows, target]
    mean_x, mean_y = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mean_x, y - mean_y
    # principal components of the donors from their covariance (cheaper than an SVD of x)
    evals, evecs = np.linalg.eigh(xc.T @ xc)
    evals, evecs = evals[::-1], evecs[:, ::-1]
    evals = np.clip(evals, 0.0, None)
    energy = np.cumsum(evals) / max(float(evals.sum()), 1e-300)
    rank = int(np.searchsorted(energy, variance) + 1)
    rank = min(rank, int(np.sum(evals > evals[0] * 1e-12)), rows.size - 1)
    v = evecs[:, :rank]
    coef = v @ ((v.T @ (xc.T @ yc)) / evals[:rank, None])
    rms = float(np.sqrt(np.mean(np.sum((yc - xc @ coef) ** 2, axis=1))))
    return mean_x, mean_y, coef, rms
