name: usd
version: 3                # 3: blendshapes deformer (blendShapeWeights; <S>.blendshapes.usda with both); 2: motion-only sentences (no audio prim, no audio.wav, sentence.json motion_only)
implementation: stages.usd
partition: sentence_character
description: USD animation layer (SkelAnimation, head motion, audio) and a small stage that plays one sentence on one character
inputs:
  usd_rig: {stage: usd_rig}
  retarget: {stage: retarget}
  clip: {stage: align}
  weights: {stage: weights, optional: true}   # planned with output.deformers [.., blendshapes]
# and audio.wav, but for a motion-only sentence; blendshapes.anim.usd[ac] and blendshapes.stage.usda
# with output.deformers [skinning, blendshapes]
outputs: ["anim.usd[ac]", stage.usda, sentence.json]
publish:
  anim.usdc: "{character}/usd/sentences/{sentence}.anim.usdc"
  anim.usda: "{character}/usd/sentences/{sentence}.anim.usda"
  stage.usda: "{character}/usd/sentences/{sentence}.usda"
  audio.wav: "{character}/usd/sentences/{sentence}.wav"
  blendshapes.anim.usdc: "{character}/usd/sentences/{sentence}.blendshapes.anim.usdc"
  blendshapes.anim.usda: "{character}/usd/sentences/{sentence}.blendshapes.anim.usda"
  blendshapes.stage.usda: "{character}/usd/sentences/{sentence}.blendshapes.usda"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: [sentence.text]
# per item, for plan's estimate until the stage's items have run (then their measured figures):
# the 10-sentence sample at the default parameters on a 2-core machine
estimate: {output_mb: 0.15, published_mb: 0.15, seconds: 0.26}
