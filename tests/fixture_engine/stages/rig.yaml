name: rig
version: 1
implementation: tests.fixture_engine.stage_rig
partition: character
inputs:
  manifest: {source: character.manifest}
  mesh: {source: character.mesh}
outputs: [rig.json]
