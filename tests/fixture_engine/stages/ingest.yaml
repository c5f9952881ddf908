name: ingest
version: 1
implementation: tests.fixture_engine.stage_ingest
partition: take
inputs:
  c3d: {source: take.c3d}
  wav: {source: take.wav}
outputs: [data.json]
