"""Evaluation metrics as the benchmarks define them (Omni6DPose's cutoop toolkit and NOCS), numpy in and out.

In reading order:
- symmetry: cutoop's labels and meanings (`SYMMETRIES`), and `snap_rotation`, which replaces a predicted
  rotation by its symmetric equivalent closest to the ground truth;
- `rotation_error_deg`, `translation_error_cm`;
- `iou_3d`: the exact intersection over union of two oriented boxes (a convex polyhedron's volume);
- `pose_errors`, `pose_metrics` (and `per_class_metrics`, `metrics_from_errors`): accuracies, AUC@IoU and
  VUS with cutoop's thresholds and grids, per class then averaged over classes (cutoop's definition);
- `chamfer_l1`: the shape metric.

Conventions (README, "Conventions"): a pose maps object to camera, x_cam = R x_obj + t; a box is centred at t with
side lengths `size` along the object axes; a symmetry acts on object coordinates, so R and R @ S (S in the
label's group) describe the same observed object.
"""

from __future__ import annotations

import itertools

import numpy as np

from .geometry import axis_angle_to_matrix, rotation_angle_deg

# --- symmetry --------------------------------------------------------------------------------------

SYMMETRIES: dict[str, str] = {
    "none": "no symmetry",
    "any": "every rotation (a sphere)",
    "cube": "the 24 rotations of a cube",
    "box": "the half-turns about x, y and z (a box with three different sides)",
    **{f"{a}-flip": f"a half-turn about {a}" for a in "xyz"},
    **{f"{a}-square-tube": f"quarter-turns about {a} and half-turns about the other axes" for a in "xyz"},
    **{f"{a}-square-pyramid": f"quarter-turns about {a}" for a in "xyz"},
    **{f"{a}-cylinder": f"any rotation about {a}, plus the half-turn that turns {a} upside down" for a in "xyz"},
    **{f"{a}-cone": f"any rotation about {a} (not upside down)" for a in "xyz"},
}
"""cutoop's symmetry labels (cutoop.rotation.STANDARD_SYMMETRY) -> what the label allows."""

_AXES = {"x": np.array([1.0, 0.0, 0.0]), "y": np.array([0.0, 1.0, 0.0]), "z": np.array([0.0, 0.0, 1.0])}


def _turn(axis: str, quarters: int) -> np.ndarray:
    return axis_angle_to_matrix(_AXES[axis], quarters * np.pi / 2)


def _box_group() -> list[np.ndarray]:
    return [np.eye(3)] + [_turn(a, 2) for a in "xyz"]


def _cube_group() -> list[np.ndarray]:
    """The 24 rotations of a cube: products of quarter-turns, deduplicated."""
    out: list[np.ndarray] = []
    gens = [_turn(a, k) for a in "xyz" for k in range(4)]
    for A, B in itertools.product(gens, gens):
        M = np.round(A @ B)
        if not any(np.array_equal(M, N) for N in out):
            out.append(M)
    return out


def symmetry_group(sym: str) -> tuple[list[np.ndarray], str | None]:
    """(discrete rotations D_k, continuous axis or None) of a label: the group is {D_k R_axis(theta)}.

    "any" returns ([], None) and is handled apart (every rotation is equivalent).
    For a-cylinder the discrete part is {I, half-turn about an axis perpendicular to a}, as in cutoop
    (any perpendicular axis gives the same group, since F R_a(theta) F^-1 = R_a(-theta)).
    """
    if sym not in SYMMETRIES:
        raise ValueError(f"unknown symmetry label {sym!r}; cutoop's labels are: {', '.join(SYMMETRIES)}")
    if sym == "any":
        return [], None
    if sym == "none":
        return [np.eye(3)], None
    if sym == "cube":
        return _cube_group(), None
    if sym == "box":
        return _box_group(), None
    axis, kind = sym[0], sym[2:]
    if kind == "flip":
        return [np.eye(3), _turn(axis, 2)], None
    if kind == "square-pyramid":
        return [_turn(axis, k) for k in range(4)], None
    if kind == "square-tube":
        return [q @ h for q in (np.eye(3), _turn(axis, 1)) for h in _box_group()], None
    if kind == "cone":
        return [np.eye(3)], axis
    # cylinder
    return [np.eye(3), _turn("x" if axis != "x" else "y", 2)], axis


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], dtype=np.float64)


