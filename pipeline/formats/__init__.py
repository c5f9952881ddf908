"""File formats at the edges: each module converts one library's layout to ours, once (C3D via
ezc3d, WAV via soundfile, EXR via OpenEXR, USD via pxr, cached artifacts, the statistics database)."""
