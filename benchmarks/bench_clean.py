# ruff: noqa: E402  (a script that prints its table; BLAS threads set before numpy loads)
"""Accuracy and speed of the CLEAN stage: gap filling against a plain cubic spline, jitter after
filtering, head-stabilisation residual, frames per second.

Sample corpus: takes from ``pipeline.synthetic.corpus.make_take`` (ground truth ``clean_markers``),
measured = truth + the generator's 0.15 mm noise, no gaps of its own. Real takes: Vicon.c3d and
Qualisys.c3d from ../shared/data/c3d, markers that are never missing, measured data as truth.
Gaps of 0.1, 0.5 and 1.0 s are cut into 1 to 3 markers at once (head: one marker, so that three
head markers remain for the rigid fill), during speech; RMSE (3-D, mm) over the removed samples.

    .venv/bin/python benchmarks/bench_clean.py [--takes 6]
"""

from __future__ import annotations

import argparse
import os
import time

# one BLAS thread, as in the engine's workers: on a shared machine OpenBLAS threads cost 5x
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
from pathlib import Path

import numpy as np

from pipeline.artifacts import RawTake
from pipeline.mocap import gapfill as _gapfill
from pipeline.mocap.cleaning import CleanParams, clean_take
from pipeline.mocap.markerset import FACE, HEAD, LABELS, LIPS
from pipeline.synthetic.corpus import PAPER_SENTENCES, make_take

GAPS_S = (0.1, 0.5, 1.0)
GROUPS = {
    "lips": [LABELS.index(x) for x in LIPS],
    "face": [LABELS.index(x) for x in FACE if x not in LIPS],
    "head": [LABELS.index(x) for x in HEAD],
}
METHODS = {
    "spline baseline": None,                                  # cubic spline, actor space, any length
    "stage": {},                                              # defaults: spline <= 0.2 s, PCA, rigid
    "pca": {"max_spline_gap_s": 0.01},                        # PCA for every face gap
}
DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "c3d"


def _cut(n_frames, groups, length, rng, spans, per_take=6, n_markers=None):
    """(F, M) bool gaps: ``per_take`` events of ``length`` frames, non-overlapping in time."""
    gaps = np.zeros((n_frames, n_markers or len(LABELS)), dtype=bool)
    events = []
    starts = []
    for k in range(per_take * 20):
        if len(events) == per_take:
            break
        lo, hi = spans[k % len(spans)]
        hi = min(hi, n_frames - 5) - length
        if hi <= lo:
            continue
        s = int(rng.integers(lo, hi))
        if any(abs(s - t) < length + 20 for t in starts):
            continue
        name = list(groups)[len(events) % len(groups)]
        n = 1 if name == "head" else 1 + len(events) % 3
        cols = rng.choice(groups[name], size=n, replace=False)
        gaps[s : s + length, cols] = True
        events.append((name, s, cols))
        starts.append(s)
    return gaps, events


def _run(method, measured, gaps, rate, head):
    x = measured.copy()
    x[gaps] = np.nan
    valid = ~gaps & np.isfinite(x).all(axis=2)
    if METHODS[method] is None:
        out, _ = _gapfill.spline_fill(x, x.shape[0])
        return out, None
    labels = LABELS if head else tuple(f"M{i}" for i in range(x.shape[1]))
    raw = RawTake(markers=x, valid=valid, analogs=np.zeros((0, 0)), audio=np.zeros(0, np.float32),
                  labels=labels, rate=rate, frames=x.shape[0])
    res = clean_take(raw, CleanParams.from_mapping(METHODS[method]), head_labels=HEAD if head else ())
    return res.markers, res


def _errors(out, truth, events, length):
    errs: dict[str, list[np.ndarray]] = {}
    for name, s, cols in events:
        d = out[s : s + length][:, cols] - truth[s : s + length][:, cols]
        errs.setdefault(name, []).append(np.sum(d**2, axis=-1).ravel())
    return errs


