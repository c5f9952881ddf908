name: ingest
version: 1
implementation: stages.ingest
partition: take
description: C3D and WAV of a take read, checked against the marker set and reordered into raw.npz
inputs:
  c3d: {source: take.c3d}
  wav: {source: take.wav}
parameters:
  allow_extra_markers: false   # true: markers the marker set does not name are dropped, not an error
  label_map: {}                # file label -> canonical label (matched after normalising both)
  isolate: true                # read the C3D in a child process: an ezc3d crash fails this take only
  timeout_s: 120               # the child process is given up after this long
outputs: [raw.npz]
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: [markerset.labels]
