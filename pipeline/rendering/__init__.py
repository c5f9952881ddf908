"""Rendering: the headless multi-pass rasteriser."""
