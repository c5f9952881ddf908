name: stats
version: 1
implementation: stages.stats
partition: sentence_character
description: displacement table (paper Table 2) and its statistics per sentence and character, with the actor's for comparison
inputs:
  retarget: {stage: retarget}
  rig: {stage: rig}
  clip: {stage: align}
  clean: {stage: clean}
parameters: {}
outputs: [displacement.csv, stats.json]
publish:
  displacement.csv: "{character}/stats/{sentence}.displacement.csv"