def bench_sample(n_takes: int, rng: np.random.Generator):
    table: dict[tuple[str, float, str], list[np.ndarray]] = {}
    jitter, face_jitter, head_rms, frames, seconds, cutoffs = [], [], [], 0, 0.0, []
    for k in range(n_takes):
        texts = [PAPER_SENTENCES[(k + j) % 10] for j in range(1 + k % 3)]
        take = make_take(texts, seed=0, take_index=k, offset_ms=0.0)
        truth = take["clean_markers"]
        measured = truth + np.random.default_rng(k).normal(0, 0.15, truth.shape)
        rate = 100.0
        spans = [(int(a * rate), int(b * rate)) for a, b in take["sentence_bounds"]]
        for gap_s in GAPS_S:
            length = round(gap_s * rate)
            gaps, events = _cut(truth.shape[0], GROUPS, length, rng, spans)
            for method in METHODS:
                t0 = time.perf_counter()
                out, res = _run(method, measured, gaps, rate, head=True)
                if method == "stage":
                    seconds += time.perf_counter() - t0
                    frames += truth.shape[0]
                    cutoffs.append(res.cutoff_hz)
                    head_rms.append(res.head_rms_mm[np.isfinite(res.head_rms_mm)])
                    still = _still(truth, rate)
                    dev = (res.markers - truth)[still & ~gaps]
                    jitter.append(dev.reshape(-1, 3))
                    face_truth = take["face_clean"]
                    face = _align_face(res.face, face_truth)
                    fstill = _still(face_truth, rate) & ~gaps
                    face_jitter.append((face - face_truth)[fstill].reshape(-1, 3))
                for name, e in _errors(out, truth, events, length).items():
                    table.setdefault((method, gap_s, name), []).extend(e)
    jit = np.concatenate(jitter)
    fjit = np.concatenate(face_jitter)
    raw_jit = 0.15
    return table, {
        "frames_per_s": frames / seconds,
        "cutoff_hz": (min(cutoffs), float(np.median(cutoffs)), max(cutoffs)),
        "jitter_rms_mm_per_axis": float(np.sqrt(np.mean(jit**2))),
        "jitter_raw_mm_per_axis": raw_jit,
        "still_samples": int(jit.shape[0]),
        "face_jitter_rms_mm_per_axis": float(np.sqrt(np.mean(fjit**2))),
        "face_still_samples": int(fjit.shape[0]),
        "head_rms_mm": float(np.sqrt(np.mean(np.concatenate(head_rms) ** 2))),
    }


def _align_face(face, face_truth):
    """Our head frame (the neutral pose) onto the generator's (between the ears): one rigid fit
    over every finite sample of the take."""
    ok = np.isfinite(face).all(axis=2)
    a, b = face[ok], face_truth[ok]
    rot, trans, _ = _gapfill.kabsch(a, b[None], np.ones((1, a.shape[0])))
    return face @ rot[0].T + trans[0]


def _still(truth, rate, speed_mm_s=2.0, min_s=0.2):
    """(F, M) samples of markers moving slower than ``speed_mm_s`` for at least ``min_s``."""
    speed = np.linalg.norm(np.gradient(truth, axis=0), axis=2) * rate
    slow = speed < speed_mm_s
    out = np.zeros_like(slow)
    n = round(min_s * rate)
    for m in range(slow.shape[1]):
        for s, e in _gapfill.gaps(~slow[:, m]):
            if e - s >= n:
                out[s:e, m] = True
    return out


