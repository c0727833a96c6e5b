"""The bundle kernel: the manifest a bundle carries and the errors the rest of strm raises.

Everything else builds on it: the runtime reads bundles through it, the research side writes them.
It imports no other strm package (numpy, pydantic and opencv only).
"""
