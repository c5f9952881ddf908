
"""Accuracy of the align stage on real speech and on generated takes.

Real speech (``shared/data/speech``, see its README): each recording's mouth weights drive the
marker layout (pipeline.synthetic.speech_takes) with speech-unrelated jaw, lip and head motion,
marker noise and gaps; one-sentence windows (2-3 s) are cut from it, the WAV shifted by known
amounts between -400 and +400 ms (not whole frames) with room noise in the pauses, at the
recording's own 30 Hz and at 100 Hz. The truth is the shift plus the window's own motion-to-sound
lag: the window unshifted, at 100 Hz, without nuisance, when that estimate is confident and within
100 ms of the whole recording's (1114_2_01 was corrected by hand, and some of its windows lag by
50-80 ms), else the whole recording's. Printed: offset error median / p95 / worst, share within
20 ms, estimates more than 40 ms off and how many of them went without the sync_uncertain flag.
``--calibrate`` fits the confidence model (pipeline.mocap.sync.CONFIDENCE_MODEL) to the cases'
evidence and prints it with a leave-one-recording-out check.

Two corpora with known truth: short takes (1-3 sentences) with offsets spread over -500..+500 ms
and no drift, and long takes (16 sentences, about a minute) with clock drift. Every take goes the
whole way: C3D and WAV files -> read_c3d -> clean_take -> align_take (pipeline.cli.align).

Prints per corpus: offset error (ms), drift error (ppm), sentence boundary error (ms, speech
start and end against the truth's sentence bounds: the first phoneme's start, a stop's silent
closure included, and the last phoneme's end, a final glottal stop included), the share of offsets within 5 ms and of
boundaries within 30 ms, wrongly assigned sentences and failed takes.

    .venv/bin/python benchmarks/bench_align.py [--quick] [--real-only] [--calibrate] [--out DIR]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.cli.align import align_files  # noqa: E402
from pipeline.errors import InputError  # noqa: E402
from pipeline.formats.artifacts import load_npz  # noqa: E402
from pipeline.mocap import markerset  # noqa: E402
from pipeline.mocap.alignment import SYNC_UNCERTAIN, AlignParams, TakeScript, align_take  # noqa: E402
from pipeline.mocap.cleaning import CleanParams, clean_take  # noqa: E402
from pipeline.synthetic.corpus import generate_corpus  # noqa: E402
from pipeline.synthetic.speech_takes import Recording, load_facegood, make_speech_take, speech_share  # noqa: E402

SPEECH = ROOT.parent / "shared" / "data" / "speech"
SHIFTS_MS = (-400.0, -250.0, -90.0, 0.0, 130.0, 310.0, 400.0)


def real_recordings(folder: Path = SPEECH) -> list[Recording]:
    """The FACEGOOD recordings of shared/data/speech (none when the folder is absent)."""
    return [load_facegood(npz, npz.with_suffix(".wav")) for npz in sorted(folder.glob("*.npz"))]


def real_cases(recs: list[Recording], *, windows: int, seed: int = 0, rates: tuple[float, ...] = (30.0, 100.0),
               duration_s: tuple[float, float] = (2.0, 3.0)) -> list[dict]:
    """One-sentence windows with speech in at least 40 % of them, every shift at every rate."""
    rng = np.random.default_rng(seed)
    out: list[dict] = []
    for ri, rec in enumerate(recs):
        found = 0
        while found < windows:
            d = float(rng.uniform(*duration_s))
            t0 = float(rng.uniform(0.5, rec.duration_s - d - 0.5))
            if speech_share(rec, t0, t0 + d) < 0.4:
                continue
            found += 1
            for shift in SHIFTS_MS:
                jitter = float(rng.uniform(-7.0, 7.0))
                out.extend(dict(rec=ri, t0=t0, dur=d, shift=shift + jitter, rate=rate,
                                seed=int(rng.integers(1 << 30)), nuisance=1.0) for rate in rates)
    return out


def align_case(rec: Recording, case: dict, params: AlignParams):
    """clean_take + align_take on one generated real-speech take (None when alignment refuses)."""
    take = make_speech_take(rec, start_s=case["t0"], duration_s=case["dur"], offset_ms=case["shift"],
                            rate=case["rate"], seed=case["seed"], nuisance_mm=case["nuisance"])
    raw = take.raw_take()
    clean = clean_take(raw, CleanParams(head_labels=tuple(markerset.HEAD)))
    for script in (TakeScript(), TakeScript(ranges=((0.0, case["dur"]),))):
        try:   # a window whose speech does not segment still gives its offset
            return align_take(clean, raw, params, script=script, source=rec.name).alignment
        except InputError:
            continue
    return None


def evaluate_real(recs: list[Recording], cases: list[dict], params: AlignParams) -> list[dict]:
    """Each case's error against its truth, flags and evidence."""
    whole = [align_case(rec, dict(t0=0.0, dur=rec.duration_s - 0.6, shift=0.0, rate=100.0, seed=1, nuisance=0.0),
                        params) for rec in recs]
    base = [a.offset_ms if a is not None else 0.0 for a in whole]
    refs: dict[tuple[int, float], float] = {}
    rows = []
    for case in cases:
        key = (case["rec"], case["t0"])
        if key not in refs:
            ref = align_case(recs[case["rec"]], dict(case, shift=0.0, rate=100.0, nuisance=0.0), params)
            ok = (ref is not None and ref.confidence >= params.sync_threshold
                  and abs(ref.offset_ms - base[case["rec"]]) <= 100.0)
            refs[key] = ref.offset_ms if ok and ref is not None else base[case["rec"]]
        a = align_case(recs[case["rec"]], case, params)
        if a is None:
            rows.append(dict(case, err=float("nan"), flagged=True, failed=True))
            continue
        sync = a.details.get("sync", {})
        rows.append(dict(case, err=a.offset_ms - case["shift"] - refs[key], failed=False,
                         flagged=SYNC_UNCERTAIN in a.flags, confidence=a.confidence,
                         score=sync.get("score", 0.0), margin=sync.get("margin", 0.0),
                         agreement=sync.get("agreement", 0.0), support=sync.get("support", 0.0),
                         at_limit="offset_at_search_limit" in a.flags))
    return rows


