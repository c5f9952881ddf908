name: usd_rig
version: 3                # 3: BlendShape targets under the mesh (blendshapes deformer); 2: Skeleton jointNames carry the driving markers' labels exactly
implementation: stages.usd_rig
partition: character
description: UsdSkel rig layer of a character (one joint per feature point, skinned mesh with the deformation weights)
inputs:
  rig: {stage: rig}
  blendshapes: {stage: blendshapes, optional: true}   # planned with output.deformers [.., blendshapes]
outputs: ["rig.usd[ac]"]
publish:
  rig.usdc: "{character}/usd/rig.usdc"
  rig.usda: "{character}/usd/rig.usda"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: []
# per item, for plan's estimate until the stage's items have run (then their measured figures):
# the 10-sentence sample at the default parameters on a 2-core machine
estimate: {output_mb: 0.54, published_mb: 0.54, seconds: 2.7}
