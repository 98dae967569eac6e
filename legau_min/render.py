"""A small, exact CPU mesh renderer: a vectorised z-buffer in numpy.

`render_mesh(mesh, R, t, K, width, height)` draws a triangle mesh given in its own object frame at pose
(R, t) (x_cam = R x_obj + t) through pinhole intrinsics K and returns per-pixel colour, depth, mask, NOCS
and the visible face id. It is the ground-truth generator of the whole project, so it favours exactness:

- Coverage is decided at pixel centres (i + 0.5, j + 0.5) (README, "Conventions") by barycentric edge tests,
  no anti-aliasing, so a pixel is either on a face or not, and depth / NOCS are exact surface values there.
- Depth is interpolated perspective-correctly (1/z is affine in the image), so it equals the ray-cast depth
  through the pixel centre; NOCS likewise interpolates the object-frame position.
- Back faces are culled (every shape we make is built from closed, outward-wound parts; pass
  `cull_backfaces=False` for open meshes) and faces with a vertex closer than `near` are dropped, not
  clipped: objects are expected to lie entirely in front of the camera. A pose that puts the object behind
  the camera or outside the image is *not* an error here: it renders an empty mask, and the sample
  generator (data.py) rejects such samples.
- Shading: albedo (face colours, or vertex colours interpolated) times a Lambert term whose light direction
  is fixed in the *object* frame by default, so a surface point has the same colour from every view (which
  view-independent Gaussian colours can fit). `light="camera"` fixes it in the camera instead;
  `shading=False` returns the albedo only.

How it is fast: every triangle enumerates the pixel centres of its rows' spans in one flat array
(np.repeat, twice), the edge tests keep those inside, and the z-buffer is one `np.minimum.at` per image.
"""

from __future__ import annotations

import numpy as np

from .geometry import check_intrinsics

DEFAULT_LIGHT = np.array([0.35, 0.85, 0.4]) / np.linalg.norm([0.35, 0.85, 0.4])
"""Light direction (towards the light) in the object frame: from above, slightly front-right."""
AMBIENT = 0.45  # shade = AMBIENT + (1 - AMBIENT) * max(0, n . l): no face is ever black
DEFAULT_ALBEDO = np.array([0.7, 0.7, 0.7])  # plain light grey for meshes without colours


