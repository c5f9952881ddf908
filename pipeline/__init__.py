"""Engine of the talking-head corpus pipeline: manifests, planning, cache, scheduling, I/O edges."""

__version__ = "0.1.0"
