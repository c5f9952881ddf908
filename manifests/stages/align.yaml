name: align
version: 3                # 3: alignment.json says status (cut, held), sync_threshold, sync_uncertain, on_uncertain_sync
implementation: stages.align
partition: take
description: audio offset (manual, sync channel, or speech-envelope x mouth correlation), clock drift, sentence segments, per-sentence clips at the output fps and audio rate
inputs:
  raw: {stage: ingest}
  clean: {stage: clean}
outputs: [alignment.json, "*.npz", "*.wav"]
publish:
  alignment.json: "takes/{take}.alignment.json"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: [take.sentences, take.ranges, take.offset_ms]
