name: render
version: 1
implementation: stages.render
partition: sentence_character
description: multi-pass EXR frames (beauty, distance Z, camera-space normals, motion vectors, object id) rendered headless with moderngl/EGL, and a contact sheet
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
outputs: ["frames/*.exr", contact.png, render.json]
publish:
  "frames/*.exr": "{character}/renders/{sentence}/"
  contact.png: "{character}/renders/{sentence}.contact.png"