def _check_pose(R, t):
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R must be a (3, 3) rotation matrix, got shape {R.shape}")
    if t.shape != (3,):
        raise ValueError(f"t must be a (3,) translation in the mesh's units, got shape {t.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise ValueError("R and t must be finite (got NaN or inf)")
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise ValueError("R must be a rotation matrix (orthonormal, det +1)")
    return R, t


def mesh_albedo(mesh):
    """(F, 3) face albedo or (V, 3) vertex albedo in [0, 1], and which of the two it is ("face"/"vertex")."""
    visual = getattr(mesh, "visual", None)
    kind = getattr(visual, "kind", None)
    if kind == "vertex":
        return np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0, "vertex"
    if kind == "face":
        return np.asarray(visual.face_colors, dtype=np.float64)[:, :3] / 255.0, "face"
    return np.broadcast_to(DEFAULT_ALBEDO, (len(mesh.faces), 3)), "face"


def render_mesh(
    mesh,
    R,
    t,
    K,
    width: int,
    height: int,
    *,
    shading: bool = True,
    light: str = "object",
    light_dir=DEFAULT_LIGHT,
    cull_backfaces: bool = True,
    near: float = 1e-6,
    scale: float = 1.0,
    nocs_diag: float | None = None,
) -> dict:
    """Render `mesh` (object frame, centred, any scale) at pose (R, t) through K into a width x height image.

    mesh: a trimesh.Trimesh (vertices (V, 3), faces (F, 3)); its visual's face or vertex colours are the albedo.
    R: (3, 3), t: (3,) with x_cam = R x_obj + t, in the mesh's units.  K: (3, 3) pixels.
    scale: the vertices are multiplied by `scale` before the pose (a metric instance of a canonical shape:
      x_cam = R (scale x) + t); NOCS stays that of the unscaled shape.
    nocs_diag: the diagonal that normalises NOCS (default: the unscaled mesh's bounding-box diagonal).
    Returns a dict of numpy arrays:
      rgb (H, W, 3) float32 in [0, 1] (0 where empty), depth (H, W) float32 z in the mesh's units (0 where
      empty), mask (H, W) bool, nocs (H, W, 3) float32 = x_obj / diag + 0.5 (0 where empty), face (H, W)
      int64 index of the visible face (-1 where empty).
    """
    if not (isinstance(width, int | np.integer) and isinstance(height, int | np.integer)) or width < 1 or height < 1:
        raise ValueError(f"width and height must be integers >= 1, got {width!r} x {height!r}")
    check_intrinsics(np.asarray(K))
    R, t = _check_pose(R, t)
    if light not in ("object", "camera"):
        raise ValueError(f"light must be 'object' or 'camera', got {light!r}")
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces, dtype=np.int64)
    if len(F) == 0:
        raise ValueError("the mesh has no faces; nothing to render")
    if not np.all(np.isfinite(V)):
        raise ValueError("the mesh has non-finite vertices (NaN or inf)")
    K = np.asarray(K, dtype=np.float64)
    W, H = int(width), int(height)
    diag = float(np.linalg.norm(V.max(0) - V.min(0))) if nocs_diag is None else float(nocs_diag)

    out = {
        "rgb": np.zeros((H, W, 3), np.float32),
        "depth": np.zeros((H, W), np.float32),
        "mask": np.zeros((H, W), bool),
        "nocs": np.zeros((H, W, 3), np.float32),
        "face": np.full((H, W), -1, np.int64),
    }

    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive finite number, got {scale!r}")

    # 1. Vertices to the camera and the image.
    Xc = V @ (scale * R).T + t
    z = Xc[:, 2]
    zs = np.where(z > near, z, 1.0)  # placeholder for vertices behind `near`; their faces are dropped below
    u = K[0, 0] * Xc[:, 0] / zs + K[0, 1] * Xc[:, 1] / zs + K[0, 2]
    v = K[1, 1] * Xc[:, 1] / zs + K[1, 2]

    # 2. Keep faces entirely in front of the camera, facing it (optional), with non-zero image area.
    keep = (z[F] > near).all(1)
    fa, fb, fc = F[:, 0], F[:, 1], F[:, 2]
    area = (u[fb] - u[fa]) * (v[fc] - v[fa]) - (v[fb] - v[fa]) * (u[fc] - u[fa])
    if cull_backfaces:
        normal_cam = np.cross(Xc[fb] - Xc[fa], Xc[fc] - Xc[fa])
        keep &= np.einsum("ij,ij->i", normal_cam, Xc[fa]) < 0  # front faces look back at the camera
    keep &= np.abs(area) > 1e-12
    fid = np.nonzero(keep)[0]
    if len(fid) == 0:
        return out
    ua, ub, uc = u[F[fid, 0]], u[F[fid, 1]], u[F[fid, 2]]
    va, vb, vc = v[F[fid, 0]], v[F[fid, 1]], v[F[fid, 2]]

    # 3. Each face's rows of pixel centres (row j has centre v = j + 0.5), clipped to the image.
    y0 = np.clip(np.ceil(np.minimum(np.minimum(va, vb), vc) - 0.5), 0, H).astype(np.int64)
    y1 = np.clip(np.floor(np.maximum(np.maximum(va, vb), vc) - 0.5), -1, H - 1).astype(np.int64)
    nrows = np.maximum(y1 - y0 + 1, 0)
    if nrows.sum() == 0:
        return out

    # 4. Enumerate (face, row) pairs, then the pixels of each row's span: the row's centre line cuts the
    #    triangle's edges at most at two x positions. (A bounding box would waste most candidates on the long,
    #    thin triangles of lathe caps and cylinder sides.)
    row_face = np.repeat(np.arange(len(fid)), nrows)
    row_v = (np.arange(len(row_face)) - np.repeat(np.cumsum(nrows) - nrows, nrows) + y0[row_face]) + 0.5
    xl = np.full(len(row_face), np.inf)
    xr = np.full(len(row_face), -np.inf)
    for (p_u, p_v), (q_u, q_v) in [((ua, va), (ub, vb)), ((ub, vb), (uc, vc)), ((uc, vc), (ua, va))]:
        pu_, pv_, qu_, qv_ = p_u[row_face], p_v[row_face], q_u[row_face], q_v[row_face]
        dv = qv_ - pv_
        with np.errstate(divide="ignore", invalid="ignore"):
            s_ = (row_v - pv_) / dv
        crosses = (s_ >= 0) & (s_ <= 1) & (dv != 0)
        x = np.where(crosses, pu_ + s_ * (qu_ - pu_), np.nan)
        xl = np.where(crosses, np.minimum(xl, x), xl)
        xr = np.where(crosses, np.maximum(xr, x), xr)
    ok = np.isfinite(xl)
    c0 = np.where(ok, np.clip(np.ceil(xl - 0.5 - 1e-9), 0, W), 0).astype(np.int64)  # 1e-9: keep edge pixels;
    c1 = np.where(ok, np.clip(np.floor(xr - 0.5 + 1e-9), -1, W - 1), -1).astype(np.int64)  # the test below decides
    n = np.maximum(c1 - c0 + 1, 0)
    if n.sum() == 0:
        return out
    seg = np.repeat(np.arange(len(row_face)), n)
    cand_face = row_face[seg]
    px = np.arange(len(seg)) - np.repeat(np.cumsum(n) - n, n) + c0[seg]
    py = (row_v[seg] - 0.5).astype(np.int64)
    pu = px + 0.5
    pv = py + 0.5

    # 5. Barycentric edge tests: w_a = cross(b - p, c - p) / area is affine in (u, v).
    ar = area[fid][cand_face]
    A = ua[cand_face], va[cand_face]
    Bv = ub[cand_face], vb[cand_face]
    C = uc[cand_face], vc[cand_face]
    wa = ((Bv[0] - pu) * (C[1] - pv) - (Bv[1] - pv) * (C[0] - pu)) / ar
    wb = ((C[0] - pu) * (A[1] - pv) - (C[1] - pv) * (A[0] - pu)) / ar
    wc = 1.0 - wa - wb
    inside = (wa >= 0) & (wb >= 0) & (wc >= 0)
    if not inside.any():
        return out
    cf = fid[cand_face[inside]]
    wa, wb, wc = wa[inside], wb[inside], wc[inside]
    pix = py[inside] * W + px[inside]

    # 6. Perspective-correct depth: 1/z is affine in the image; then a z-buffer keeps the nearest face.
    za, zb, zc = z[F[cf, 0]], z[F[cf, 1]], z[F[cf, 2]]
    inv_z = wa / za + wb / zb + wc / zc
    depth = 1.0 / inv_z
    zbuf = np.full(H * W, np.inf)
    np.minimum.at(zbuf, pix, depth)
    win = depth <= zbuf[pix]
    owner = np.full(H * W, -1, np.int64)
    owner[pix[win]] = np.nonzero(win)[0]  # ties (shared edges) keep one of the equal-depth candidates
    hit = owner >= 0
    k = owner[hit]

    # 7. Attributes at the winners: 3D barycentrics b_i = (w_i / z_i) z weight the object-frame vertices.
    f = cf[k]
    b = np.stack([wa[k] / za[k], wb[k] / zb[k], wc[k] / zc[k]], 1) * depth[k, None]
    X_obj = (b[:, :, None] * V[F[f]]).sum(1)
    albedo, kind = mesh_albedo(mesh)
    if kind == "vertex":
        colour = (b[:, :, None] * albedo[F[f]]).sum(1)
    else:
        colour = albedo[f]
    if shading:
        n_obj = np.cross(V[F[f, 1]] - V[F[f, 0]], V[F[f, 2]] - V[F[f, 0]])
        n_obj /= np.linalg.norm(n_obj, axis=1, keepdims=True) + 1e-30
        light_obj = np.asarray(light_dir, dtype=np.float64)
        light_obj = light_obj / np.linalg.norm(light_obj)
        if light == "camera":
            light_obj = R.T @ light_obj  # a camera-fixed light, expressed in the object frame
        if not cull_backfaces:  # an open mesh may show a back face: light its visible side
            facing = np.einsum("ij,ij->i", n_obj @ R.T, (scale * X_obj) @ R.T + t) > 0
            n_obj[facing] *= -1
        colour = colour * (AMBIENT + (1 - AMBIENT) * np.clip(n_obj @ light_obj, 0, None))[:, None]

    out["rgb"].reshape(-1, 3)[hit] = np.clip(colour, 0, 1)
    out["depth"].reshape(-1)[hit] = depth[k]
    out["mask"].reshape(-1)[hit] = True
    out["nocs"].reshape(-1, 3)[hit] = X_obj / diag + 0.5
    out["face"].reshape(-1)[hit] = f
    return out