def _best_spin(M: np.ndarray, axis: str) -> np.ndarray:
    """Rotations R_axis(theta) (B, 3, 3) maximising trace(M_b R_axis(theta)) for each M (B, 3, 3).

    Rodrigues, R = I + s K + (1 - c) K^2, makes the trace tr(M) + tr(M K^2) + s tr(M K) - c tr(M K^2),
    maximal at theta = atan2(tr(M K), -tr(M K^2)): exact, where cutoop's calibration searches 100 angles.
    """
    K = _skew(_AXES[axis])
    a1 = np.einsum("bij,ji->b", M, K)
    a2 = np.einsum("bij,ji->b", M, K @ K)
    theta = np.arctan2(a1, -a2)
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def _as_batch(R: np.ndarray, name: str) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3) or R.ndim not in (2, 3):
        raise ValueError(f"{name} must be (3, 3) or (B, 3, 3) rotation matrices, got shape {R.shape}")
    return R.reshape(-1, 3, 3)


def _sym_list(sym, n: int) -> list[str]:
    if isinstance(sym, str):
        sym = [sym] * n
    sym = list(sym)
    if len(sym) != n:
        raise ValueError(f"sym must be one label or a list of {n} labels (one per sample), got {len(sym)}")
    return sym


def snap_rotation(R_pred, R_gt, sym) -> np.ndarray:
    """The symmetric equivalent R_pred @ S (S in the group of `sym`) closest to R_gt, (B, 3, 3) or (3, 3).

    R_pred, R_gt: (B, 3, 3) or (3, 3);  sym: one label or a list of B labels (`SYMMETRIES`).
    This is cutoop's `calibrate_rotation` (rot_canonical_sym), with the continuous part solved in closed form.
    """
    single = np.ndim(R_pred) == 2
    Rp, Rg = _as_batch(R_pred, "R_pred"), _as_batch(R_gt, "R_gt")
    if Rp.shape != Rg.shape:
        raise ValueError(f"R_pred and R_gt must have the same shape, got {Rp.shape} and {Rg.shape}")
    labels = _sym_list(sym, len(Rp))
    out = Rp.copy()
    for name in set(labels):
        idx = np.array([i for i, s in enumerate(labels) if s == name])
        discrete, axis = symmetry_group(name)
        if name == "any":
            out[idx] = Rg[idx]
            continue
        best_trace = np.full(len(idx), -np.inf)
        for D in discrete:
            cand = Rp[idx] @ D
            if axis is not None:
                cand = cand @ _best_spin(np.swapaxes(Rg[idx], -1, -2) @ cand, axis)
            tr = np.einsum("bij,bij->b", Rg[idx], cand)  # trace(Rg^T cand): larger = closer
            better = tr > best_trace
            out[idx[better]] = cand[better]
            best_trace = np.maximum(best_trace, tr)
    return out[0] if single else out


# --- errors ----------------------------------------------------------------------------------------


def rotation_error_deg(R_pred, R_gt, sym) -> np.ndarray:
    """Symmetry-aware geodesic rotation error in degrees: (B,) (or () for single (3, 3) inputs).

    The minimum over the label's group of angle(R_pred S, R_gt); for `y-cone` that is the angle between the
    two y axes, for `any` it is 0. The arccos argument is clipped to [-1, 1] (cutoop's definition).
    """
    return rotation_angle_deg(snap_rotation(R_pred, R_gt, sym), np.asarray(R_gt, dtype=np.float64))


