"""An approximate nearest-neighbour index over a latent map's descriptors (FAISS), for the lookups that
would otherwise compare a frame with every mapped frame: it names the few frames worth comparing,
and the latent map compares those exactly.

An inverted file: k-means puts the frames into about sqrt(N) lists, and a query reads the PROBES
lists whose centroids look most like it. A region's frames come in runs of look-alikes (a drive's
consecutive frames, the same place on another day), which land in the same list or the next ones,
so a frame's best matches are found by reading PROBES of the sqrt(N) lists. Each list holds its
frames' descriptors as float16, which the map's descriptors already are: the index's similarities
are the map's own, and what it can miss is only a frame in a list it did not read.
"""

from __future__ import annotations

import math

import faiss
import numpy as np

__all__ = ["PROBES", "TRAIN_PER_LIST", "SimilarityIndex"]

# Lists a query reads: the recall at the map sizes the index serves
# (tests/strm/runtime/test_latent_map_ann.py holds it on a synthetic map; bench/latent_map.py --global
# measures it).
PROBES = 48

# Frames of the k-means sample per list (a sample, so that building the index at load stays a
# fraction of the time a whole-map k-means takes; the sample is drawn with a fixed seed, so the
# same map builds the same index).
TRAIN_PER_LIST = 64


class SimilarityIndex:
    """The mapped frames most like a query, by inner product of unit descriptors (cosine)."""

    def __init__(self, descriptors: np.ndarray):
        descriptors = np.ascontiguousarray(descriptors, np.float32)  # (N, D), unit rows
        n, dim = descriptors.shape
        self.lists = max(1, int(math.sqrt(n)))
        index = faiss.IndexIVFScalarQuantizer(faiss.IndexFlatIP(dim), dim, self.lists, faiss.ScalarQuantizer.QT_fp16,
                                              faiss.METRIC_INNER_PRODUCT, False)  # not by residual: the vectors
        index.cp.max_points_per_centroid = TRAIN_PER_LIST  # the sample below is already that size
        # One thread, as every inference worker runs: a build at load must not take the cores the
        # workers serve on (and OpenMP's spinning threads stall when the cores are shared).
        faiss.omp_set_num_threads(1)
        sample = np.random.default_rng(0).choice(n, min(n, self.lists * TRAIN_PER_LIST), replace=False)
        index.train(descriptors[np.sort(sample)])
        index.add(descriptors)
        index.nprobe = min(PROBES, self.lists)
        self._index = index
        self.nbytes = n * (index.code_size + 8) + self.lists * dim * 4  # codes, ids, centroids

    def top(self, query: np.ndarray, n: int) -> np.ndarray:
        """Indices of (up to) the n mapped frames the index finds most like the unit `query` (D,),
        ascending: candidates for an exact comparison, not a ranking."""
        _, found = self._index.search(np.ascontiguousarray(query, np.float32).reshape(1, -1), int(n))
        found = found[0]
        return np.sort(found[found >= 0])
