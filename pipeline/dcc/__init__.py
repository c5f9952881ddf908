"""Scripts that run inside digital content creation tools (Blender), on the corpus's outputs.

Each is standalone: it imports the tool's own module and the standard library only, never the
pipeline, so it runs where the project is not installed and can be copied out of it.
"""
