name: rig
version: 1
implementation: stages.rig
partition: character
description: skinning weights of the character mesh to its feature points (surface-distance blend, lip seam, static skull)
inputs:
  manifest: {source: character.manifest}
  mesh: {source: character.mesh}
outputs: [rig.npz]
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: []
