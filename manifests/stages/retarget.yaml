name: retarget
version: 1
implementation: stages.retarget
partition: sentence_character
description: multiquadric RBF map from the take's neutral driving markers to the feature points; per-frame feature-point displacements and head pose in character units
inputs:
  clip: {stage: align}
  rig: {stage: rig}
parameters:
  kernel: multiquadric  # multiquadric (lab paper eq. 2) | multiquadric_c (clustering paper eq. 2-3)
  epsilon: null         # null: 1 / mean nearest-neighbour distance of the driving neutral markers (1 / c for multiquadric_c)
  polynomial: true      # add the linear term: reproduces affine maps (and the identity) exactly
  max_condition: 1.0e+12  # condition number above which the map is flagged ill_conditioned
outputs: [retarget.npz]
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: []
