name: blendshapes
version: 1
implementation: stages.blendshapes
partition: character
deformer: blendshapes     # planned only when the corpus's output.deformers names blendshapes
description: the character's blendshape targets - generated from the actor's performance (Chuang and Bregler's basis retargeted through the rig), read from the mesh (glTF morph targets, USD BlendShapes) or a folder of OBJ targets; sculpts replace any of them
inputs:
  rig: {stage: rig}
  clean: {stage: clean, all: true}         # every take: the generated basis is chosen over the corpus (or basis_take)
  manifest: {source: character.manifest}
  mesh: {source: character.mesh}
  files: {source: character.blendshape_files}   # the targets folder's files and the sculpts under replace
outputs: [blendshapes.npz, blendshapes.json, "targets/*.obj"]
publish:
  blendshapes.json: "{character}/blendshapes/blendshapes.json"
  "targets/*.obj": "{character}/blendshapes/targets/"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: []
# per item, for plan's estimate until the stage's items have run (then their measured figures):
# the 10-sentence sample at the default parameters on a 2-core machine
estimate: {output_mb: 5, published_mb: 5, seconds: 3}
