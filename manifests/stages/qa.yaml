name: qa
version: 1
implementation: stages.qa
partition: corpus
cache: false                    # appends this run to the database on every run
description: QA findings per take from the displacement statistics; appends the run to out/qa/stats.sqlite (written in place, append-only)
inputs:
  stats: {stage: stats, all: true}
parameters:
  std_z_max: 3.5                 # |robust z| of a take's std among its character's takes
  std_min_takes: 5               # fewer takes of a character: no outlier judgement
  min_sync_confidence: 0.5
  max_filled_share: 0.2          # share of the sentence's marker samples filled by cleaning
  max_condition_number: 1.0e+12
  max_relative_displacement: 1.0 # limit in units of the character's rest size, unless...
  displacement_limits: {}        # ...character -> absolute limit in character units
  max_change_share: 0.01         # regression: relative change of std/mean/max/actor_std/ratio_std
  db_path: qa/stats.sqlite       # relative to the output dir
outputs: [flags.json, summary.json]
publish:
  flags.json: "qa/flags.json"
  summary.json: "qa/summary.json"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: [corpus.run_id, corpus.started_at, corpus.command, corpus.code_version, corpus.manifest_digest, corpus.manifest, corpus.output_dir]