def translation_error_cm(t_pred, t_gt) -> np.ndarray:
    """Euclidean translation error in centimetres (B,) from translations (B, 3) in metres."""
    t_pred, t_gt = np.asarray(t_pred, dtype=np.float64), np.asarray(t_gt, dtype=np.float64)
    if t_pred.shape != t_gt.shape or t_pred.shape[-1] != 3:
        raise ValueError(f"t_pred and t_gt must both be (B, 3) metres, got {t_pred.shape} and {t_gt.shape}")
    return 100.0 * np.linalg.norm(t_pred - t_gt, axis=-1)


# --- exact 3D IoU ----------------------------------------------------------------------------------

_TOL = 1e-12  # in units of the largest box side: a vertex this close to a plane is on it (rounding is ~1e-15)
_SNAP = 1e-6  # a plane of box 2 this close (normal and offset) to a face plane of box 1 is taken to be it


def _box_faces(R: np.ndarray, t: np.ndarray, s: np.ndarray) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """The 6 faces of the box (R, t, s) as (outward normal (3,), offset d, polygon (4, 3) in cyclic order),
    with the box = {x : n . x <= d for every face}."""
    faces = []
    h = s / 2
    for a in range(3):
        u, v = (a + 1) % 3, (a + 2) % 3
        for sign in (1.0, -1.0):
            local = np.zeros((4, 3))
            local[:, a] = sign * h[a]
            local[:, u] = np.array([-1, 1, 1, -1]) * h[u]
            local[:, v] = np.array([-1, -1, 1, 1]) * h[v]
            n = sign * R[:, a]
            faces.append((n, float(n @ t + h[a]), local @ R.T + t))
    return faces


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis; np.cross's generality costs ~20 us a call, which the clipping loop feels."""
    return np.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        -1,
    )


