name: weights
version: 1
implementation: stages.weights
partition: sentence_character
deformer: blendshapes     # planned only when the corpus's output.deformers names blendshapes
description: per-frame blend weights of the character's blendshape targets for one sentence (NNLS by default), with the marker reconstruction error and the vertex distance to the RBF + skinning result
inputs:
  blendshapes: {stage: blendshapes}
  clip: {stage: align}
  retarget: {stage: retarget}
  rig: {stage: rig}
outputs: [weights.npz, weights.csv]
publish:
  weights.npz: "{character}/blendshapes/{sentence}.weights.npz"
  weights.csv: "{character}/blendshapes/{sentence}.weights.csv"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: []
# per item, for plan's estimate until the stage's items have run (then their measured figures):
# the 10-sentence sample at the default parameters on a 2-core machine
estimate: {output_mb: 0.05, published_mb: 0.05, seconds: 0.3}