def _real_table(rows: list[dict]) -> None:
    print(f"  {'rate':>6} {'cases':>6} {'median':>7} {'p95':>7} {'worst':>8} {'<=20 ms':>8} "
          f"{'>40 ms':>7} {'unflagged >40':>14} {'flagged':>8}")
    for rate in [*sorted({r["rate"] for r in rows}), None]:
        sel = [r for r in rows if rate is None or r["rate"] == rate]
        e = np.abs([r["err"] for r in sel])
        e = np.where(np.isfinite(e), e, np.inf)
        flagged = np.array([r["flagged"] for r in sel])
        finite = e[np.isfinite(e)]
        name = "all" if rate is None else f"{rate:g} Hz"
        print(f"  {name:>6} {len(sel):>6} {np.median(finite):7.1f} {np.percentile(finite, 95):7.1f} "
              f"{finite.max():8.1f} {np.mean(e <= 20):8.1%} {int(np.sum(e > 40)):>7} "
              f"{int(np.sum((e > 40) & ~flagged)):>14} {np.mean(flagged):8.1%}")


def calibrate(rows: list[dict]) -> None:
    """Fit P(error <= 20 ms) = logistic(evidence) and print it, with a leave-one-recording-out check."""
    from scipy.optimize import minimize

    use = [r for r in rows if not r["failed"] and not r["at_limit"]]
    x = np.array([[r["score"], r["margin"], r["agreement"], r["support"]] for r in use])
    e = np.abs([r["err"] for r in use])
    y = (e <= 20).astype(float)
    rec = np.array([r["rec"] for r in use])

    def fit(mask: np.ndarray) -> np.ndarray:
        a = np.hstack([np.ones((int(mask.sum()), 1)), x[mask]])

        def loss(w: np.ndarray) -> float:
            z = a @ w
            return float(np.sum(np.logaddexp(0, z) - y[mask] * z) + np.sum(w[1:] ** 2))
        return minimize(loss, np.zeros(5), method="BFGS").x

    def conf(w: np.ndarray) -> np.ndarray:
        return 1 / (1 + np.exp(-(w[0] + x @ w[1:])))

    w = fit(np.ones(len(use), dtype=bool))
    print("confidence model fitted on all cases: "
          + ", ".join(f"{k}={v:.3f}" for k, v in zip(("bias", "score", "margin", "agreement", "support"), w,
                                                     strict=True)))
    c = conf(w)
    for t in (0.5, 0.6, 0.7, 0.8, 0.9):
        ok = c >= t
        print(f"  threshold {t:.1f}: accepted {ok.mean():6.1%}, accepted and within 20 ms "
              f"{np.mean(ok & (e <= 20)):6.1%}, accepted more than 40 ms off {int(np.sum(ok & (e > 40)))}")
    for r0 in sorted(set(rec.tolist())):
        wr = fit(rec != r0)
        cr = conf(wr)
        miss = (rec != r0) & (e > 40)
        t = float(cr[miss].max()) if miss.any() else 0.5
        test = rec == r0
        print(f"  held out recording {r0}: the others' highest-confidence miss {t:.3f}; on it: accepted "
              f"{np.mean(cr[test] > t):6.1%}, accepted more than 40 ms off {int(np.sum(test & (e > 40) & (cr > t)))}")


