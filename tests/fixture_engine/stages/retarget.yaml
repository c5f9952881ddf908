name: retarget
version: 1
implementation: tests.fixture_engine.stage_retarget
partition: sentence_character
inputs:
  clip: {stage: ingest}
  rig: {stage: rig}
outputs: [result.json]
publish:
  result.json: "{character}/{sentence}.json"
