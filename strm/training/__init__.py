"""`strm train`: the STRM's training loop over the dataset, on one device or several (torch)."""
