name: stats
version: 8                      # 2: input_digest is the item's cache key; 3: alignment.threshold (the sync threshold); 4: std over the declared mouth (the paper's), std_all_points beside it; 5: displacement.csv has a marker column (the driving labels exactly); 6: a motion-only take has no offset or sync confidence (null, not 0); 7: mouth_reach (how far the mouth motion reaches over the mesh); 8: blendshapes (the blend weights' reconstruction error) when the corpus chooses that deformer
implementation: stages.stats
partition: sentence_character
description: displacement table (paper Table 2) and its statistics per sentence and character, with the actor's for comparison
inputs:
  retarget: {stage: retarget}
  rig: {stage: rig}
  clip: {stage: align}
  clean: {stage: clean}
  weights: {stage: weights, optional: true}   # planned with output.deformers [.., blendshapes]; failed: null figures
outputs: [displacement.csv, stats.json]
publish:
  displacement.csv: "{character}/stats/{sentence}.displacement.csv"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: [markerset.mouth]
# per item, for plan's estimate until the stage's items have run (then their measured figures):
# the 10-sentence sample at the default parameters on a 2-core machine
estimate: {output_mb: 0.052, published_mb: 0.042, seconds: 0.14}
