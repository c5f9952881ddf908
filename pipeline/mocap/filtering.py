"""Zero-phase low-pass filtering of marker trajectories with missing samples, in (F, M, 3) form.

Each contiguous run of finite samples of a marker is filtered on its own with a Butterworth
low-pass in second-order sections run forward and backward (``scipy.signal.sosfiltfilt``), so a
missing sample never spreads NaN into its neighbours. Runs too short for the default padding
are padded as far as they allow; runs shorter than ``_MIN_RUN`` samples are left as they are.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage, signal

__all__ = ["CUTOFF_METHODS", "choose_cutoff", "lowpass", "still_blend", "valid_runs"]

CUTOFF_METHODS = frozenset({"autocorr", "residual"})
_MIN_RUN = 4


def valid_runs(ok: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous ``True`` runs of a (F,) mask as ``(start, stop)`` pairs (stop exclusive)."""
    ok = np.asarray(ok, dtype=bool)
    edges = np.diff(np.concatenate(([0], ok.view(np.int8), [0])))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1)
    return list(zip(starts.tolist(), stops.tolist(), strict=True))


def _sos(cutoff_hz: float, rate: float, order: int) -> np.ndarray:
    nyquist = 0.5 * rate
    if not 0 < cutoff_hz < nyquist:
        raise ValueError(f"cutoff_hz must be in (0, {nyquist}) for rate {rate}, got {cutoff_hz}")
    return signal.butter(order, cutoff_hz, btype="low", fs=rate, output="sos")


def _filt(x: np.ndarray, sos: np.ndarray, memory: int = 0) -> np.ndarray:
    """sosfiltfilt along axis 0 with odd padding about a line fitted to each end.

    scipy's odd padding reflects about the end sample itself, which pins the filtered end to
    that (noisy) sample; reflecting about a least-squares line through the end samples keeps
    the end's slope without keeping its noise. The padding covers the filter's ``memory``
    (samples, 4 rate / cut-off) so that its start-up transient dies out before the data;
    short runs get what they have.
    """
    n = x.shape[0]
    pad = min(max(3 * (2 * len(sos) + 1), memory), n - 1)
    if pad < 1:
        return x.copy()
    fit = min(n, 3 * (2 * len(sos) + 1))
    t = np.arange(fit, dtype=float)
    design = np.stack([np.ones(fit), t - t.mean()], axis=1)
    pinv = np.linalg.pinv(design)
    flat = x.reshape(n, -1)
    head = pinv @ flat[:fit]
    tail = pinv @ flat[n - fit :]
    start = head[0] - head[1] * t.mean()
    stop = tail[0] + tail[1] * (fit - 1 - t.mean())
    left = 2 * start - flat[pad:0:-1]
    right = 2 * stop - flat[n - 2 : n - 2 - pad : -1]
    ext = np.concatenate([left, flat, right])
    out = signal.sosfiltfilt(sos, ext, axis=0, padtype=None)
    return out[pad : pad + n].reshape(x.shape)


def lowpass(markers: np.ndarray, rate: float, cutoff_hz: float, *, order: int = 4) -> np.ndarray:
    """Zero-phase Butterworth low-pass of every finite run of every marker.

    Parameters
    ----------
    markers : (F, M, 3) ndarray
        Positions, NaN where missing.
    rate : float
        Sample rate in Hz.
    cutoff_hz : float
        -3 dB cut-off of the single pass (the forward-backward pass is -6 dB there).
    order : int
        Butterworth order of the single pass.

    Returns
    -------
    (F, M, 3) ndarray
        Filtered positions, NaN exactly where ``markers`` was NaN.
    """
    markers = np.asarray(markers, dtype=float)
    if markers.ndim != 3 or markers.shape[2] != 3:
        raise ValueError(f"markers must have shape (F, M, 3), got {markers.shape}")
    sos = _sos(cutoff_hz, rate, order)
    memory = round(4.0 * rate / cutoff_hz)
    out = markers.copy()
    ok = np.isfinite(markers).all(axis=2)
    full = ok.all(axis=0)
    if full.any() and markers.shape[0] >= _MIN_RUN:
        # markers with no gap at all go through one vectorised call
        out[:, full] = _filt(markers[:, full], sos, memory)
    for m in np.flatnonzero(~full):
        for start, stop in valid_runs(ok[:, m]):
            if stop - start >= _MIN_RUN:
                out[start:stop, m] = _filt(markers[start:stop, m], sos, memory)
    out[~ok] = np.nan
    return out