def _evaluate(corpus_dir: Path) -> dict:
    off_err, drift_err, bound_err, wrong, failed, times = [], [], [], 0, [], []
    n_sentences = 0
    for truth_path in sorted((corpus_dir / "takes").glob("*.truth.npz")):
        _, truth = load_npz(truth_path)
        take = truth["take"]
        bounds = np.asarray(truth["sentence_bounds"])
        n_sentences += len(bounds)
        t0 = time.perf_counter()
        try:
            result = align_files(truth_path.parent / f"{take}.c3d",
                                 truth_path.parent / f"{take}.wav",
                                 sentences=list(truth["sentences"]))
        except InputError as exc:
            failed.append(f"{take}: {exc.reason}")
            continue
        times.append(time.perf_counter() - t0)
        off_err.append(result["offset_ms"] - truth["offset_ms"])
        drift_err.append(result["drift_ppm"] - truth["drift_ppm"])
        speech = np.array([[s["speech_start_s"], s["speech_end_s"]] for s in result["segments"]])
        bound_err.extend(((speech - bounds) * 1000).ravel().tolist())
        # a sentence is wrongly assigned when its detected speech overlaps another sentence's
        # truth more than its own
        for k, (s0, s1) in enumerate(speech):
            overlap = np.minimum(s1, bounds[:, 1]) - np.maximum(s0, bounds[:, 0])
            wrong += int(np.argmax(overlap) != k or overlap[k] <= 0)
    return {"offset": np.asarray(off_err), "drift": np.asarray(drift_err),
            "bounds": np.asarray(bound_err), "wrong": wrong, "failed": failed,
            "takes": len(off_err) + len(failed), "sentences": n_sentences,
            "seconds": float(np.mean(times)) if times else float("nan")}


