"""The `strm` command line and the end-to-end demo: the top layer.

Layers, each importing only those below it (enforced by import-linter, `[tool.importlinter]`
in pyproject.toml; tests/test_layers.py runs it):

    strm_cli  ->  strm_client  ->  (the wire contract)
    strm_cli  ->  service  ->  model_registry  ->  strm

Nothing below imports this package. `strm` is `strm_cli.main:main`; `python -m strm_cli`
is the same command.
"""
