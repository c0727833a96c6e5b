"""Raw drive formats, base-image geo-referencing, the dataset build pipeline and its reader, and the
progress bars (tqdm) the pipeline, the simulator, training and evaluation draw.

Everything here is torch-free except `strm.data.torch_dataset`, which the training code
imports on its own. Evaluation and the service may import the rest freely.
"""
