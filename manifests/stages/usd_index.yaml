name: usd_index
version: 1
implementation: stages.usd_index
partition: character
description: corpus index stage of a character, one payload per sentence stage with its text
inputs:
  usd: {stage: usd, all: true}
outputs: [index.usda]
publish:
  index.usda: "{character}/usd/index.usda"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: []