def _longest_block(markers: np.ndarray, max_frames: int) -> np.ndarray:
    """The longest stretch of frames where the most markers are complete, as (N, 3K)."""
    ok = np.isfinite(markers).all(axis=2)
    best = np.zeros((0, 0))
    for m in range(markers.shape[1]):
        for start, stop in valid_runs(ok[:, m]):
            if stop - start > best.shape[0]:
                cols = ok[start:stop].all(axis=0)
                best = markers[start:stop, cols].reshape(stop - start, -1)
    if best.shape[0] > max_frames:
        mid = best.shape[0] // 2
        best = best[mid - max_frames // 2 : mid - max_frames // 2 + max_frames]
    return best


def choose_cutoff(
    markers: np.ndarray,
    rate: float,
    *,
    order: int = 4,
    method: str = "autocorr",
    min_hz: float = 2.0,
    max_hz: float = 20.0,
    step_hz: float = 1.0,
    max_lag: int = 10,
    max_frames: int = 2000,
) -> float:
    """Choose a low-pass cut-off for a take from its data.

    ``"autocorr"`` (after Challis 1999): the cut-off whose residual ``x - lowpass(x)`` is closest
    to white noise, judged by the sum of squared normalised autocorrelations at lags
    1..``max_lag``, pooled over all coordinates. ``"residual"`` (Winter's residual analysis):
    the lowest cut-off where the RMS residual falls to the noise level, estimated by the
    intercept of a line fitted to the residual over the upper third of the candidates.

    Parameters
    ----------
    markers : (F, M, 3) ndarray
        Positions, NaN where missing; the longest complete stretch is analysed.
    rate : float
        Sample rate in Hz.

    Returns
    -------
    float
        The chosen cut-off in Hz (``max_hz`` clipped below Nyquist when the take is too short).
    """
    if method not in CUTOFF_METHODS:
        raise ValueError(f"method must be one of {sorted(CUTOFF_METHODS)}, got {method!r}")
    max_hz = min(max_hz, 0.45 * rate)
    block = _longest_block(np.asarray(markers, dtype=float), max_frames)
    block = block[:, (block != block[:1]).any(axis=0)]  # a coordinate that never moves: no say
    if block.shape[0] < 4 * max_lag or block.shape[1] == 0 or max_hz <= min_hz:
        return float(max_hz)
    block = block - block.mean(axis=0)
    candidates = np.arange(min_hz, max_hz + 1e-9, step_hz)
    scores = np.empty(candidates.size)
    for k, fc in enumerate(candidates):
        res = block - _filt(block, _sos(fc, rate, order))
        if method == "residual":
            scores[k] = np.sqrt(np.mean(res**2))
            continue
        res = res - res.mean(axis=0)
        var = (res**2).sum(axis=0)
        var[var == 0] = np.inf
        acf = np.stack([(res[lag:] * res[:-lag]).sum(axis=0) / var for lag in range(1, max_lag + 1)])
        scores[k] = np.mean(np.sum(acf**2, axis=0))
    if method == "autocorr":
        return float(candidates[int(np.argmin(scores))])
    tail = candidates >= candidates[0] + 2 * (candidates[-1] - candidates[0]) / 3
    tail[-2:] = True  # a line needs two points (a range of 2 or 3 candidates has one)
    _, intercept = np.polyfit(candidates[tail], scores[tail], 1)
    below = np.flatnonzero(scores <= max(intercept, 0.0))
    return float(candidates[below[0]] if below.size else candidates[-1])


def still_blend(
    filtered: np.ndarray,
    smooth: np.ndarray,
    rate: float,
    *,
    speed_lo: float = 3.0,
    speed_hi: float = 6.0,
    hold_s: float = 0.1,
) -> np.ndarray:
    """Use the more strongly smoothed trajectory where a marker is still.

    The weight of ``filtered`` rises from 0 to 1 as the speed of ``smooth`` goes from
    ``speed_lo`` to ``speed_hi`` (mm/s); it is then held at its local maximum for ``hold_s``
    either side, so a movement and its onset always get the ordinary filter.

    Parameters
    ----------
    filtered, smooth : (F, M, 3) ndarray
        The ordinary low-pass and a lower-cut-off low-pass of the same samples (NaN alike).
    rate : float
        Sample rate in Hz.

    Returns
    -------
    (F, M, 3) ndarray
    """
    if smooth.shape[0] < 3:
        return filtered
    speed = np.linalg.norm(np.gradient(smooth, axis=0), axis=2) * rate
    weight = np.clip((np.nan_to_num(speed, nan=np.inf) - speed_lo) / (speed_hi - speed_lo), 0, 1)
    hold = max(round(hold_s * rate), 1)
    weight = ndimage.maximum_filter1d(weight, 2 * hold + 1, axis=0, mode="nearest")
    weight = ndimage.uniform_filter1d(weight, hold, axis=0, mode="nearest")
    return smooth + weight[..., None] * (filtered - smooth)
