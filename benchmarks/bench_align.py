
"""Accuracy of the align stage on generated takes (pipeline.synthetic.corpus).

Two corpora with known truth: short takes (1-3 sentences) with offsets spread over -500..+500 ms
and no drift, and long takes (16 sentences, about a minute) with clock drift. Every take goes the
whole way: C3D and WAV files -> read_c3d -> clean_take -> align_take (pipeline.cli.align).

Prints per corpus: offset error (ms), drift error (ppm), sentence boundary error (ms, speech
start and end against the truth's sentence bounds: the first phoneme's start, a stop's silent
closure included, and the last phoneme's end, a final glottal stop included), the share of offsets within 5 ms and of
boundaries within 30 ms, wrongly assigned sentences and failed takes.

    .venv/bin/python benchmarks/bench_align.py [--quick] [--out DIR]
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
from pipeline.synthetic.corpus import generate_corpus  # noqa: E402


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
    args = parser.parse_args(argv)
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
