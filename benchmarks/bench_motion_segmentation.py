# ruff: noqa: E402  (a script that prints its table; BLAS threads set before numpy loads)
"""Sentence bounds of takes without audio, from the mouth's motion, against the true phoneme times.

Takes from ``pipeline.synthetic.corpus.make_take`` (1, 2 or 3 sentences, the C3D's markers with
their noise and gaps), cleaned by the clean stage's domain code (``clean_take``: gaps filled,
filtered, head-stabilised), then segmented as the align stage segments a motion-only take without
``ranges`` (``pipeline.mocap.alignment.align_take`` with no audio). The truth of a sentence is its
first phoneme's start and its last phoneme's end (C3D seconds). Prints how many takes came out
with the right sentence count and the errors of the bounds that did.

    .venv/bin/python benchmarks/bench_motion_segmentation.py [--takes 30]
"""

from __future__ import annotations

import argparse
import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np

from pipeline.artifacts import RawTake
from pipeline.errors import InputError
from pipeline.mocap.alignment import AlignParams, TakeScript, align_take
from pipeline.mocap.cleaning import CleanParams, clean_take
from pipeline.mocap.markerset import HEAD, LABELS
from pipeline.synthetic.corpus import make_take, sample_sentences


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--takes", type=int, default=30)
    args = ap.parse_args()
    texts = [t for _, t in sample_sentences(3 * args.takes)]
    starts, ends, wrong = [], [], []
    k = 0
    for i in range(args.takes):
        n = 1 + i % 3
        take = make_take(texts[k:k + n], seed=1, take_index=i, offset_ms=0.0)
        k += n
        x = take["markers"]
        valid = np.isfinite(x).all(axis=2)
        raw = RawTake(markers=x, valid=valid, analogs=np.zeros((0, 0)), audio=np.zeros(0, np.float32),
                      labels=LABELS, rate=100.0, frames=x.shape[0], c3d=f"T{i:03d}.c3d")
        clean = clean_take(raw, CleanParams(), head_labels=HEAD)
        script = TakeScript(sentences=tuple(f"S{j}" for j in range(n)))
        try:
            alignment = align_take(clean, raw, AlignParams(), script=script, take=f"T{i:03d}").alignment
        except InputError as exc:
            wrong.append(f"T{i:03d} ({n} sentences): {exc.reason}")
            continue
        got = np.array([s.speech_s for s in alignment.segments])
        truth = np.asarray(take["sentence_bounds"])
        starts.extend(got[:, 0] - truth[:, 0])
        ends.extend(got[:, 1] - truth[:, 1])
    print(f"takes: {args.takes}, right sentence count: {args.takes - len(wrong)}")
    for line in wrong:
        print(f"  failed: {line}")
    print("| edge | n | median error (s) | median |error| (s) | 90th pct |error| (s) | max |error| (s) |")
    print("|---|---|---|---|---|---|")
    for name, err in (("start", np.array(starts)), ("end", np.array(ends))):
        a = np.abs(err)
        print(f"| {name} | {err.size} | {np.median(err):+.3f} | {np.median(a):.3f} | "
              f"{np.percentile(a, 90):.3f} | {a.max():.3f} |")


if __name__ == "__main__":
    main()
