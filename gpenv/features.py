"""Input features of the localisation envelope (thesis eq 3.1): x = [b, d, c].

- b: bag-of-words appearance of a keyframe. The vocabulary clusters binary (ORB) descriptors by
  k-majority, the k-means of Hamming space (assign each descriptor to its nearest word in Hamming
  distance, then set each bit of a word to the majority of its members); b is the L1-normalised
  histogram of a keyframe's words, optionally tf-idf weighted before normalising.
- d: signed cross-track error, metres, positive to the RIGHT of the direction of travel.
- c: curvature of a cubic spline fitted to the taught path by arc length, 1/m, left turns positive.

Everything works on plain numpy arrays; nothing here knows about the simulator.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial import cKDTree


def _check_descriptors(desc, name: str = "descriptors") -> np.ndarray:
    desc = np.asarray(desc)
    if desc.ndim != 2 or desc.dtype != np.uint8:
        raise ValueError(f"{name} must be packed binary descriptors (N, bytes) uint8, "
                         f"got shape {desc.shape} dtype {desc.dtype}")
    return desc


def unpack_bits(desc: np.ndarray) -> np.ndarray:
    """Packed descriptors `(N, B)` uint8 to bits `(N, 8 B)` float32 in {0, 1}."""
    return np.unpackbits(_check_descriptors(desc), axis=1).astype(np.float32)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distances `(N, K)` between packed descriptors `a (N, B)` and `b (K, B)`."""
    ba, bb = unpack_bits(a), unpack_bits(_check_descriptors(b, "words"))
    if ba.shape[1] != bb.shape[1]:
        raise ValueError(f"descriptor lengths differ: {a.shape[1]} and {b.shape[1]} bytes")
    return ba.sum(1)[:, None] + bb.sum(1)[None, :] - 2.0 * (ba @ bb.T)


@dataclasses.dataclass(frozen=True)
class Vocabulary:
    """Visual words (K of them) and optional inverse document frequencies."""

    words: np.ndarray  # (K, B) uint8 packed binary centres
    idf: np.ndarray | None = None  # (K,) float64, log(N_docs / (1 + docs containing the word))

    @property
    def size(self) -> int:
        return len(self.words)


def build_vocabulary(descriptors: np.ndarray, n_words: int, *, iterations: int = 15, seed: int = 0,
                     max_descriptors: int = 50_000) -> Vocabulary:
    """k-majority clustering of binary descriptors `(N, B)` uint8 into `n_words` words.

    Seeds by k-means++ on Hamming distance, then alternates nearest-word assignment and per-bit
    majority votes for `iterations` rounds; an emptied word is reseeded on the worst-fit descriptor.
    At most `max_descriptors` (a seeded random subset) are clustered.
    """
    desc = _check_descriptors(descriptors)
    if not 2 <= n_words <= len(desc):
        raise ValueError(f"n_words must lie in [2, number of descriptors={len(desc)}], got {n_words}")
    rng = np.random.default_rng(seed)
    if len(desc) > max_descriptors:
        desc = desc[rng.choice(len(desc), max_descriptors, replace=False)]
    bits = unpack_bits(desc)
    centres = _kmeanspp(bits, n_words, rng)
    for _ in range(iterations):
        dist = _bit_distances(bits, centres)
        label = np.argmin(dist, 1)
        for k in range(n_words):
            members = bits[label == k]
            if len(members):
                centres[k] = (members.mean(0) > 0.5).astype(np.float32)
            else:
                centres[k] = bits[np.argmax(dist[np.arange(len(bits)), label])]
    return Vocabulary(np.packbits(centres.astype(np.uint8), axis=1))


def _bit_distances(bits: np.ndarray, centres: np.ndarray) -> np.ndarray:
    return bits.sum(1)[:, None] + centres.sum(1)[None, :] - 2.0 * (bits @ centres.T)


