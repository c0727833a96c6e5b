"""Bundles from torch models: the ONNX graphs, then the latent map, the tracker and the preview that
calibrate and complete a bundle (the builders are torch-free), and tiny bundles for tests."""
