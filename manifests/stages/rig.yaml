name: rig
version: 1
implementation: stages.rig
partition: character
description: skinning weights of the character mesh to its feature points (surface-distance blend, lip seam, static skull)
inputs:
  manifest: {source: character.manifest}
  mesh: {source: character.mesh}
parameters:
  k: 4                  # feature points blended per vertex (top-k; weights are 0 beyond)
  falloff: shepard      # shepard | linear | nearest (nearest = the clustering paper's hard clusters)
  lip_seam: true        # upper-lip vertices never follow lower-side feature points, and back
outputs: [rig.npz]
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: []
