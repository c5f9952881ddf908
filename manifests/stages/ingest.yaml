name: ingest
version: 3                # 3: labels matched exactly first, markerset.ignore markers optional
implementation: stages.ingest
partition: take
description: C3D and WAV of a take read, checked against the marker set and reordered into raw.npz
inputs:
  c3d: {source: take.c3d}
  wav: {source: take.wav, optional: true}   # a take without wav is motion only (null input)
outputs: [raw.npz]
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: [markerset.labels, markerset.ignore]
# per item, for plan's estimate until the stage's items have run (then their measured figures):
# the 10-sentence sample at the default parameters on a 2-core machine
estimate: {output_mb: 1.0, published_mb: 0, seconds: 1.2}
