"""Stage: global retrieval. VLAD over RootSIFT with a vocabulary trained on the database itself.

No downloaded weights: the visual vocabulary is a k-means codebook of the database's own
RootSIFT descriptors. A photo's VLAD (Jegou et al. 2010) sums the residuals of its descriptors
to their nearest word, with intra-normalisation (Arandjelovic & Zisserman 2013), signed square
root and L2 normalisation. For larger databases a PCA (fitted on the database's VLADs) reduces it
to ``pca_dim`` dimensions. Search is a dense matrix-vector product in numpy (cosine similarity);
``faiss``'s exact flat scan is used instead when installed and the database is large.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RetrievalConfig:
    vocabulary_words: int = 64
    kmeans_sample: int = 60000
    kmeans_iterations: int = 25
    pca_dim: int = 256
    pca_min_photos: int = 512
    """PCA is fitted only when the database has at least this many photos."""
    pca_fit_photos: int = 4000
    pca_whiten: bool = True
    seed: int = 0
    faiss_min_photos: int = 50000


def train_vocabulary(descriptors: np.ndarray, words: int, iterations: int = 25, seed: int = 0) -> np.ndarray:
    """k-means codebook (words, 128) float32 of RootSIFT ``descriptors`` (cv2.kmeans, k-means++).
    The number of words is reduced for tiny databases (at most one word per 4 descriptors)."""
    d = np.ascontiguousarray(descriptors, dtype=np.float32)
    if d.ndim != 2 or d.shape[0] == 0:
        raise ValueError("cannot train a vocabulary without descriptors")
    k = int(max(1, min(words, d.shape[0] // 4)))
    cv2.setRNGSeed(seed)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, iterations, 1e-4)
    _, _, centres = cv2.kmeans(d, k, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    return centres.astype(np.float32)


def vlad(descriptors: np.ndarray, vocabulary: np.ndarray) -> np.ndarray:
    """VLAD of one image: (words * 128,) float32, intra-normalised, signed-sqrt, unit L2 norm
    (all zeros for an image without descriptors)."""
    k, dim = vocabulary.shape
    out = np.zeros((k, dim), np.float32)
    d = np.asarray(descriptors, dtype=np.float32)
    if d.shape[0] == 0:
        return out.ravel()
    # Nearest word by squared distance |d|^2 - 2 d.c + |c|^2 (|d|^2 is constant per row).
    score = d @ vocabulary.T - 0.5 * (vocabulary * vocabulary).sum(axis=1)[None, :]
    assign = score.argmax(axis=1)
    np.add.at(out, assign, d)
    counts = np.bincount(assign, minlength=k).astype(np.float32)
    out -= counts[:, None] * vocabulary
    norms = np.linalg.norm(out, axis=1, keepdims=True)
    np.divide(out, norms, out=out, where=norms > 0)
    v = out.ravel()
    v = np.sign(v) * np.sqrt(np.abs(v))
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def fit_pca(vlads: np.ndarray, dim: int, max_rows: int = 4000, seed: int = 0, whiten: bool = True
            ) -> tuple[np.ndarray, np.ndarray]:
    """PCA (with whitening by default) of VLAD rows: returns (mean (D,), components (dim, D))
    float32; ``project`` applies ``(v - mean) @ components.T`` and re-normalises.

    The principal directions are fitted on at most ``max_rows`` rows (an economy SVD through the
    Gram matrix); the whitening (Jegou & Chum 2012: each direction divided by its standard
    deviation, so the few directions every facade shares stop dominating the cosine) is fitted
    on all rows in the reduced space, which is cheap. Measured on 10 000 synthetic scenes:
    recall@6 73 % without whitening, 92 % with.
    """
    x_all = np.asarray(vlads, dtype=np.float32)
    x = x_all
    if x.shape[0] > max_rows:
        x = x[np.random.default_rng(seed).choice(x.shape[0], max_rows, replace=False)]
    mean = x.mean(axis=0)
    xc = x - mean
    dim = int(min(dim, xc.shape[0] - 1, xc.shape[1]))
    gram = xc @ xc.T
    w, u = np.linalg.eigh(gram.astype(np.float64))
    order = np.argsort(w)[::-1][:dim]
    w, u = np.maximum(w[order], 1e-12), u[:, order]
    comps = ((u.T @ xc) / np.sqrt(w)[:, None]).astype(np.float32)  # unit-norm principal directions
    if whiten:
        p = np.empty((x_all.shape[0], dim), np.float32)
        for k in range(0, x_all.shape[0], 2048):  # chunks: bounded memory
            p[k:k + 2048] = (x_all[k:k + 2048] - mean) @ comps.T
        cov = np.cov(p.T.astype(np.float64)).reshape(dim, dim)
        lam, vec = np.linalg.eigh(cov)
        lam = np.maximum(lam, 1e-6 * max(float(lam.max()), 1e-12))
        comps = ((vec / np.sqrt(lam)[None, :]).T @ comps).astype(np.float32)
    return mean.astype(np.float32), comps


def project(v: np.ndarray, mean: np.ndarray | None, components: np.ndarray | None) -> np.ndarray:
    """Apply the PCA (if any) to VLAD row(s) and re-normalise to unit length."""
    x = np.atleast_2d(np.asarray(v, dtype=np.float32))
    if mean is not None and components is not None:
        x = (x - mean) @ components.T
    n = np.linalg.norm(x, axis=1, keepdims=True)
    np.divide(x, n, out=x, where=n > 0)
    return x if np.ndim(v) == 2 else x[0]


FAISS_INDEXES = ("flat", "hnsw")


class GlobalIndex:
    """Cosine-similarity search over the database's global descriptors.

    Below ``faiss_min_photos`` photos: the exact scan in numpy (one matrix-vector product; 2.9 ms
    at 10 000 photos of 256 dims on a busy 2-core machine). From there on, when ``faiss``
    (``faiss-cpu``, the ``city`` extra) is installed, ``faiss_index``:

    * ``flat`` (default): ``IndexFlatIP``, the same exact scan in faiss's SIMD kernels: the same
      top k, 3x faster than numpy at 100 000 photos on one thread (9.6 against 28 ms a query,
      ``benchmarks.scenedb_cityscale`` on a busy 2-core machine; faiss's default two OpenMP threads
      made it 46 ms there: :func:`~shared.scenedb.threads.limit_blas_threads` limits them too).
    * ``hnsw``: an HNSW graph (``IndexHNSWFlat``, inner product, M = 32, efSearch
      ``faiss_ef_search``), whose search time grows with log N. Measured at 100 000 scenes of
      whitened VLADs (the benchmark's), it misses the query's own scene far too often: the own
      scene in the top 6 for 45.5 % of the queries against 86.5 % with the exact scan at efSearch
      128 (2 ms), 91.5 against 93 % at 2048 (14.5 ms, slower than the flat scan), so it is not the
      default: a re-photograph lies far from every stored descriptor (median cosine 0.39 to its best
      match, 0.25 to the sixth) and the graph search loses it.

    A geofenced search (``allowed``) and ``k=None`` always scan the allowed rows exactly in numpy
    (a geofence keeps few)."""

    def __init__(self, matrix: np.ndarray, faiss_min_photos: int = 50000, faiss_ef_search: int = 128,
                 faiss_index: str = "flat") -> None:
        if faiss_index not in FAISS_INDEXES:
            raise ValueError(f"faiss_index must be one of {FAISS_INDEXES}, got {faiss_index!r}")
        self.matrix = np.ascontiguousarray(matrix, dtype=np.float32)
        self._faiss = None
        self.backend = "exact"
        if self.matrix.shape[0] >= faiss_min_photos and self.matrix.shape[0] > 0:
            try:  # optional accelerator
                import faiss  # type: ignore[import-not-found]

                from shared.scenedb.threads import apply_limit_to_faiss

                apply_limit_to_faiss(faiss)  # the composition root's thread limit, if it set one
                if faiss_index == "hnsw":
                    index = faiss.IndexHNSWFlat(self.matrix.shape[1], 32, faiss.METRIC_INNER_PRODUCT)
                    index.hnsw.efConstruction = 80
                    index.add(self.matrix)
                    index.hnsw.efSearch = int(faiss_ef_search)
                else:
                    index = faiss.IndexFlatIP(self.matrix.shape[1])
                    index.add(self.matrix)
                self._faiss = index
                self.backend = f"faiss-{faiss_index}"
                log.info("global index: faiss %s over %d photos", faiss_index, self.matrix.shape[0])
            except ImportError:
                log.info("faiss not installed: exact numpy search over %d photos", self.matrix.shape[0])

    def __len__(self) -> int:
        return int(self.matrix.shape[0])

    def search(
        self, query: np.ndarray, k: int | None, allowed: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Top-``k`` photo indices and similarities (best first). ``allowed`` is an optional
        boolean mask over photos (geofence); ``k=None`` returns every allowed photo."""
        n = len(self)
        if n == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.float32)
        q = np.asarray(query, dtype=np.float32).ravel()
        if self._faiss is not None and allowed is None and k is not None:
            sims, idx = self._faiss.search(q[None, :].copy(), min(k, n))
            keep = idx[0] >= 0
            return idx[0][keep].astype(np.int64), sims[0][keep]
        sims = self.matrix @ q
        if allowed is not None:
            sims = np.where(allowed, sims, -np.inf)
        count = int(np.count_nonzero(np.isfinite(sims)))
        kk = count if k is None else min(k, count)
        if kk <= 0:
            return np.zeros(0, np.int64), np.zeros(0, np.float32)
        if kk < n:
            top = np.argpartition(-sims, kk - 1)[:kk]
        else:
            top = np.arange(n)
        top = top[np.argsort(-sims[top], kind="stable")]
        top = top[np.isfinite(sims[top])][:kk]
        return top.astype(np.int64), sims[top].astype(np.float32)
