"""Plotting helpers (matplotlib): image grids, NOCS maps, coloured point clouds, pose axes and 3D boxes.

Every function draws into a matplotlib Axes (made for you when `ax` is None) and returns it, so figures compose.
Images are (H, W, 3) floats in [0, 1] or (3, H, W) tensors; poses follow the README's "Conventions" (x_cam = R x_obj + t).
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from .geometry import BOX_EDGES, box_corners, project

AXIS_COLOURS = ("tab:red", "tab:green", "tab:blue")  # x, y, z


def to_image(x) -> np.ndarray:
    """A (3, H, W) / (H, W, 3) tensor or array, or a (1, H, W) / (H, W) map, as a numpy image."""
    a = x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)
    if a.ndim == 3 and a.shape[0] in (1, 3) and a.shape[-1] not in (1, 3):
        a = np.moveaxis(a, 0, -1)
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    return a


def image_grid(images, titles=None, ncols: int | None = None, size: float = 1.6, cmap=None):
    """Show a list of images in a grid; returns the Figure."""
    n = len(images)
    ncols = ncols or min(n, 6)
    nrows = int(np.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(size * ncols, size * nrows), squeeze=False)
    for k, ax in enumerate(axes.flat):
        ax.axis("off")
        if k < n:
            img = to_image(images[k])
            ax.imshow(img, cmap=cmap if img.ndim == 2 else None, interpolation="nearest")
            if titles is not None:
                ax.set_title(str(titles[k]), fontsize=8)
    fig.tight_layout()
    return fig


def nocs_image(nocs, mask=None, background: float = 1.0) -> np.ndarray:
    """A NOCS map (H, W, 3) in [0, 1] as an RGB image (x -> red, y -> green, z -> blue), background white."""
    img = np.clip(to_image(nocs).astype(np.float64), 0, 1)
    if mask is not None:
        m = to_image(mask).astype(bool)
        img = np.where(m[..., None], img, background)
    return img


def plot_points(points, colours=None, values=None, ax=None, s: float = 2.0, elev=-70, azim=-90, title=None):
    """3D scatter of points (N, 3) coloured by RGB `colours` (N, 3) or a scalar `values` (N,) (viridis).

    The default view looks along the camera's +z with y down, as the image does.
    """
    p = to_image(points)
    if ax is None:
        fig = plt.figure(figsize=(3, 3))
        ax = fig.add_subplot(projection="3d")
    c = np.clip(to_image(colours), 0, 1) if colours is not None else values
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=c, s=s, cmap=None if colours is not None else "viridis", depthshade=False)
    ax.view_init(elev=elev, azim=azim)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_zticks([])
    ax.set_box_aspect(np.ptp(p, 0) + 1e-9)
    if title:
        ax.set_title(title, fontsize=8)
    return ax


def draw_pose(ax, R, t, size, K, colour="yellow", axes: bool = True, lw: float = 1.2, label=None):
    """Draw the 3D bounding box (size (3,) m) and the object's axes at pose (R, t) projected through K.

    The axes start at the box centre and reach to the box faces: x red, y green, z blue.
    """
    R, t, size, K = (np.asarray(to_image(a), dtype=np.float64) for a in (R, t, size, K))
    corners = box_corners(size) @ R.T + t
    uv, z = project(corners, K)
    for k, (a, b) in enumerate(BOX_EDGES):
        if z[a] > 0 and z[b] > 0:
            ax.plot(uv[[a, b], 0], uv[[a, b], 1], color=colour, lw=lw, label=label if k == 0 else None)
    if axes:
        ends = np.concatenate([np.zeros((1, 3)), np.diag(size / 2)]) @ R.T + t
        e_uv, e_z = project(ends, K)
        if np.all(e_z > 0):
            for i in range(3):
                ax.plot(e_uv[[0, i + 1], 0], e_uv[[0, i + 1], 1], color=AXIS_COLOURS[i], lw=lw + 0.6)
    return ax


def show_pose(image, R, t, size, K, ax=None, title=None, pred=None):
    """The image with the ground-truth box (green) and optionally a predicted pose `pred` = (R, t, size) (magenta)."""
    img = to_image(image)
    if ax is None:
        _, ax = plt.subplots(figsize=(2.5, 2.5))
    ax.imshow(img, interpolation="nearest")
    draw_pose(ax, R, t, size, K, colour="lime", label="true")
    if pred is not None:
        draw_pose(ax, *pred, K, colour="magenta", axes=True, label="predicted")
    ax.set_xlim(0, img.shape[1])
    ax.set_ylim(img.shape[0], 0)
    ax.axis("off")
    if title:
        ax.set_title(title, fontsize=8)
    return ax


def plot_curves(log: dict, ax=None, title=None, logy: bool = True):
    """Training curves: `log` maps a name to a list of values (or (steps, values))."""
    if ax is None:
        _, ax = plt.subplots(figsize=(4, 2.6))
    for name, v in log.items():
        if isinstance(v, tuple):
            ax.plot(v[0], v[1], label=name)
        else:
            ax.plot(v, label=name)
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.legend(fontsize=7)
    if title:
        ax.set_title(title, fontsize=9)
    return ax