def _kmeanspp(bits: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    centres = [bits[rng.integers(len(bits))]]
    closest = _bit_distances(bits, centres[0][None])[:, 0]
    for _ in range(k - 1):
        p = closest**2 / max(float(np.sum(closest**2)), 1e-12)
        centres.append(bits[rng.choice(len(bits), p=p)])
        closest = np.minimum(closest, _bit_distances(bits, centres[-1][None])[:, 0])
    return np.stack(centres).astype(np.float32)


def assign_words(vocab: Vocabulary, descriptors: np.ndarray) -> np.ndarray:
    """Index `(N,)` of the nearest word (Hamming) of every descriptor."""
    desc = _check_descriptors(descriptors)
    if len(desc) == 0:
        return np.zeros(0, np.int64)
    return np.argmin(hamming(desc, vocab.words), 1)


def with_idf(vocab: Vocabulary, documents: list[np.ndarray]) -> Vocabulary:
    """The vocabulary with idf weights from `documents` (each an `(N_i, B)` descriptor array)."""
    if not documents:
        raise ValueError("documents must hold at least one descriptor array, got none")
    present = np.zeros(vocab.size)
    for doc in documents:
        present[np.unique(assign_words(vocab, doc))] += 1
    return dataclasses.replace(vocab, idf=np.log(len(documents) / (1.0 + present)) + 1.0)


def bow_vector(vocab: Vocabulary, descriptors: np.ndarray, *, use_idf: bool = False) -> np.ndarray:
    """Bag-of-words of one image `(K,)` float64, summing to 1 (all zeros for an image without features).

    Term frequencies, times the idf weights when `use_idf` (the vocabulary must then carry them).
    """
    if use_idf and vocab.idf is None:
        raise ValueError("use_idf=True needs a vocabulary with idf weights (see with_idf)")
    hist = np.bincount(assign_words(vocab, descriptors), minlength=vocab.size).astype(np.float64)
    if use_idf:
        hist *= vocab.idf
    total = hist.sum()
    return hist / total if total > 0 else hist


@dataclasses.dataclass(frozen=True)
class PathSpline:
    """A planar path as a cubic spline `(x(s), y(s))` in its arc length `s` (metres)."""

    spline: CubicSpline  # s (n,) -> (n, 2)
    length: float  # metres
    dense_s: np.ndarray  # (m,) arc lengths of a dense resampling, for projection
    dense_xy: np.ndarray  # (m, 2)

    @staticmethod
    def fit(points: np.ndarray, *, step: float = 0.05) -> "PathSpline":
        """Fits a spline through ordered path points `(n, 2)`, n >= 4, parameterised by arc length.

        The chord-length parameter of the first fit is replaced by the arc length of that fit.
        """
        pts = np.asarray(points, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 4:
            raise ValueError(f"points must be an ordered path (n >= 4, 2), got shape {pts.shape}")
        chord = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        if np.any(chord <= 0):
            raise ValueError("points must not repeat consecutively (zero-length step found)")
        s = np.concatenate([[0.0], np.cumsum(chord)])
        for _ in range(2):
            spline = CubicSpline(s, pts, bc_type="natural")
            t = np.linspace(0, s[-1], 20 * len(s))
            speed = np.linalg.norm(spline(t, 1), axis=1)
            arc = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t))])
            s = np.interp(s, t, arc)
        spline = CubicSpline(s, pts, bc_type="natural")
        dense_s = np.linspace(0, s[-1], max(2, int(np.ceil(s[-1] / step)) + 1))
        return PathSpline(spline, float(s[-1]), dense_s, spline(dense_s))

    def position(self, s: np.ndarray) -> np.ndarray:
        return self.spline(np.clip(s, 0, self.length))

    def tangent(self, s: np.ndarray) -> np.ndarray:
        """Unit tangents `(m, 2)` at arc lengths `s` (m,)."""
        t = self.spline(np.clip(s, 0, self.length), 1)
        return t / np.linalg.norm(t, axis=-1, keepdims=True)

    def curvature(self, s: np.ndarray) -> np.ndarray:
        """Signed curvature `(m,)` in 1/m (left turns positive) at arc lengths `s` (m,)."""
        s = np.clip(np.asarray(s, np.float64), 0, self.length)
        d1, d2 = self.spline(s, 1), self.spline(s, 2)
        cross = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
        return cross / np.linalg.norm(d1, axis=-1) ** 3

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length `(m,)` of the nearest path point and signed cross-track error `(m,)`, metres
        right of the direction of travel, of planar points `(m, 2)`."""
        pts = np.asarray(points, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise ValueError(f"points must have shape (m, 2), got {pts.shape}")
        _, k = cKDTree(self.dense_xy).query(pts)
        best_s, best_d2 = self.dense_s[k].copy(), np.full(len(pts), np.inf)
        for lo in (k - 1, k):  # refine on the two segments around the nearest sample
            lo = np.clip(lo, 0, len(self.dense_s) - 2)
            a, b = self.dense_xy[lo], self.dense_xy[lo + 1]
            t = np.clip(np.sum((pts - a) * (b - a), 1) / np.sum((b - a) ** 2, 1), 0, 1)
            d2 = np.sum((a + t[:, None] * (b - a) - pts) ** 2, 1)
            better = d2 < best_d2
            best_s[better] = (self.dense_s[lo] + t * (self.dense_s[lo + 1] - self.dense_s[lo]))[better]
            best_d2[better] = d2[better]
        w = pts - self.position(best_s)
        tan = self.tangent(best_s)
        return best_s, w[:, 0] * tan[:, 1] - w[:, 1] * tan[:, 0]


def path_curvature(points: np.ndarray) -> np.ndarray:
    """Curvature `(n,)` (1/m, left positive) of a spline fitted to path points `(n, 2)`, at them."""
    path = PathSpline.fit(points)
    s, _ = path.project(np.asarray(points, np.float64))
    return path.curvature(s)


def cross_track(path_points: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Signed cross-track error `(m,)`, metres right of travel, of points `(m, 2)` from a path `(n, 2)`."""
    return PathSpline.fit(path_points).project(points)[1]