def bench_real(rng: np.random.Generator):
    from pipeline.formats.c3d import read_c3d

    table: dict[tuple[str, str, float], list[np.ndarray]] = {}
    for name in ("Vicon.c3d", "Qualisys.c3d"):
        path = DATA / name
        if not path.exists():
            continue
        data = read_c3d(path)
        keep = data.valid.all(axis=0)
        truth = data.markers[:, keep]
        rate = data.rate
        groups = {"all": list(range(truth.shape[1]))}
        for gap_s in GAPS_S:
            length = round(gap_s * rate)
            if length * 1.5 > truth.shape[0]:
                continue
            for _ in range(3):
                gaps, events = _cut(truth.shape[0], groups, length, rng,
                                    [(10, truth.shape[0] - 10)], per_take=1,
                                    n_markers=truth.shape[1])
                for method in METHODS:
                    out, _ = _run(method, truth, gaps, rate, head=False)
                    for _, e in _errors(out, truth, events, length).items():
                        table.setdefault((name, method, gap_s), []).extend(e)
    return table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--takes", type=int, default=6)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    table, figures = bench_sample(args.takes, rng)
    print(f"sample corpus, {args.takes} takes: RMSE (mm, 3-D) over removed samples")
    print(f"{'gap s':>6} {'group':>5} " + " ".join(f"{m:>16}" for m in METHODS) + "  vs spline")
    verdicts = []
    for gap_s in GAPS_S:
        for group in GROUPS:
            rmse = {m: np.sqrt(np.mean(table[(m, gap_s, group)])) for m in METHODS}
            gain = 1 - rmse["stage"] / rmse["spline baseline"]
            print(f"{gap_s:>6} {group:>5} " + " ".join(f"{rmse[m]:>16.3f}" for m in METHODS)
                  + f"  {gain:+.0%}")
            if gap_s == 0.5 and group != "head":
                limit = 2.0 if group == "lips" else 1.0
                verdicts.append((f"0.5 s {group} RMSE <= {limit} mm", rmse["stage"] <= limit,
                                 f"{rmse['stage']:.3f} mm"))
                verdicts.append((f"0.5 s {group} >= 50% below spline", gain >= 0.5, f"{gain:.0%}"))
    print()
    print(f"frames/s (stage, incl. auto cut-off): {figures['frames_per_s']:.0f}")
    lo, med, hi = figures["cutoff_hz"]
    print(f"chosen cut-off Hz: min {lo} median {med} max {hi}")
    print(f"jitter on still segments (per axis RMS vs truth, {figures['still_samples']} samples): "
          f"{figures['jitter_rms_mm_per_axis']:.4f} mm (raw noise {figures['jitter_raw_mm_per_axis']} mm)")
    print(f"jitter of the head-stabilised face where it is still (per axis RMS vs truth, "
          f"{figures['face_still_samples']} samples): {figures['face_jitter_rms_mm_per_axis']:.4f} mm")
    print(f"head-fit residual RMS: {figures['head_rms_mm']:.4f} mm")
    verdicts.append(("jitter <= 0.05 mm", figures["jitter_rms_mm_per_axis"] <= 0.05,
                     f"{figures['jitter_rms_mm_per_axis']:.4f} mm"))
    verdicts.append(("face jitter (head frame) <= 0.05 mm",
                     figures["face_jitter_rms_mm_per_axis"] <= 0.05,
                     f"{figures['face_jitter_rms_mm_per_axis']:.4f} mm"))
    verdicts.append(("head residual <= 0.2 mm", figures["head_rms_mm"] <= 0.2,
                     f"{figures['head_rms_mm']:.4f} mm"))
    real = bench_real(rng)
    if real:
        print()
        print("real takes (gap-free markers, measured data as truth), RMSE mm")
        print(f"{'file':>13} {'gap s':>6} " + " ".join(f"{m:>16}" for m in METHODS))
        for name in sorted({k[0] for k in real}):
            for gap_s in GAPS_S:
                if (name, "stage", gap_s) not in real:
                    continue
                print(f"{name:>13} {gap_s:>6} " + " ".join(
                    f"{np.sqrt(np.mean(real[(name, m, gap_s)])):>16.3f}" for m in METHODS))
    print()
    print("targets")
    for what, ok, value in verdicts:
        print(f"  {'MET ' if ok else 'MISS'} {what}: {value}")


if __name__ == "__main__":
    main()
