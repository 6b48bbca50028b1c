"""Declarations, each once: parameters (params), the scene's core parameters and
their resolution (scene), presets, the knobs' targets, the thesis's mapping and
the render settings.  Imports nothing of flamecli above it."""
