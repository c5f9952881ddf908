name: align
version: 6                # 3: timecode and clap sources; 4: alignment.json says status (cut, held), sync_threshold, sync_uncertain, on_uncertain_sync; the feature-based offset; 5: mouth markers found by markerset.roles, motion-only takes (no WAV clips, alignment.json motion_only); 6: the speech envelope's bins rounded half up (a sync-audio channel at the analysis rate or an odd multiple of it had every other bin empty or uneven bins), envelope_smooth_ms = 0 no longer crashes
implementation: stages.align
partition: take
description: audio offset (manual, timecode, clap or slate, sync channel, or speech-envelope x mouth correlation), clock drift, sentence segments, per-sentence clips at the output fps and audio rate
inputs:
  raw: {stage: ingest}
  clean: {stage: clean}
outputs: [alignment.json, "*.npz"]    # and <S>.wav per sentence, but for a motion-only take (outputs must exist)
publish:
  alignment.json: "takes/{take}.alignment.json"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: [take.sentences, take.ranges, take.offset_ms, markerset.roles]
# per item, for plan's estimate until the stage's items have run (then their measured figures):
# the 10-sentence sample at the default parameters on a 2-core machine
estimate: {output_mb: 0.33, published_mb: 0.002, seconds: 1.4}
