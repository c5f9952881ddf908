name: usd_index
version: 2                # 2: one prim, variant set `sentence` (one payload per variant), not one payload prim per sentence
implementation: stages.usd_index
partition: character
description: corpus index stage of a character, a variant set with one variant (a payload of the sentence stage, its text) per sentence
inputs:
  usd: {stage: usd, all: true}
outputs: [index.usda]
publish:
  index.usda: "{character}/usd/index.usda"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: []
# per item, for plan's estimate until the stage's items have run (then their measured figures):
# the 10-sentence sample at the default parameters on a 2-core machine
estimate: {output_mb: 0.004, published_mb: 0.004, seconds: 0.03}
