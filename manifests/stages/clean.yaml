name: clean
version: 3                # 2: the cleaned C3D keeps the take's own label spelling; 3: choose_cutoff ignores a coordinate that never moves and fits the residual line through two candidates at least (the sample and every real take in shared/data: the same cut-off, the same bytes)
implementation: stages.clean
partition: take
description: swaps and spikes repaired, gaps filled (spline / PCA / rigid body), zero-phase low-pass, head-stabilised face with per-sample provenance
inputs:
  raw: {stage: ingest}
outputs: [clean.npz, clean.c3d, report.json]
publish:
  clean.c3d: "takes/{take}.clean.c3d"
  report.json: "takes/{take}.clean.json"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: [take.neutral_frame, markerset.head]
# per item, for plan's estimate until the stage's items have run (then their measured figures):
# the 10-sentence sample at the default parameters on a 2-core machine
estimate: {output_mb: 1.8, published_mb: 0.4, seconds: 4.6}