def _row(name: str, x: np.ndarray, unit: str) -> str:
    if x.size == 0:
        return f"  {name:<22} (none)"
    a = np.abs(x)
    return (f"  {name:<22} median {np.median(a):7.2f}  p95 {np.percentile(a, 95):7.2f}  "
            f"worst {a.max():7.2f} {unit}   mean {x.mean():+7.2f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer takes")
    parser.add_argument("--out", type=Path, default=None, help="keep the corpora here")
    parser.add_argument("--seed-offset", type=int, default=0,
                        help="added to every corpus seed (held-out takes)")
    parser.add_argument("--real-only", action="store_true", help="only the real-speech table")
    parser.add_argument("--calibrate", action="store_true", help="fit the confidence model on the real cases")
    args = parser.parse_args(argv)
    recs = real_recordings()
    if not recs:
        print(f"real speech: none ({SPEECH} is absent)")
    else:
        cases = real_cases(recs, windows=3 if args.quick else 8, seed=args.seed_offset)
        t0 = time.perf_counter()
        rows = evaluate_real(recs, cases, AlignParams())
        print(f"real speech: {len(recs)} recordings, {len(cases)} one-sentence takes (2-3 s), shifts "
              f"{min(SHIFTS_MS):+g}..{max(SHIFTS_MS):+g} ms, {time.perf_counter() - t0:.0f} s "
              f"(targets: >= 95 % within 20 ms, 0 unflagged > 40 ms)")
        _real_table(rows)
        if args.calibrate:
            calibrate(rows)
        longer = real_cases(recs, windows=2 if args.quick else 4, seed=args.seed_offset + 1, duration_s=(6.0, 10.0))
        print(f"real speech: {len(longer)} takes of several sentences (6-10 s)")
        _real_table(evaluate_real(recs, longer, AlignParams()))
        from real_speech_bounds import evaluate, print_table, speech_files
        print_table(evaluate(speech_files(), rates=(16000, 8000), seed=args.seed_offset),
                    title="real speech: sentence bounds against the recordings' own edges")
    if args.real_only:
        return 0
    base = args.out or Path(tempfile.mkdtemp(prefix="bench_align_"))
    short_n, long_takes = (24, 2) if args.quick else (90, 6)
    corpora = [
        ("short takes, no drift", dict(n_sentences=short_n, seed=args.seed_offset + 11)),
        ("long takes, +100 ppm", dict(n_sentences=16 * (long_takes // 2), seed=args.seed_offset + 12,
                                      sentences_per_take=16, drift_ppm=100.0)),
        ("long takes, -60 ppm", dict(n_sentences=16 * (long_takes // 2), seed=args.seed_offset + 13,
                                     sentences_per_take=16, drift_ppm=-60.0)),
    ]
    all_off, all_bounds, all_wrong, all_failed = [], [], 0, 0
    for name, kw in corpora:
        folder = base / name.split(",")[0].replace(" ", "_") / str(kw["seed"])
        generate_corpus(folder, **kw)
        r = _evaluate(folder)
        print(f"{name}: {r['takes']} takes, {r['sentences']} sentences, "
              f"{r['seconds']:.2f} s per take (read + clean + align)")
        print(_row("offset error", r["offset"], "ms"))
        print(_row("drift error", r["drift"], "ppm"))
        print(_row("boundary error", r["bounds"], "ms"))
        print(_row("  starts", r["bounds"][0::2], "ms"))
        print(_row("  ends", r["bounds"][1::2], "ms"))
        within5 = np.mean(np.abs(r["offset"]) <= 5) if r["offset"].size else float("nan")
        within30 = np.mean(np.abs(r["bounds"]) <= 30) if r["bounds"].size else float("nan")
        print(f"  offsets within 5 ms {within5:6.1%}   boundaries within 30 ms {within30:6.1%}   "
              f"wrong sentences {r['wrong']}   failed takes {len(r['failed'])}")
        for f in r["failed"]:
            print(f"    failed {f}")
        all_off.append(r["offset"])
        all_bounds.append(r["bounds"])
        all_wrong += r["wrong"]
        all_failed += len(r["failed"])
    off = np.concatenate(all_off)
    bounds = np.concatenate(all_bounds)
    print("all takes:")
    print(_row("offset error", off, "ms"))
    print(_row("boundary error", bounds, "ms"))
    print(f"  offsets within 5 ms {np.mean(np.abs(off) <= 5):6.1%} (target >= 95 %)   "
          f"boundaries within 30 ms {np.mean(np.abs(bounds) <= 30):6.1%}   "
          f"wrong sentences {all_wrong} (target 0)   failed takes {all_failed}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
