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
