"""Camera and rotation geometry, with one set of conventions used everywhere (GUIDE section 2).

- Camera: OpenCV pinhole, x right, y down, z forward; K is 3x3 in pixels.
- Pixels are continuous: pixel (column i, row j) covers [i, i+1) x [j, j+1), centre (i+0.5, j+0.5).
  A point projects to u = fx x/z + cx, v = fy y/z + cy.
- A pose (R, t) maps object coordinates to the camera: x_cam = R @ x_obj + t.
- Quaternions are (w, x, y, z).
- Cropping at (x0, y0) then resizing by s: cx' = s (cx - x0), fx' = s fx (same for y).

Functions accept numpy arrays or torch tensors where a model or a loss needs them (marked "np/torch");
the rest are numpy only. Batched inputs carry leading dimensions (...).
"""

from __future__ import annotations

import numpy as np
import torch


def _lib(x):
    """numpy or torch, whichever `x` belongs to (so one formula serves both)."""
    return torch if isinstance(x, torch.Tensor) else np


def check_intrinsics(K) -> None:
    """Raise a clear ValueError unless K is a finite (..., 3, 3) matrix with positive focal lengths."""
    shape = tuple(K.shape)
    if len(shape) < 2 or shape[-2:] != (3, 3):
        raise ValueError(f"K must have shape (3, 3) (or (..., 3, 3)), got {shape}")
    Kn = K.detach().cpu().numpy() if isinstance(K, torch.Tensor) else np.asarray(K)
    if not np.all(np.isfinite(Kn)):
        raise ValueError("K contains NaN or inf; pass a finite pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]]")
    if np.any(Kn[..., 0, 0] <= 0) or np.any(Kn[..., 1, 1] <= 0):
        raise ValueError(
            f"K must have positive focal lengths fx = K[0,0], fy = K[1,1]; got fx={Kn[..., 0, 0]}, fy={Kn[..., 1, 1]}"
        )


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) float64 pinhole matrix."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def project(points, K):
    """Camera-frame points to continuous pixel coordinates (np/torch).

    points: (..., 3) camera frame, z > 0;  K: (3, 3) or (..., 3, 3).
    Returns uv (..., 2) and z (...,).
    """
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    fx, fy, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]
    if K.ndim > 2:  # batched K broadcasts over the points axis
        fx, fy, cx, cy = (a[..., None] for a in (fx, fy, cx, cy))
    u = fx * x / z + cx
    v = fy * y / z + cy
    return _lib(points).stack([u, v], -1), z


def backproject(uv, depth, K):
    """Continuous pixel coordinates plus depth to camera-frame points (np/torch).

    uv: (..., 2) pixels (a pixel centre is i + 0.5);  depth: (...,) z in metres;  K: (3, 3) or (..., 3, 3).
    Returns (..., 3): ((u - cx)/fx, (v - cy)/fy, 1) * z.
    """
    fx, fy, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]
    if K.ndim > 2:
        fx, fy, cx, cy = (a[..., None] for a in (fx, fy, cx, cy))
    x = (uv[..., 0] - cx) / fx * depth
    y = (uv[..., 1] - cy) / fy * depth
    return _lib(uv).stack([x, y, depth], -1)


def pixel_centres(width: int, height: int) -> np.ndarray:
    """(H, W, 2) float64 continuous coordinates (u, v) of every pixel centre: (i + 0.5, j + 0.5)."""
    u = np.arange(width) + 0.5
    v = np.arange(height) + 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], -1)


def crop_intrinsics(K, x0: float, y0: float, scale: float = 1.0) -> np.ndarray:
    """Intrinsics of the image cropped at top-left (x0, y0) (continuous pixels) then resized by `scale`.

    A crop of side S resized to side s uses scale = s / S. The same ray passes through pixel u in the
    original image and through s (u - x0) in the crop.
    """
    check_intrinsics(np.asarray(K))
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, 0] *= scale
    K2[1, 1] *= scale
    K2[0, 2] = scale * (K2[0, 2] - x0)
    K2[1, 2] = scale * (K2[1, 2] - y0)
    K2[0, 1] *= scale  # skew, 0 for our cameras
    return K2


def transform(points, R, t):
    """x' = R x + t for points (..., N, 3), R (..., 3, 3), t (..., 3) (np/torch)."""
    return points @ _lib(points).swapaxes(R, -1, -2) + t[..., None, :]