def _order_polygon(points: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Points (k, 3) of a convex polygon in the plane with normal n, deduplicated and in cyclic order."""
    close = np.abs(points[:, None] - points[None]).max(-1) <= _TOL  # (k, k)
    pts = points[~np.tril(close, -1).any(1)]  # drop a point equal to an earlier one
    if len(pts) < 3:
        return pts
    rel = pts - pts.mean(0)
    u = rel[np.argmax(np.linalg.norm(rel, axis=1))]
    u = u / np.linalg.norm(u)
    w = _cross(n, u)
    return pts[np.argsort(np.arctan2(rel @ w, rel @ u))]


def _clip(faces, m: np.ndarray, e: float):
    """Clip a convex polyhedron, given by its faces, by the half-space m . x <= e (Sutherland-Hodgman on each
    face, then the cut is closed by a cap polygon on the plane). Returns the new list of faces."""
    out, cap = [], []
    for n, d, P in faces:
        dist = P @ m - e
        if np.all(dist <= _TOL):  # entirely inside: unchanged (its points on the plane bound the cap)
            out.append((n, d, P))
            cap.extend(P[np.abs(dist) <= _TOL])
            continue
        kept = []
        for i in range(len(P)):
            j = (i + 1) % len(P)
            if dist[i] <= _TOL:
                kept.append(P[i])
                if dist[i] >= -_TOL:
                    cap.append(P[i])
            if (dist[i] < -_TOL and dist[j] > _TOL) or (dist[i] > _TOL and dist[j] < -_TOL):
                x = P[i] + (P[j] - P[i]) * (dist[i] / (dist[i] - dist[j]))  # the edge crosses the plane
                kept.append(x)
                cap.append(x)
        if len(kept) >= 3:
            out.append((n, d, np.array(kept)))
    # a face already lying on the plane, facing the same way, *is* the cap: adding another would count it twice
    on_plane = any(n @ m > 1 - _TOL and np.all(np.abs(P @ m - e) <= _TOL) for n, _, P in out)
    if len(cap) >= 3 and not on_plane:
        poly = _order_polygon(np.array(cap), m)
        if len(poly) >= 3:
            out.append((m, e, poly))
    return out


def _polyhedron_volume(faces) -> float:
    """Volume of a convex polyhedron from its faces: one pyramid per face, apex at the mean vertex (inside)."""
    if not faces:
        return 0.0
    c = np.concatenate([P for _, _, P in faces]).mean(0)
    vol = 0.0
    for n, d, P in faces:
        rel = P - P.mean(0)
        area = 0.5 * abs(_cross(rel, np.roll(rel, -1, axis=0)).sum(0) @ n)
        vol += area * max(d - float(n @ c), 0.0) / 3
    return vol


def iou_3d(R1, t1, s1, R2, t2, s2, sym=None) -> np.ndarray:
    """Exact IoU of oriented boxes (R1, t1, s1) and (R2, t2, s2): (B,) in [0, 1] (or () for one pair).

    R: (B, 3, 3) or (3, 3);  t: (B, 3) centre, metres;  s: (B, 3) side lengths along the box's own axes.
    sym: None, or a label / list of B labels: box 1 (the prediction) is first snapped to its symmetric
    equivalent closest to box 2 (the ground truth), as cutoop evaluates.
    The intersection of two boxes is convex: box 1's polyhedron clipped by box 2's 6 half-spaces, one at a
    time, keeping every face as an explicit polygon (so nearly coincident faces, as in a near-perfect
    prediction, never need to be told apart). Its volume is a sum of pyramids over its faces. Coordinates
    are centred on box 2 and divided by the largest side, so the tolerances are relative.
    Nearly coincident faces (a near-perfect prediction) are the one hard case of clipping: every vertex of
    box 1's face is then within rounding of box 2's plane, "on" and "off" become arbitrary and the cap would
    count the face twice. So a plane of box 2 within 1e-6 (normal and offset) of a face plane of box 1 is
    replaced by that plane first. That moves the IoU by ~1e-5 at most (near the 1e-6 threshold); far from
    it the result is exact to rounding.
    """
    single = np.ndim(R1) == 2
    R1, R2 = _as_batch(R1, "R1"), _as_batch(R2, "R2")
    t1, t2, s1, s2 = (np.asarray(a, dtype=np.float64).reshape(-1, 3) for a in (t1, t2, s1, s2))
    B = len(R1)
    if not all(len(a) == B for a in (R2, t1, t2, s1, s2)):
        raise ValueError(
            f"iou_3d: all inputs need the same batch size, got R1 {R1.shape}, t1 {t1.shape}, s1 {s1.shape}, "
            f"R2 {R2.shape}, t2 {t2.shape}, s2 {s2.shape}"
        )
    if np.any(s1 <= 0) or np.any(s2 <= 0) or not np.all(np.isfinite(np.concatenate([s1, s2, t1, t2]))):
        raise ValueError("iou_3d: box sizes must be finite and positive, translations finite")
    if sym is not None:
        R1 = snap_rotation(R1, R2, sym)
    out = np.empty(B)
    for i in range(B):
        L = max(s1[i].max(), s2[i].max())  # length unit
        faces = _box_faces(R1[i], (t1[i] - t2[i]) / L, s1[i] / L)
        planes1 = [(n, d) for n, d, _ in faces]
        for m, e, _ in _box_faces(R2[i], np.zeros(3), s2[i] / L):
            for n, d in planes1:
                if np.abs(n - m).max() < _SNAP and abs(d - e) < _SNAP:
                    m, e = n, d  # nearly coincident faces: see the docstring
            faces = _clip(faces, m, e)
            if not faces:
                break
        v1, v2 = np.prod(s1[i] / L), np.prod(s2[i] / L)
        inter = min(_polyhedron_volume(faces), v1, v2)  # rounding can only overshoot by ~1e-15
        out[i] = inter / (v1 + v2 - inter)
    return out[0] if single else out


# --- benchmark metrics -----------------------------------------------------------------------------

IOU_THRESHOLDS = {"IoU25": 0.25, "IoU50": 0.50, "IoU75": 0.75}
"""Accuracy of IoU > t (strict, as cutoop)."""
IOU_AUC_RANGES = {"AUC@IoU25": (0.25, 1.0, 0.075), "AUC@IoU50": (0.5, 1.0, 0.005), "AUC@IoU75": (0.75, 1.0, 0.0025)}
"""(lo, hi, step): the mean of [IoU > t] over the midpoints t of the steps in [lo, hi]."""
POSE_THRESHOLDS = {"5deg2cm": (5, 2), "5deg5cm": (5, 5), "10deg2cm": (10, 2), "10deg5cm": (10, 5)}
"""(degrees, cm): accuracy of [rot < deg and trans < cm] (strict, as cutoop)."""
VUS_GRID = 100
"""VUS@a deg b cm: the mean of [rot < x and trans < y] over a 100 x 100 grid of midpoints of [0, a] x [0, b]."""

METRIC_KEYS = (
    list(IOU_THRESHOLDS) + list(IOU_AUC_RANGES) + list(POSE_THRESHOLDS) + [f"VUS@{k}" for k in POSE_THRESHOLDS]
)
"""The keys of `pose_metrics`, in the paper's table order."""


def _midpoints(lo: float, hi: float, step: float) -> np.ndarray:
    k = int(round((hi - lo) / step))
    return lo + (np.arange(k) + 0.5) * step


def vus_scores(deg, cm, a: float, b: float) -> np.ndarray:
    """Each sample's share of the VUS@a deg b cm grid it passes: the mean of [deg < x][cm < y] over the
    VUS_GRID x VUS_GRID midpoints (x, y) of [0, a] x [0, b]; (n,) in [0, 1]. Their mean is VUS@a deg b cm.
    [deg < x][cm < y] is a product, so its grid mean is the product of the two 1D fractions."""
    deg, cm = np.asarray(deg, np.float64), np.asarray(cm, np.float64)
    fx = np.mean(deg[:, None] < _midpoints(0, a, a / VUS_GRID)[None, :], axis=1)
    fy = np.mean(cm[:, None] < _midpoints(0, b, b / VUS_GRID)[None, :], axis=1)
    return fx * fy


def _class_metrics(iou: np.ndarray, deg: np.ndarray, cm: np.ndarray) -> dict[str, float]:
    """The METRIC_KEYS of one class, from its samples' errors (n,)."""
    out: dict[str, float] = {}
    for key, t in IOU_THRESHOLDS.items():
        out[key] = float(np.mean(iou > t))
    for key, r in IOU_AUC_RANGES.items():
        ts = _midpoints(*r)
        out[key] = float(np.mean(iou[:, None] > ts[None, :]))
    for key, (a, b) in POSE_THRESHOLDS.items():
        out[key] = float(np.mean((deg < a) & (cm < b)))
    for key, (a, b) in POSE_THRESHOLDS.items():
        out[f"VUS@{key}"] = float(np.mean(vus_scores(deg, cm, a, b)))
    return out


def per_class_metrics(iou, rot_deg, trans_cm, classes) -> dict:
    """{class: {METRIC_KEYS: fraction}} from per-sample errors (B,) and class labels (B,) (str or int)."""
    iou, deg, cm = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (iou, rot_deg, trans_cm))
    classes = np.asarray(classes)
    if not (len(iou) == len(deg) == len(cm) == len(classes)):
        raise ValueError(
            f"iou, rot_deg, trans_cm and classes need one entry per sample, got lengths "
            f"{len(iou)}, {len(deg)}, {len(cm)}, {len(classes)}"
        )
    if len(iou) == 0:
        raise ValueError("no samples to evaluate")
    if np.isnan(np.concatenate([iou, deg, cm])).any():
        raise ValueError("errors contain NaN; a NaN would count as a failure at every threshold, fix its source")
    return {
        c.item() if hasattr(c, "item") else c: _class_metrics(iou[classes == c], deg[classes == c], cm[classes == c])
        for c in np.unique(classes)
    }


