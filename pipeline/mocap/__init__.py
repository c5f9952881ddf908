"""Motion-capture domain code over numpy/scipy, from a captured take to per-sentence clips.

- :mod:`~pipeline.mocap.markerset`: the 37-marker layout and the label rule;
- :mod:`~pipeline.mocap.status`: the per-sample status codes of a cleaned take;
- :mod:`~pipeline.mocap.matching`: ingest's matching of a C3D's markers to the marker set;
- :mod:`~pipeline.mocap.cleaning`: swaps, spikes, gap filling, filtering, the cleaning report;
- :mod:`~pipeline.mocap.gapfill`: the gap fillers (spline, PCA from donors, rigid);
- :mod:`~pipeline.mocap.filtering`: zero-phase low-pass, cut-off choice, the still blend;
- :mod:`~pipeline.mocap.headframe`: head poses, to and from the head frame, the neutral frame;
- :mod:`~pipeline.mocap.sync`: mouth and speech signals, the audio offset and clock drift;
- :mod:`~pipeline.mocap.sync_policy`: what follows from an uncertain offset (``on_uncertain_sync``);
- :mod:`~pipeline.mocap.segmentation`: speech regions, sentences, sentence bounds;
- :mod:`~pipeline.mocap.resample`: resampling motion, head poses and audio in time;
- :mod:`~pipeline.mocap.alignment`: a take's alignment and its per-sentence clips.
"""
