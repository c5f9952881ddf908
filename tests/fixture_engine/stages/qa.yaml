name: qa
version: 1
implementation: tests.fixture_engine.stage_qa
partition: corpus
cache: false
inputs:
  results: {stage: retarget, all: true}
reads: [corpus.run_id]
outputs: [summary.json]
publish:
  summary.json: "qa/summary.json"
