name: rig
version: 4                # 2: sheet.png, the placement sheet; 3: weights under prune_below (1e-4) of a vertex's total pruned, max_influences; 4: a vertex whose k nearest tie with the next shares them (k = 1), not left still
implementation: stages.rig
partition: character
description: skinning weights of the character mesh to its feature points (surface-distance blend, lip seam, static skull, negligible weights pruned)
inputs:
  manifest: {source: character.manifest}
  mesh: {source: character.mesh}
outputs: [rig.npz, sheet.png]
publish:
  sheet.png: "{character}/placement.png"   # the dashboard's character section shows it (pipeline/dashboard/layout.py)
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: []
# per item, for plan's estimate until the stage's items have run (then their measured figures):
# the 10-sentence sample at the default parameters on a 2-core machine
estimate: {output_mb: 2.5, published_mb: 0, seconds: 2.4}
