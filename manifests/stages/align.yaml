name: align
version: 2
implementation: stages.align
partition: take
description: audio offset (manual, sync channel, or speech-envelope x mouth correlation), clock drift, sentence segments, per-sentence clips at the output fps and audio rate
inputs:
  raw: {stage: ingest}
  clean: {stage: clean}
outputs: [alignment.json, "*.npz", "*.wav"]
publish:
  alignment.json: "takes/{take}.alignment.json"
