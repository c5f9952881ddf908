name: usd_rig
version: 2                # 2: Skeleton jointNames carry the driving markers' labels exactly
implementation: stages.usd_rig
partition: character
description: UsdSkel rig layer of a character (one joint per feature point, skinned mesh with the deformation weights)
inputs:
  rig: {stage: rig}
outputs: ["rig.usd[ac]"]
publish:
  rig.usdc: "{character}/usd/rig.usdc"
  rig.usda: "{character}/usd/rig.usda"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: []
