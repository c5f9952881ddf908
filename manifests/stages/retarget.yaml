name: retarget
version: 1
implementation: stages.retarget
partition: sentence_character
description: multiquadric RBF map from the take's neutral driving markers to the feature points; per-frame feature-point displacements and head pose in character units
inputs:
  clip: {stage: align}
  rig: {stage: rig}
outputs: [retarget.npz]
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: []
# per item, for plan's estimate until the stage's items have run (then their measured figures):
# the 10-sentence sample at the default parameters on a 2-core machine
estimate: {output_mb: 0.16, published_mb: 0, seconds: 0.09}
