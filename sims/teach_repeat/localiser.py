"""Visual localiser of teach and repeat: ORB features, Hamming matching, RANSAC PnP.

A keyframe keeps every ORB keypoint and descriptor of its image (the bag-of-words sees them all)
and, for those the stereo camera can range (disparity f b / z of at least `min_disparity`), a 3D
landmark in the keyframe camera frame with stereo depth noise `sigma_z = z^2 sigma_disparity / (f b)`.
Localising a live image matches its descriptors to the keyframe landmarks (2-nearest-neighbour
Hamming search with a ratio test and one match per landmark), then solves PnP with RANSAC (EPnP
hypotheses, Levenberg-Marquardt refinement on the inliers); the localiser's score, the thesis's y,
is the number of RANSAC inliers.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from sims.teach_repeat.renderer import Camera, Frame


@dataclasses.dataclass(frozen=True)
class LocaliserConfig:
    """ORB, matching and PnP settings (pixels unless stated)."""

    n_features: int = 500
    scale_factor: float = 1.2
    n_levels: int = 8
    fast_threshold: int = 20  # grey levels
    ratio: float = 0.8  # Lowe ratio between best and second-best Hamming distance
    max_hamming: int = 64  # bits
    ransac_px: float = 3.0  # inlier reprojection error
    ransac_iterations: int = 200
    min_matches: int = 6  # below this PnP is not attempted and the score is 0
    baseline: float = 0.12  # metres, stereo baseline (Bumblebee XB2 short pair)
    min_disparity: float = 1.0  # pixels; farther points (z > f b / min_disparity) get no landmark
    disparity_sigma: float = 0.1  # pixels, stereo matching noise

    def __post_init__(self):
        if self.n_features < 10 or not 0 < self.ratio <= 1 or not self.ransac_px > 0:
            raise ValueError(f"LocaliserConfig needs n_features >= 10, ratio in (0, 1] and ransac_px > 0, got {self}")
        if self.min_matches < 4 or not self.min_disparity > 0 or not self.baseline > 0:
            raise ValueError(f"LocaliserConfig needs min_matches >= 4, min_disparity > 0 and baseline > 0, got {self}")

    def max_depth(self, camera: Camera) -> float:
        """Stereo range in metres: the depth at which disparity falls to `min_disparity`."""
        return camera.focal * self.baseline / self.min_disparity


def orb_features(gray: np.ndarray, cfg: LocaliserConfig) -> tuple[np.ndarray, np.ndarray]:
    """ORB keypoints `(M, 2)` float32 pixels and descriptors `(M, 32)` uint8 of a grey image."""
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"gray must be an (H, W) uint8 image, got {gray.shape} {gray.dtype}")
    orb = cv2.ORB_create(nfeatures=cfg.n_features, scaleFactor=cfg.scale_factor, nlevels=cfg.n_levels,
                         fastThreshold=cfg.fast_threshold)
    kps, desc = orb.detectAndCompute(gray, None)
    if desc is None:
        return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
    return np.array([k.pt for k in kps], np.float32), desc


@dataclasses.dataclass(frozen=True)
class Keyframe:
    """A taught keyframe (M features)."""

    pose: np.ndarray  # (3,) world (x, y, yaw) where it was taken
    s: float  # arc length along the taught route, metres
    keypoints: np.ndarray  # (M, 2) float32 pixels
    descriptors: np.ndarray  # (M, 32) uint8
    points: np.ndarray  # (M, 3) float64 landmarks in the keyframe camera frame, NaN without depth

    @property
    def has_landmark(self) -> np.ndarray:
        return np.isfinite(self.points[:, 2])


def make_keyframe(frame: Frame, camera: Camera, pose, s: float, cfg: LocaliserConfig,
                  rng: np.random.Generator) -> Keyframe:
    """Detects features of a teach frame and lifts them to 3D with the rendered depth."""
    kp, desc = orb_features(frame.gray, cfg)
    # nearest surface in a 3x3 window: a corner on a silhouette belongs to the foreground
    near = cv2.erode(frame.depth, np.ones((3, 3), np.uint8))
    ij = np.clip(np.round(kp).astype(int), 0, [camera.width - 1, camera.height - 1])
    z = near[ij[:, 1], ij[:, 0]].astype(np.float64)
    ok = np.isfinite(z) & (z < cfg.max_depth(camera))
    z = np.where(ok, z, 0.0)
    sigma = z**2 * cfg.disparity_sigma / (camera.focal * cfg.baseline)
    z = np.where(ok, z + sigma * rng.standard_normal(z.shape), np.nan)
    rays = np.concatenate([(kp - camera.K[:2, 2]) / camera.focal, np.ones((len(kp), 1))], 1)
    return Keyframe(np.asarray(pose, np.float64), float(s), kp, desc, rays * z[:, None])


@dataclasses.dataclass(frozen=True)
class Localisation:
    n_matches: int  # descriptor matches to keyframe landmarks after the ratio test
    n_inliers: int  # RANSAC PnP inliers: the localisation score y
    rotation: np.ndarray  # (3, 3) keyframe camera frame to live camera frame (identity on failure)
    translation: np.ndarray  # (3,) metres, same convention, X_live = R X_kf + t
    inliers: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, int))  # (n_inliers,) keyframe feature indices

    @property
    def position(self) -> np.ndarray:
        """Live camera centre in the keyframe camera frame `(3,)` (x right, y down, z forward)."""
        return -self.rotation.T @ self.translation


def match(live_desc: np.ndarray, keyframe: Keyframe, cfg: LocaliserConfig) -> tuple[np.ndarray, np.ndarray]:
    """Indices `(n,)` of live features and of their matched keyframe features."""
    lm = np.nonzero(keyframe.has_landmark)[0]
    if len(lm) < 2 or len(live_desc) < 1:
        return np.zeros(0, int), np.zeros(0, int)
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(live_desc, keyframe.descriptors[lm], k=2)
    best: dict[int, tuple[int, int]] = {}
    for p in pairs:
        if len(p) == 2 and p[0].distance <= cfg.max_hamming and p[0].distance < cfg.ratio * p[1].distance:
            t = p[0].trainIdx
            if t not in best or p[0].distance < best[t][1]:
                best[t] = (p[0].queryIdx, p[0].distance)
    train = np.array(sorted(best), int)
    query = np.array([best[t][0] for t in train], int)
    return query, lm[train] if len(train) else np.zeros(0, int)


def localise(keyframe: Keyframe, gray: np.ndarray, camera: Camera, cfg: LocaliserConfig,
             seed: int = 0) -> Localisation:
    """Localises a live grey image against a keyframe; `seed` fixes the RANSAC sampling."""
    kp, desc = orb_features(gray, cfg)
    query, train = match(desc, keyframe, cfg)
    fail = Localisation(len(query), 0, np.eye(3), np.zeros(3))
    if len(query) < cfg.min_matches:
        return fail
    cv2.setRNGSeed(seed)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        keyframe.points[train].astype(np.float64), kp[query].astype(np.float64), camera.K, None,
        iterationsCount=cfg.ransac_iterations, reprojectionError=cfg.ransac_px, confidence=0.999,
        flags=cv2.SOLVEPNP_EPNP)
    if not ok or inliers is None:
        return fail
    inl = inliers.ravel()
    if len(inl) >= 6:  # EPnP on the consensus set, refined by Levenberg-Marquardt
        rvec, tvec = cv2.solvePnPRefineLM(keyframe.points[train][inl].astype(np.float64),
                                          kp[query][inl].astype(np.float64), camera.K, None, rvec, tvec)
    return Localisation(len(query), len(inl), cv2.Rodrigues(rvec)[0], tvec.ravel(), train[inl])
