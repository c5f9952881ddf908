"""Rendering: cameras (:mod:`~pipeline.rendering.camera`), posing the mesh per frame
(:mod:`~pipeline.rendering.posing`), the headless multi-pass rasteriser
(:mod:`~pipeline.rendering.gl`), a sentence's frames and their EXR attributes
(:mod:`~pipeline.rendering.frames`) and the review images (:mod:`~pipeline.rendering.sheets`)."""
