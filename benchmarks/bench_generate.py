"""Speed of the sample corpus generator: seconds per sentence, and where the time goes.

Run: ``.venv/bin/python benchmarks/bench_generate.py [N_SENTENCES]`` (default 100). Prints a table
and the extrapolation to the full 1529-sentence corpus (one core).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.synthetic import corpus as sample_corpus
from pipeline.synthetic import speech


def main(n: int = 100) -> None:
    sentences = sample_corpus.sample_sentences(n)
    texts = [text for _, text in sentences]

    # the parts, on the first 20 sentences
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    timelines = [speech.time_phonemes(text, rng=rng, start_s=0.4) for text in texts[:20]]
    t_timing = time.perf_counter() - t
    t = time.perf_counter()
    audio_s = 0.0
    for tl in timelines:
        audio = speech.synthesize(tl, tl[-1][2] + 0.4, rate=16000, rng=rng)
        audio_s += audio.size / 16000
    t_synth = time.perf_counter() - t
    t = time.perf_counter()
    for k, text in enumerate(texts[:20]):
        sample_corpus.make_take([text], seed=0, take_index=k, offset_ms=0.0)
    t_take = time.perf_counter() - t

    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        manifest = sample_corpus.generate_corpus(Path(tmp), n_sentences=n, seed=0)
        t_total = time.perf_counter() - t
        t = time.perf_counter()
        sample_corpus.generate_corpus(Path(tmp), n_sentences=n, seed=0)
        t_again = time.perf_counter() - t
        files = list((manifest.parent / "takes").iterdir())
        size_mb = sum(f.stat().st_size for f in files) / 1e6
        n_takes = len([f for f in files if f.suffix == ".c3d"])

    rows = [
        ("phoneme timing (20 sentences)", t_timing, t_timing / 20),
        ("speech synthesis (20 sentences)", t_synth, t_synth / 20),
        ("make_take, motion + audio (20)", t_take, t_take / 20),
        (f"generate_corpus ({n} sentences, {n_takes} takes)", t_total, t_total / n),
        ("generate_corpus again (skipped)", t_again, t_again / n),
    ]
    print(f"{'step':<46} {'total s':>9} {'s/sentence':>11}")
    for name, total, per in rows:
        print(f"{name:<46} {total:9.3f} {per:11.4f}")
    print(
        f"\naudio synthesised: {audio_s / 20:.2f} s per sentence, "
        f"{audio_s / t_synth:.0f}x real time\n"
        f"written: {size_mb:.1f} MB for {n} sentences ({size_mb / n:.2f} MB/sentence)\n"
        f"extrapolated 1529 sentences: {t_total / n * 1529 / 60:.1f} min, "
        f"{size_mb / n * 1529 / 1000:.2f} GB"
    )


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 100)