def make_viewmat(R, t) -> np.ndarray:
    """4x4 world(object)-to-camera matrix [[R, t], [0, 1]] (float64)."""
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = t
    return M


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """World-to-camera 4x4 for an OpenCV camera at `eye` looking at `target`.

    The image's "up" (-y in OpenCV) is as close to the world `up` as the view allows.
    """
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, -up)  # OpenCV: x right = forward x down, with down = -up
    if np.linalg.norm(x) < 1e-8:  # looking straight along up: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], 0)  # rows are the camera axes in world coordinates
    return make_viewmat(R, -R @ eye)


# --- rotations -------------------------------------------------------------------------------------


def quat_to_matrix(q):
    """(w, x, y, z) quaternions (..., 4), normalised here, to rotation matrices (..., 3, 3) (np/torch)."""
    lib = _lib(q)
    n = lib.sqrt((q * q).sum(-1, keepdims=True)) if lib is np else q.norm(dim=-1, keepdim=True)
    w, x, y, z = (q / n)[..., 0], (q / n)[..., 1], (q / n)[..., 2], (q / n)[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return lib.stack([lib.stack(r, -1) for r in rows], -2)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) to unit quaternions (..., 4), (w, x, y, z) with w >= 0.

    Shepperd's method: pick the largest of (w, x, y, z) to divide by, so it is stable for every rotation.
    """
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cands = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], 1)
    k = cands.argmax(1)
    q = np.empty((len(m), 4))
    for i in range(len(m)):
        a = m[i]
        if k[i] == 0:
            s = 2 * np.sqrt(1 + tr[i])
            q[i] = [s / 4, (a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s]
        elif k[i] == 1:
            s = 2 * np.sqrt(1 + a[0, 0] - a[1, 1] - a[2, 2])
            q[i] = [(a[2, 1] - a[1, 2]) / s, s / 4, (a[0, 1] + a[1, 0]) / s, (a[0, 2] + a[2, 0]) / s]
        elif k[i] == 2:
            s = 2 * np.sqrt(1 + a[1, 1] - a[0, 0] - a[2, 2])
            q[i] = [(a[0, 2] - a[2, 0]) / s, (a[0, 1] + a[1, 0]) / s, s / 4, (a[1, 2] + a[2, 1]) / s]
        else:
            s = 2 * np.sqrt(1 + a[2, 2] - a[0, 0] - a[1, 1])
            q[i] = [(a[1, 0] - a[0, 1]) / s, (a[0, 2] + a[2, 0]) / s, (a[1, 2] + a[2, 1]) / s, s / 4]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def axis_angle_to_matrix(axis, angle) -> np.ndarray:
    """Rodrigues: rotation by `angle` radians about `axis` (3,), as a (3, 3) float64 matrix."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def rot_x(a: float) -> np.ndarray:
    return axis_angle_to_matrix([1, 0, 0], a)


def rot_y(a: float) -> np.ndarray:
    return axis_angle_to_matrix([0, 1, 0], a)


def rot_z(a: float) -> np.ndarray:
    return axis_angle_to_matrix([0, 0, 1], a)


def random_rotation(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Uniform random rotation(s) on SO(3): a normalised 4D Gaussian is a uniform unit quaternion.

    Returns (3, 3) if n is None else (n, 3, 3).
    """
    q = rng.standard_normal((1 if n is None else n, 4))
    R = quat_to_matrix(q)
    return R[0] if n is None else R


def rotation_angle_deg(R1, R2) -> np.ndarray:
    """Geodesic angle between rotations (..., 3, 3), in degrees; the arccos argument is clipped to [-1, 1]."""
    M = np.swapaxes(np.asarray(R1), -1, -2) @ np.asarray(R2)
    c = (np.trace(M, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


# --- boxes -----------------------------------------------------------------------------------------


def box_corners(size) -> np.ndarray:
    """The 8 corners (8, 3) of an axis-aligned box of side lengths `size` (3,) centred at the origin.

    Corner k has sign pattern (bit 2, bit 1, bit 0) of k over (x, y, z): k = 0 is (-,-,-), k = 7 is (+,+,+);
    so corners k and k ^ 1 differ in z, k ^ 2 in y, k ^ 4 in x (the 12 edges are the pairs one bit apart).
    """
    size = np.asarray(size, dtype=np.float64)
    signs = np.array([[(k >> 2) & 1, (k >> 1) & 1, k & 1] for k in range(8)], dtype=np.float64) * 2 - 1
    return signs * size / 2


BOX_EDGES = [(a, a ^ (1 << b)) for a in range(8) for b in range(3) if not a & (1 << b)]
"""The 12 edges of `box_corners` as index pairs."""