def metrics_from_errors(iou, rot_deg, trans_cm, classes) -> dict[str, float]:
    """The METRIC_KEYS, computed per class and then averaged over the classes (each class weighs the same)."""
    per = per_class_metrics(iou, rot_deg, trans_cm, classes)
    return {k: float(np.mean([m[k] for m in per.values()])) for k in METRIC_KEYS}


def pose_errors(pred_R, pred_t, pred_size, gt_R, gt_t, gt_size, sym) -> dict[str, np.ndarray]:
    """Per-sample {"iou", "rot_deg", "trans_cm"} (B,): exact IoU after symmetric snapping, symmetry-aware
    rotation error, translation error. Rotations (B, 3, 3), translations and sizes (B, 3) metres."""
    return {
        "iou": np.atleast_1d(iou_3d(pred_R, pred_t, pred_size, gt_R, gt_t, gt_size, sym=sym)),
        "rot_deg": np.atleast_1d(rotation_error_deg(pred_R, gt_R, sym)),
        "trans_cm": np.atleast_1d(translation_error_cm(pred_t, gt_t)),
    }


def pose_metrics(pred_R, pred_t, pred_size, gt_R, gt_t, gt_size, sym, classes) -> dict[str, float]:
    """Omni6DPose-style pose metrics: {METRIC_KEYS: fraction in [0, 1]}, per class then averaged.

    pred_R, gt_R: (B, 3, 3);  pred_t, gt_t: (B, 3) metres;  pred_size, gt_size: (B, 3) metres;
    sym: B cutoop labels;  classes: B class labels. Keys: IoU25/50/75 (IoU > t), AUC@IoU25/50/75,
    5deg2cm, 5deg5cm, 10deg2cm, 10deg5cm (deg < a and cm < b), VUS@ the same four (cutoop's definition).
    """
    e = pose_errors(pred_R, pred_t, pred_size, gt_R, gt_t, gt_size, sym)
    return metrics_from_errors(e["iou"], e["rot_deg"], e["trans_cm"], classes)


