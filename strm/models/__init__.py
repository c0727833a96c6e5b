"""The torch models: the STRM itself, the place network (with its own training loop), and checkpoints."""
