"""Stream-mode evaluation through strm.runtime, its baselines, and the report folder.

`strm.evaluation.metrics` (LPC curve, AUC, summaries) imports only numpy; bundles are evaluated as
they are, exporting a training run first is the `strm evaluate` command's business.
"""
