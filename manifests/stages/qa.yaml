name: qa
version: 4                      # 2: std_outlier on the mouth std, the no_mouth_std check, the all-points figures in the rows; 3: mouth_reach and region_motion checks; 4: blendshape_error check, the blendshape_* columns
implementation: stages.qa
partition: corpus
cache: false                    # appends this run to the database on every run
description: QA findings per take from the displacement statistics; appends the run to out/qa/stats.sqlite (written in place, append-only)
inputs:
  stats: {stage: stats, all: true}
outputs: [flags.json, summary.json]
publish:
  flags.json: "qa/flags.json"
  summary.json: "qa/summary.json"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: [corpus.run_id, corpus.started_at, corpus.command, corpus.code_version, corpus.manifest_digest, corpus.manifest, corpus.output_dir]
# per item, for plan's estimate until the stage's items have run (then their measured figures):
# the 10-sentence sample at the default parameters on a 2-core machine
estimate: {output_mb: 0.002, published_mb: 0.002, seconds: 0.23}
