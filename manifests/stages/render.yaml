name: render
version: 2
implementation: stages.render
partition: sentence_character
description: multi-pass EXR frames (beauty, distance Z, camera-space normals, motion vectors, object id) rendered headless with moderngl/EGL, a contact sheet and a preview of every frame for the dashboard
inputs:
  rig: {stage: rig}
  retarget: {stage: retarget}
parameters:
  width: 512
  height: 512
  fps: 25.0               # output frame rate; clips at another rate are resampled (slerp for head rotation)
  stride: 1               # render every n-th output frame (motion vectors still refer to frame f-1)
  compression: ZIP        # NONE | RLE | ZIP | PIZ | PXR24 | DWAA | DWAB
  head_motion: true       # move the whole head by head_pose, as the USD layer does
  contact_tiles: 16       # at most this many frames on the contact sheet (every n-th)
  contact_columns: 4
  contact_tile_width: 128
  preview_tile_width: 128 # preview.jpg: every rendered frame, about this wide, played by the dashboard
  preview_columns: 10
  preview_quality: 85     # JPEG quality
resources: {render: 1}    # on a cluster whose workers offer it (dask worker --resources render=1), renders run only there
outputs: ["frames/*.exr", contact.png, preview.jpg, render.json]
publish:
  "frames/*.exr": "{character}/renders/{sentence}/"
  contact.png: "{character}/renders/{sentence}.contact.png"
  preview.jpg: "{character}/renders/{sentence}.preview.jpg"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: [sentence.text]
