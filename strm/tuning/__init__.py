"""`strm tune`: the paper's hyperparameter search (TPE through Ray Tune's OptunaSearch, ASHA stopping)
over the `strm train` loop, scored by stream-mode localisation on validation drives through
strm.runtime. Needs the [tune] extra (ray[tune], optuna, pyyaml)."""
