name: ingest
version: 3                # 3: labels matched exactly first, markerset.ignore markers optional
implementation: stages.ingest
partition: take
description: C3D and WAV of a take read, checked against the marker set and reordered into raw.npz
inputs:
  c3d: {source: take.c3d}
  wav: {source: take.wav}
outputs: [raw.npz]
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: [markerset.labels, markerset.ignore]
