"""Figures of teach-and-repeat data in the thesis's style (Figs 3.6, 3.9-3.11) and envelope cost maps.

Localisation quality is drawn blue below 20 and red above 80 matched landmarks. Each route is shown
in plan view (world x east, y north) and unrolled, arc length along the path against the signed
cross-track error, where the seven repeats appear as horizontal rows. Matplotlib with Agg only.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

VMIN, VMAX, CMAP = 20.0, 80.0, "jet"  # thesis colour scale of matched landmarks


def _plan(ax, path_xy, xy, values, title):
    ax.plot(path_xy[:, 0], path_xy[:, 1], "-", color="0.6", lw=0.8)
    sc = ax.scatter(xy[:, 0], xy[:, 1], c=np.clip(values, VMIN, VMAX), cmap=CMAP, vmin=VMIN, vmax=VMAX, s=5)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.tick_params(labelsize=7)
    return sc


def _unrolled(ax, s, d, values):
    ax.scatter(s, d, c=np.clip(values, VMIN, VMAX), cmap=CMAP, vmin=VMIN, vmax=VMAX, s=7, marker="s")
    ax.set_xlabel("distance along path (m)", fontsize=7)
    ax.set_ylabel("cross-track d (m)", fontsize=7)
    ax.tick_params(labelsize=7)


def quality_figure(file: Path, path_xy: np.ndarray, xy: np.ndarray, s: np.ndarray, d: np.ndarray,
                   panels: dict[str, np.ndarray], title: str) -> None:
    """One column per panel (ground truth, then each model's predicted mean), plan view over unrolled.

    Args:
      path_xy: (P, 2) taught path. xy: (n, 2) repeat positions. s, d: (n,) their projection.
      panels: name -> (n,) matched landmarks (measured or predicted).
    """
    fig, axes = plt.subplots(2, len(panels), figsize=(3.6 * len(panels), 6.2), squeeze=False,
                             gridspec_kw={"height_ratios": [3, 1.2]})
    for col, (name, values) in enumerate(panels.items()):
        sc = _plan(axes[0, col], path_xy, xy, values, name)
        _unrolled(axes[1, col], s, d, values)
    fig.colorbar(sc, ax=axes[0, :].tolist(), shrink=0.7, label="matched landmarks")
    fig.suptitle(title, fontsize=10)
    fig.savefig(file, dpi=130)
    plt.close(fig)


def routes_figure(file: Path, routes: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]) -> None:
    """Fig 3.6: measured quality of all repeats of each route; routes: name -> (path_xy, xy, y)."""
    fig, axes = plt.subplots(1, len(routes), figsize=(5 * len(routes), 4.5), squeeze=False)
    for ax, (name, (path_xy, xy, y)) in zip(axes[0], routes.items()):
        sc = _plan(ax, path_xy, xy, y, f"Route {name}: measured inliers, all repeats")
    fig.colorbar(sc, ax=axes[0].tolist(), shrink=0.8, label="matched landmarks")
    fig.savefig(file, dpi=130)
    plt.close(fig)


def costmap_figure(file: Path, mean: np.ndarray, std: np.ndarray, extent, path_xy: np.ndarray,
                   title: str, threshold: float = 25.0) -> None:
    """Predicted envelope: mean with the threshold contour, and standard deviation."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    im = axes[0].imshow(mean, extent=extent, origin="upper", cmap=CMAP, vmin=VMIN, vmax=VMAX)
    if np.any(np.isfinite(mean)):
        h, w = mean.shape
        xs = np.linspace(extent[0], extent[1], w)
        ys = np.linspace(extent[3], extent[2], h)
        axes[0].contour(xs, ys, np.nan_to_num(mean, nan=0.0), levels=[threshold], colors="k", linewidths=0.6)
    fig.colorbar(im, ax=axes[0], shrink=0.7, label=f"predicted matches (contour: {threshold:g})")
    im = axes[1].imshow(std, extent=extent, origin="upper", cmap="viridis")
    fig.colorbar(im, ax=axes[1], shrink=0.7, label="predictive std")
    for ax, name in zip(axes, ("mean", "std")):
        ax.plot(path_xy[:, 0], path_xy[:, 1], "w-", lw=0.5)
        ax.set_title(f"{title}: {name}", fontsize=9)
        ax.set_xlabel("x east (m)", fontsize=7)
        ax.set_ylabel("y north (m)", fontsize=7)
        ax.set_aspect("equal")
    fig.savefig(file, dpi=130)
    plt.close(fig)


def keyframes_figure(file: Path, images: list[np.ndarray], keypoints: list[np.ndarray],
                     matched: list[np.ndarray], titles: list[str]) -> None:
    """Figs 3.7-3.8: keyframes with their landmarks (red) and those matched by a repeat (green)."""
    fig, axes = plt.subplots(1, len(images), figsize=(4.2 * len(images), 3.4), squeeze=False)
    for ax, img, kp, ok, t in zip(axes[0], images, keypoints, matched, titles):
        ax.imshow(img[..., ::-1])
        ax.scatter(kp[:, 0], kp[:, 1], s=6, facecolors="none", edgecolors="r", lw=0.6)
        ax.scatter(kp[ok, 0], kp[ok, 1], s=6, c="lime")
        ax.set_title(t, fontsize=8)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(file, dpi=120)
    plt.close(fig)