MODELS = ("bow", "dap", "no_appearance")


def envelope_inputs(model: str, *, d: np.ndarray, c: np.ndarray, bow: np.ndarray | None = None,
                    s: np.ndarray | None = None) -> tuple[np.ndarray, tuple[int, ...]]:
    """GP inputs `(N, D)` and block sizes of one model.

    `bow` (thesis, x = [b, d, c]), `dap` (Churchill et al.: x = [s, d, c] with distance along the
    path instead of appearance) or `no_appearance` (x = [d, c]). Block sizes give one length scale
    each, e.g. (K, 1, 1) for bow.
    """
    d, c = np.asarray(d, np.float64).reshape(-1), np.asarray(c, np.float64).reshape(-1)
    if d.shape != c.shape:
        raise ValueError(f"d and c must have the same length, got {d.shape} and {c.shape}")
    if model == "bow":
        b = np.asarray(bow, np.float64) if bow is not None else None
        if b is None or b.ndim != 2 or len(b) != len(d):
            raise ValueError(f"model 'bow' needs bow of shape (N={len(d)}, K), got "
                             f"{None if b is None else b.shape}")
        return np.column_stack([b, d, c]), (b.shape[1], 1, 1)
    if model == "dap":
        if s is None or np.shape(s) != d.shape:
            raise ValueError(f"model 'dap' needs s of shape ({len(d)},), got {None if s is None else np.shape(s)}")
        return np.column_stack([s, d, c]), (1, 1, 1)
    if model == "no_appearance":
        return np.column_stack([d, c]), (1, 1)
    raise ValueError(f"model must be one of {MODELS}, got {model!r}")
