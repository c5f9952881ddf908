"""File formats at the edges: each module converts one library's layout to ours, once.

- :mod:`~pipeline.formats.c3d`: C3D through ezc3d (reading, writing, repair, crash isolation);
- :mod:`~pipeline.formats.wav`: WAV through soundfile;
- :mod:`~pipeline.formats.mesh`: meshes through trimesh (OBJ, PLY, GLB, STL, OFF) and pxr (USD);
- :mod:`~pipeline.formats.usd`: the corpus's USD layers through pxr;
- :mod:`~pipeline.formats.exr`: multi-channel EXR through OpenEXR;
- :mod:`~pipeline.formats.image`: PNG and JPEG through Pillow;
- :mod:`~pipeline.formats.table`: the displacement table and ratings CSVs;
- :mod:`~pipeline.formats.artifacts`: cached artifacts (``.npz`` and JSON, written atomically);
- :mod:`~pipeline.formats.statsdb`: the statistics database (SQLite);
- :mod:`~pipeline.formats.files`: source files opened safely (regular files only, under a size
  limit), for hashing and for every reader.

No other module imports soundfile, trimesh, pxr, OpenEXR, Pillow or ezc3d (``tests/test_layout.py``).
"""