# --- shape -----------------------------------------------------------------------------------------


def chamfer_l1(a, b, chunk: int = 512) -> np.ndarray:
    """Chamfer-L1 between point sets: (mean_a min_b |a - b| + mean_b min_a |b - a|) / 2.

    a: (N, 3) or (B, N, 3);  b: (M, 3) or (B, M, 3). "L1" as in Occupancy Networks: the Euclidean distance,
    not squared. Returns a float array () or (B,). Distances are computed in chunks of `chunk` points, so
    memory stays O(chunk x M); the nearest neighbour is exact (brute force, no tree).
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    single = a.ndim == 2
    if single:
        a, b = a[None], b[None]
    if a.ndim != 3 or b.ndim != 3 or a.shape[-1] != 3 or b.shape[-1] != 3 or len(a) != len(b):
        raise ValueError(
            f"chamfer_l1 needs point sets (N, 3) and (M, 3), or (B, N, 3) and (B, M, 3); got {a.shape}, {b.shape}"
        )
    if a.shape[1] == 0 or b.shape[1] == 0:
        raise ValueError(f"chamfer_l1 needs non-empty point sets, got {a.shape[1]} and {b.shape[1]} points")

    def one_way(p, q):  # (B,): mean over p of the distance to the nearest q
        # |x - y|^2 = |x|^2 + |y|^2 - 2 x.y as a matrix product (far faster than broadcasting differences);
        # in float64 the cancellation costs ~1e-16 relative to |x|^2, far below any shape error we report
        q2 = (q * q).sum(-1)[:, None, :]
        near = []
        for i in range(0, p.shape[1], chunk):
            pc = p[:, i : i + chunk]
            d2 = (pc * pc).sum(-1)[:, :, None] + q2 - 2 * pc @ np.swapaxes(q, -1, -2)
            near.append(np.sqrt(np.maximum(d2.min(-1), 0.0)))
        return np.concatenate(near, axis=1).mean(1)

    out = 0.5 * (one_way(a, b) + one_way(b, a))
    return out[0] if single else out


SEEN_TOL = 0.02
"""Canonical units (object diagonal 1): a true-surface point within this distance of an observed point's true
canonical position was seen in the crop (`seen_points`). About the observed points' spacing (their 90th-percentile
nearest-neighbour distance in canonical units: median 0.020, 5th-95th percentile 0.015-0.025 over every sixth
val crop of data/legau_small, 96 crops), a third of a 16^3 grid cell."""


def nearest(p, q, chunk: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """For each point of p (N, 3): the distance to its nearest point of q (M, 3) and that point's index.

    Returns (dist (N,) float64, index (N,) int64); exact (brute force in chunks of `chunk` rows of p, as chamfer_l1).
    """
    p, q = np.asarray(p, dtype=np.float64), np.asarray(q, dtype=np.float64)
    if p.ndim != 2 or q.ndim != 2 or p.shape[-1] != 3 or q.shape[-1] != 3 or not len(p) or not len(q):
        raise ValueError(f"nearest needs non-empty point sets (N, 3) and (M, 3), got {p.shape} and {q.shape}")
    q2 = (q * q).sum(-1)[None]
    dist, index = [], []
    for i in range(0, len(p), chunk):
        pc = p[i : i + chunk]
        d2 = (pc * pc).sum(-1)[:, None] + q2 - 2 * pc @ q.T
        j = d2.argmin(1)
        index.append(j)
        dist.append(np.sqrt(np.maximum(d2[np.arange(len(pc)), j], 0.0)))
    return np.concatenate(dist), np.concatenate(index)


def seen_points(surface, observed, tol: float = SEEN_TOL) -> np.ndarray:
    """(P,) bool: which true-surface points were seen in the crop at the true pose.

    surface (P, 3): the instance's true surface, canonical; observed (N, 3): the true canonical positions of the
    crop's points on the object (its NOCS targets - 0.5). Seen = within `tol` of an observed point: the visible part
    of the surface, which a field can copy from the observation; the rest is what it has to complete. A wall
    thinner than tol counts as seen on both faces.
    """
    return nearest(surface, observed)[0] < tol


def chamfer_parts(pred, surface, seen) -> dict[str, float]:
    """Chamfer-L1 of `pred` (K, 3) to the seen and to the hidden part of the true surface (P, 3), seen (P,) bool.

    Each part's Chamfer is `chamfer_l1`'s formula between the part's surface points and the predicted points whose
    nearest true-surface point lies in that part: (mean over the part's surface points of the distance to the
    nearest predicted point + mean over those predicted points of the distance to the nearest surface point) / 2.
    The two parts partition both sums, so a field is scored on what it copied (visible) and on what it completed
    (hidden). A part with no predicted point assigned scores its first mean alone; a part with no surface point is
    NaN. Returns {"visible", "hidden"}.
    """
    seen = np.asarray(seen, dtype=bool)
    to_pred = nearest(surface, pred)[0]  # (P,) each surface point to the prediction
    from_pred, owner = nearest(pred, surface)  # (K,) each predicted point to the surface, and which point
    out = {}
    for name, part in (("visible", seen), ("hidden", ~seen)):
        if not part.any():
            out[name] = float("nan")
            continue
        comp = float(to_pred[part].mean())
        mine = part[owner]
        out[name] = 0.5 * (comp + (float(from_pred[mine].mean()) if mine.any() else comp))
    return out
