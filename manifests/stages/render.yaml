name: render
version: 5                # 5: the mesh's own material (colour, vertex colours, texture) in the beauty pass; 4: three-point lighting, FXAA on the beauty, camera framed on the feature points when
                          # the manifest gives none, RLE; 3: contact.png written by Pillow
implementation: stages.render
partition: sentence_character
description: multi-pass EXR frames (beauty, distance Z, camera-space normals, motion vectors, object id) rendered headless with moderngl/EGL, a contact sheet and a preview of every frame for the dashboard
inputs:
  rig: {stage: rig}
  retarget: {stage: retarget}
  mesh: {source: character.mesh}   # its material (colour, texture): the beauty pass
resources: {render: 1}    # on a cluster whose workers offer it (dask worker --resources render=1), renders run only there
outputs: ["frames/*.exr", contact.png, preview.jpg, render.json]
publish:
  "frames/*.exr": "{character}/renders/{sentence}/"
  contact.png: "{character}/renders/{sentence}.contact.png"
  preview.jpg: "{character}/renders/{sentence}.preview.jpg"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: [sentence.text, character.mesh_part]
# per item, for plan's estimate until the stage's items have run (then their measured figures):
# the 10-sentence sample at the default parameters on a 2-core machine
estimate: {output_mb: 47.4, published_mb: 47.4, seconds: 23.2}
