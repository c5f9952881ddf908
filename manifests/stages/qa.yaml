name: qa
version: 1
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
