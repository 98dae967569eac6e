"""Camera and rotation geometry, with one set of conventions used everywhere (stated below and in the README's "Conventions").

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
    x = np.cross(z, up)  # OpenCV: x = y cross z with y (down) = -up, i.e. x = z cross up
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


# --- 6D rotations and similarity fits (issue 4) ----------------------------------------------------
#
# The 6D representation (Zhou et al. 2019, "On the continuity of rotation representations") keeps the
# first two columns of R: 6D = [a1, a2] = [x column, y column]. Every 6-vector decodes to a rotation by
# Gram-Schmidt, and the map is continuous, which is why a network regresses it instead of a quaternion.
# The similarity fit is Umeyama 1991 ("Least-squares estimation of transformation parameters between two
# point patterns"), the NOCS baseline's pose-from-correspondences step.


def _normalize(v, eps: float = 1e-12):
    """v / |v| over the last axis (np/torch); |v| is clamped at eps so a zero vector gives 0, not NaN."""
    if isinstance(v, torch.Tensor):
        return v / v.norm(dim=-1, keepdim=True).clamp_min(eps)
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), eps)


def _cross(a, b):
    return torch.linalg.cross(a, b, dim=-1) if isinstance(a, torch.Tensor) else np.cross(a, b)


def rotation_6d_to_matrix(x, y_first=False):
    """Decode 6D rotations (..., 6) = [a1 (x column), a2 (y column)] into rotation matrices (..., 3, 3).

    LEGAU paper, sec. 3.7, eq. 7: R = [r1_hat, r2_hat, r1_hat x r2_hat] (Zhou et al. 2019: x-first); the model
    decodes y-first (below), which keeps the symmetry axis of y-symmetric objects exactly the supervised column.

    np/torch; the torch path is differentiable. Two orders (README, "Conventions"):
    - x-first (Zhou): x = a1/|a1|, z = normalize(x cross a2), y = z cross x.
    - y-first (GPV-Pose, AG-Pose): y = a2/|a2|, x = normalize(a1 - (a1.y) y), z = x cross y. The y column is
      exactly the normalised a2, so for y-symmetric categories a loss on a2 alone supervises all that matters.
      It is computed with cross products, z = normalize(a1 cross y), x = y cross z, which is the same frame
      (y cross (a1 cross y) = a1 - (a1.y) y) but stays orthonormal to rounding even when a1 is almost
      parallel to y, where the subtraction would cancel (the normal is also re-projected off the first axis).
    y_first: a bool for the whole batch, or a bool array/tensor of shape (...) choosing the order per sample.
    A zero or exactly parallel pair (a1, a2) has no frame; it decodes to a matrix with zero columns rather
    than NaN (a network output is never exactly degenerate).
    """
    if x.shape[-1] != 6:
        raise ValueError(f"6D rotations must have a last dimension of 6 ([x column, y column]), got {tuple(x.shape)}")
    a1, a2 = x[..., :3], x[..., 3:]
    lib = _lib(x)

    def unit_normal(e, v):
        # normalize(e cross v), re-projected off e: when v is nearly parallel to e the cross product cancels
        # and comes out slightly tilted toward e (by ~1e-3 in float32 at a 1e-4 angle); this removes the tilt.
        n = _normalize(_cross(e, v))
        return _normalize(n - (n * e).sum(-1)[..., None] * e)

    def x_first():
        cx = _normalize(a1)
        cz = unit_normal(cx, a2)
        return lib.stack([cx, _cross(cz, cx), cz], -1)  # columns

    def y_first_():
        cy = _normalize(a2)
        cz = -unit_normal(cy, a1)  # a1 cross y = -(y cross a1)
        return lib.stack([_cross(cy, cz), cy, cz], -1)

    if isinstance(y_first, bool):
        return y_first_() if y_first else x_first()
    flag = y_first if lib is np else torch.as_tensor(y_first, device=x.device)
    flag = flag.astype(bool) if lib is np else flag.bool()
    if tuple(flag.shape) != tuple(x.shape[:-1]):
        raise ValueError(
            f"y_first must be a bool or have the batch shape {tuple(x.shape[:-1])} of the 6D input, "
            f"got shape {tuple(flag.shape)}"
        )
    return lib.where(flag[..., None, None], y_first_(), x_first())


def matrix_to_rotation_6d(R):
    """Rotation matrices (..., 3, 3) to their 6D representation (..., 6) = [x column, y column] (np/torch).

    Decoding the result (either order) returns R.
    """
    if tuple(R.shape[-2:]) != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {tuple(R.shape)}")
    cols = [R[..., :, 0], R[..., :, 1]]
    return np.concatenate(cols, -1) if _lib(R) is np else torch.cat(cols, -1)


def _check_pairs(src, dst, weights, min_points: int = 3) -> None:
    """Clear errors for the inputs of `umeyama`: matching (..., N, 3) shapes, finite values, sane weights."""
    if type(src) is not type(dst) and (isinstance(src, torch.Tensor) or isinstance(dst, torch.Tensor)):
        raise TypeError("src and dst must both be numpy arrays or both torch tensors")
    if src.ndim < 2 or src.shape[-1] != 3:
        raise ValueError(f"src must have shape (..., N, 3), got {tuple(src.shape)}")
    if tuple(src.shape) != tuple(dst.shape):
        raise ValueError(
            f"src and dst must have the same shape (..., N, 3), got {tuple(src.shape)} and {tuple(dst.shape)}"
        )
    if src.shape[-2] < min_points:
        raise ValueError(f"a similarity fit needs at least {min_points} point pairs, got N = {src.shape[-2]}")
    lib = _lib(src)
    if not (bool(lib.isfinite(src).all()) and bool(lib.isfinite(dst).all())):
        raise ValueError("src or dst contains NaN or inf; drop those points (or give them weight 0) first")
    if weights is not None:
        if tuple(weights.shape) != tuple(src.shape[:-1]):
            raise ValueError(
                f"weights must have shape {tuple(src.shape[:-1])} (one per point), got {tuple(weights.shape)}"
            )
        if not bool(lib.isfinite(weights).all()) or bool((weights < 0).any()):
            raise ValueError("weights must be finite and >= 0")
        if bool((weights.sum(-1) <= 0).any()):
            raise ValueError("weights sum to 0: at least three points need a positive weight")


def _umeyama(src, dst, w):
    """Umeyama's closed form for (..., N, 3) pairs and normalised weights w (..., N), no input checks.

    Returns scale (...,), R (..., 3, 3), t (..., 3) and the weighted variance of src (...,).
    """
    lib = _lib(src)
    mu_s = (w[..., None] * src).sum(-2)
    mu_d = (w[..., None] * dst).sum(-2)
    xs = src - mu_s[..., None, :]
    xd = dst - mu_d[..., None, :]
    var_s = (w * (xs * xs).sum(-1)).sum(-1)
    cov = lib.swapaxes(xd * w[..., None], -1, -2) @ xs  # (..., 3, 3) = sum_i w_i xd_i xs_i^T
    if lib is np:
        U, D, Vh = np.linalg.svd(cov)
        d = np.sign(np.linalg.det(U) * np.linalg.det(Vh))
        S = np.stack([np.ones_like(d), np.ones_like(d), d], -1)
    else:
        U, D, Vh = torch.linalg.svd(cov)
        d = torch.sign(torch.linalg.det(U) * torch.linalg.det(Vh)).detach()
        S = torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1)
    R = U @ (S[..., :, None] * Vh)  # U diag(S) V^T
    scale = (D * S).sum(-1) / var_s
    t = mu_d - scale[..., None] * (R @ mu_s[..., None])[..., 0]
    return scale, R, t, var_s


def umeyama(src, dst, weights=None):
    """Least-squares similarity dst ~ scale * R @ src + t (Umeyama 1991), np/torch, batched over (...).

    src, dst: (..., N, 3) corresponding points (for the NOCS baseline: NOCS - 0.5 and camera-frame metres).
    weights: optional (..., N) >= 0; a point with weight 0 does not count at all.
    Returns scale (...,), R (..., 3, 3) with det +1, t (..., 3).

    The reflection fix: with the SVD U D V^T of the cross-covariance, R = U diag(1, 1, sign(det U det V)) V^T
    and scale = trace(D diag(...)) / var(src). Using det U det V (not the det of the covariance) keeps the fix
    right when the covariance has rank 2 (a planar src), where det(cov) = 0 says nothing. The torch path is
    differentiable (through the SVD; the gradient is finite while the singular values are distinct).
    Raises ValueError if src has (almost) no spread or is (almost) collinear: the rotation is undetermined.
    """
    _check_pairs(src, dst, weights)
    lib = _lib(src)
    if weights is None:
        w = src[..., 0] * 0 + 1.0 / src.shape[-2]
    else:
        w = weights / weights.sum(-1)[..., None]
    scale, R, t, var_s = _umeyama(src, dst, w)
    # Degeneracy: the second singular value of src's own covariance relative to the first.
    xs = src - (w[..., None] * src).sum(-2)[..., None, :]
    sv = (
        np.linalg.svd(np.swapaxes(xs * w[..., None], -1, -2) @ xs, compute_uv=False)
        if lib is np
        else torch.linalg.svdvals((xs * w[..., None]).transpose(-1, -2) @ xs).detach()
    )
    tiny = 1e3 * (np.finfo(np.float64).eps if src.dtype in (np.float64, torch.float64) else np.finfo(np.float32).eps)
    if bool((var_s <= 0).any()) or bool((sv[..., 1] <= tiny * sv[..., 0]).any()):
        raise ValueError(
            "src points are (almost) all equal or collinear: the rotation about their line is undetermined; "
            "give at least three non-collinear points"
        )
    return scale, R, t


def _auto_threshold(dst: np.ndarray) -> float:
    """Default RANSAC inlier distance: 0.1 x the median distance of dst to its coordinate-wise median.

    Robust to the outliers it is meant to reject, and in dst's own units (about 8 mm for the surface points of
    a 0.2 m object), so it works the same for metres or canonical units.
    """
    r = np.linalg.norm(dst - np.median(dst, 0), axis=-1)
    return 0.1 * float(np.median(r))


def ransac_umeyama(
    src, dst, *, seed, iters: int = 100, sample: int = 5, threshold: float | None = None, refine: int = 3
):
    """Robust similarity fit dst ~ s R src + t: RANSAC over `sample`-point Umeyama fits, then inlier refits.

    src, dst: (N, 3) numpy or torch (computed in float64 numpy; results come back as the input's type).
    seed: int or np.random.Generator (the same seed gives the same fit).
    iters: number of random `sample`-point hypotheses (all fitted at once, batched).
    threshold: inlier distance |dst - (s R src + t)| in dst's units; None -> `_auto_threshold(dst)`.
    refine: refit on the inliers and re-select them, up to this many times (stops when the set is stable).
    Returns scale (float or 0-d tensor), R (3, 3), t (3,), inlier_mask (N,) bool.

    Hypotheses are ranked by the MSAC cost sum_i min(r_i^2, threshold^2) (Torr and Zisserman 2000), which
    prefers the tighter of two hypotheses with equally many inliers. Unlike NOCS's reference code, R is the
    rotation itself (no transpose).
    """
    was_torch = isinstance(src, torch.Tensor)
    like = src if was_torch else None
    src = src.detach().cpu().double().numpy() if was_torch else np.asarray(src, dtype=np.float64)
    dst = dst.detach().cpu().double().numpy() if isinstance(dst, torch.Tensor) else np.asarray(dst, dtype=np.float64)
    if src.ndim != 2:
        raise ValueError(f"ransac_umeyama takes one point set src (N, 3) at a time, got {src.shape}")
    _check_pairs(src, dst, None, min_points=max(3, sample))
    if sample < 3:
        raise ValueError(f"sample must be >= 3 points per hypothesis (a similarity has 7 dof), got {sample}")
    n = len(src)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    thr = _auto_threshold(dst) if threshold is None else float(threshold)
    if not thr > 0:
        raise ValueError(f"threshold must be > 0 (an inlier distance in dst's units), got {thr}")

    # All hypotheses at once: iters x `sample` distinct indices (the smallest keys of a random permutation).
    idx = np.argpartition(rng.random((iters, n)), sample - 1, axis=1)[:, :sample]
    w = np.full((iters, sample), 1.0 / sample)
    with np.errstate(divide="ignore", invalid="ignore"):
        s, R, t, _ = _umeyama(src[idx], dst[idx], w)
        pred = s[:, None, None] * src[None] @ np.swapaxes(R, -1, -2) + t[:, None]
        r2 = ((dst[None] - pred) ** 2).sum(-1)  # (iters, N)
    r2 = np.where(np.isfinite(r2), r2, np.inf)  # a degenerate (collinear) sample scores as all outliers
    cost = np.minimum(r2, thr**2).sum(1)
    best = int(np.argmin(cost))
    inliers = r2[best] < thr**2

    for _ in range(refine + 1):
        if inliers.sum() < 3:
            raise ValueError(
                f"RANSAC found only {int(inliers.sum())} inliers within threshold {thr:.4g}: pass a larger "
                "threshold (in dst's units) or check that src and dst correspond"
            )
        w = np.full(int(inliers.sum()), 1.0 / inliers.sum())
        s_b, R_b, t_b, _ = _umeyama(src[inliers], dst[inliers], w)
        r2 = ((dst - s_b * src @ R_b.T - t_b) ** 2).sum(-1)
        new = r2 < thr**2
        if np.array_equal(new, inliers):
            break
        inliers = new
    if was_torch:
        as_t = lambda a: torch.as_tensor(a, dtype=like.dtype, device=like.device)
        return as_t(s_b), as_t(R_b), as_t(t_b), torch.as_tensor(inliers, device=like.device)
    return float(s_b), R_b, t_b, inliers


def pose_from_nocs(
    nocs, points, seed, *, iters: int = 100, threshold: float | None = None, size_quantile: float = 0.99
):
    """The NOCS baseline: pose and size from per-point NOCS by `ransac_umeyama`.

    nocs: (N, 3) NOCS values in [0, 1] (canonical coordinate + 0.5);  points: (N, 3) camera-frame metres.
    Returns R (3, 3), t (3,) metres (the box centre), size (3,) metres, scale (metres per canonical unit, the
    box diagonal) and the inlier mask (N,), so that points ~ scale R (nocs - 0.5) + t.

    Size: 2 * scale * the `size_quantile` quantile (per axis) of |nocs - 0.5| over the inliers. The NOCS code
    takes the maximum, which one wrong point can inflate; the 99th percentile ignores the
    worst 1% and, on a partial view, only under-reads an extent whose extreme is not seen (as the max does).
    """
    arr = nocs.detach().cpu().numpy() if isinstance(nocs, torch.Tensor) else np.asarray(nocs)
    if arr.ndim != 2 or arr.shape[-1] != 3:
        raise ValueError(f"nocs must have shape (N, 3), got {arr.shape}")
    if np.isfinite(arr).all() and (arr.min() < -0.25 or arr.max() > 1.25):
        raise ValueError(
            f"nocs values span [{arr.min():.3g}, {arr.max():.3g}]: expected NOCS in [0, 1] "
            "(canonical + 0.5); if you hold centred canonical coordinates, add 0.5"
        )
    if not 0.5 <= size_quantile <= 1.0:
        raise ValueError(f"size_quantile must be in [0.5, 1], got {size_quantile}")
    src = nocs - 0.5
    scale, R, t, inliers = ransac_umeyama(src, points, seed=seed, iters=iters, threshold=threshold)
    half = np.quantile(np.abs(arr[np.asarray(inliers)] - 0.5), size_quantile, axis=0)
    size = 2.0 * float(scale) * half
    if isinstance(nocs, torch.Tensor):
        size = torch.as_tensor(size, dtype=nocs.dtype, device=nocs.device)
    return R, t, size, scale, inliers


def weighted_pose_from_nocs(nocs, points, log_b, *, size_quantile: float = 0.99):
    """Pose and size from per-point NOCS by one Umeyama fit, each point weighted by its predicted confidence.

    nocs: (N, 3) NOCS in [0, 1];  points: (N, 3) camera-frame metres;  log_b: (N,) the confidence head's log b
    (variants.NOCSConfidence: the predicted scale of the point's NOCS error). Weights w = exp(-2 log b) = 1 / b^2,
    the inverse of a Laplace variance 2 b^2 up to the constant, so the fit is the weighted least-squares one
    when the errors are independent; log b is shifted by its minimum first (the weights' scale cancels).
    Returns R (3, 3), t (3,) metres, size (3,) metres, scale (the box diagonal), as `pose_from_nocs`
    (without its inlier mask): no RANSAC, the confidences do the rejecting, and one fit costs one 3 x 3 SVD.
    Size: 2 scale times the `size_quantile` quantile of |nocs - 0.5| per axis over the points that hold the
    top 90 % of the weight (the least trusted points would inflate it, as one wrong point inflates a maximum).
    """
    nocs = np.asarray(nocs, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    log_b = np.asarray(log_b, dtype=np.float64)
    if nocs.ndim != 2 or nocs.shape[-1] != 3 or log_b.shape != nocs.shape[:1]:
        raise ValueError(f"nocs must be (N, 3) and log_b (N,), got {nocs.shape} and {log_b.shape}")
    w = np.exp(-2.0 * (log_b - log_b.min()))
    scale, R, t = umeyama(nocs - 0.5, points, w)
    order = np.argsort(-w)
    keep = order[: int(np.searchsorted(np.cumsum(w[order]), 0.9 * w.sum())) + 1]
    half = np.quantile(np.abs(nocs[keep] - 0.5), size_quantile, axis=0)
    return R, t, 2.0 * float(scale) * half, float(scale)


def mean_rotation(Ra, Rb, wa: float = 0.5):
    """The chordal mean of two rotations (3, 3): the rotation nearest (Frobenius) to wa Ra + (1 - wa) Rb.

    The SVD U S V^T of the blend gives U diag(1, 1, det(U V^T)) V^T (the projection onto SO(3)); for two
    rotations a angle theta apart it lies on the geodesic between them, at theta / 2 when wa = 0.5.
    """
    M = wa * np.asarray(Ra, dtype=np.float64) + (1.0 - wa) * np.asarray(Rb, dtype=np.float64)
    U, _, Vh = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vh))
    return U @ np.diag([1.0, 1.0, d]) @ Vh
