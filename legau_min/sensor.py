"""Real sensors: which pixels of a user's mask become the model's points (`robust_point_mask`).

Every pixel of the mask used to become a point. A real mask is a detector's (Mask R-CNN in NOCS's evaluation)
and is never exact, colour and depth come from two registered sensors, and structured-light and time-of-flight
depth has holes, most of all along object edges. A mask that bleeds by 3 px or slips by 1 px adds only a few
per cent of its pixels, but they lie on whatever is behind the object (a wall, the table), tens of centimetres
away; the translation is a residual around the points' centroid and the pose head max-pools over the points, so
those few far points moved the translation by 3.4-5.1 cm (median over 27 frames) and inflated the size by up to
177 %, silently (data_samples/results/real_frames.md, measured with the template model). The training crops
have exact masks, so the network never learned to ignore them.

So a frame's mask pixels pass four rules, and the report says how many each one dropped:

1. **invalid depth**: 0, negative, NaN or inf (no measurement);
2. **edge band**: pixels within EDGE_BAND_PX of the mask's boundary are where a mask that bleeds or slips has
   its wrong pixels. The object is found inside the band first (rule 3), then grows into the band by at most
   EDGE_BAND_PX steps between 4-neighbours whose depths differ by at most DEPTH_JUMP times the median depth,
   never beyond the largest region's farthest pixel plus BEHIND jumps (`far`, rule 3):
   its own rim is reached, the table or wall beside the silhouette is not (a depth step separates them, and a
   ring of bled pixels cannot carry the object around its outline: the growth stops at the band's width). Of
   the rest of the band, a depth-connected region that continues the object where it touches it (median depth
   step across the contact at most the jump) and lies wholly (its 95th percentile) no farther than that is part
   of it (a thin part cut off from the interior, such as a handle); any other pixel stays only where an object
   pixel within EDGE_BAND_PX + 1 px in the image lies at its depth within half the jump (the table at the
   contact line), and goes otherwise (the wall or the table behind the silhouette). A few such points are enough to do harm
   (notebook 09, section 9: a ring bled by a few pixels, one point in seven, moves a mug by 5 cm). The model was
   trained on whole masks, so the rim must stay: an eroded mask is the rim dropped, and what that costs is in
   real_frames.md's eroded rows;
3. **depth outlier**: inside the band, the valid pixels are split into depth-connected regions (4-neighbours,
   the same jump); the largest is the object, and every other region joins it, largest first, while the points
   of the union still fit in a box no larger than the category can be (its largest diagonal, times SIZE_SLACK)
   and the region lies (its median) no more than BEHIND jumps behind the largest region's farthest pixel (`far`:
   the wall is 10 cm or more behind an object). A region of at least DEEP_MIN of the interior may lie deeper, up
   to that diagonal behind the largest region's nearest pixel: a surface of the object's own, such as the far
   inner wall of a bowl seen from above, a diameter behind its front wall (with `far` alone, 39 % of a clean
   trimesh bowl's mask in bench-robust was dropped, 40 % of another's eroded by 1 px). Small regions may not: a
   dilation's disk and the band's do not nest exactly, and one wall pixel left in the interior, joined, widened
   the box enough to let the wall beside a bottle in (3.9 cm of error on a mask dilated by 3 px). Nor may any
   region of a thin object, whose bled pixels are among its regions. A mug's handle is cut off from the body in
   the image by the hole it encloses, and the inside of a cup lies behind its rim, but both belong to an object
   of the mug's size; a blob of background does not.
   (For a thin or tiny object, whose band would hold most of it, the band is not treated apart.)
4. **support plane**: what rules 2 and 3 keep of the band includes the table where the object stands on it: those
   pixels lie at the object's own depth and inflate the size of a dilated mask (with this rule 259 of the 270 frame
   scores within the targets' range meet the bar, against 252 with rules 1-3: real_frames.md). The
   valid frame pixels in a ring RING_PX outside the mask (beyond any bleed or slip the filter allows for) are the
   background beside the object; RANSAC (PLANE_TRIALS fixed-seed trials) fits up to two planes to them (the
   table, the wall), each holding at least PLANE_MIN of the ring pixels no plane before it holds, and a tenth of
   the ring (measured against the whole ring, a table beside a wall that held 71 % of it could never count, and a
   trimesh mug turned 52-64 deg on its dilated masks); a band pixel within PLANE_TOL times the median depth of
   one (2 mm at 0.7 m) is dropped. The object's own rim at the contact line lies within that of
   the table too and goes with it; an eroded mask loses a millimetre-thin strip. PLANE_TOL was chosen on val's
   frames (`bench-robust --split val`): 0.003 and 0.0075 both raised the frames meeting the bar from 262 to 278
   of 300, and 0.0075 lost a clean frame.

The thresholds were measured on rendered frames with a table and a wall (`bench-robust`;
data_samples/results/real_frames.md, its table robust.md).
"""

from __future__ import annotations

import numpy as np

from .categories import get_category
from .errors import BadInput
from .geometry import backproject

MIN_POINTS = 16  # fewest frame pixels of the mask with a valid depth, after filtering, to predict from
EDGE_BAND_PX = 4  # frame pixels within this distance of the mask's boundary form its edge band
EDGE_KEEP_MIN = 0.3  # the band is not treated apart when the interior holds fewer than this share of the pixels
DEPTH_JUMP = 0.03  # neighbours whose depths differ by more than 3 % of the median depth are not connected
BEHIND = 3  # ... nor is anything more than 3 jumps behind the object's largest region (but see DEEP_MIN)
SIZE_SLACK = 1.15  # a region joins the object while the union's box diagonal <= this x the category's largest
DEEP_MIN = 0.05  # ... and a region beyond BEHIND jumps only if it holds this share of the interior (a surface)
RING_PX = (EDGE_BAND_PX + 2, EDGE_BAND_PX + 10)  # the background ring: frame pixels this far outside the mask
PLANE_TOL = 0.003  # a band pixel this close to a background plane (times the median depth) is the table or wall
PLANE_MIN = 0.3  # a plane counts when it holds this share of the ring's pixels
PLANE_TRIALS = 200  # RANSAC trials per plane (seeded: the filter is deterministic)


def _interior(mask: np.ndarray, band: int) -> np.ndarray:
    """Mask pixels whose Euclidean distance to every pixel outside the mask (or outside the frame) exceeds
    `band`: the mask eroded by a disk of radius band."""
    from skimage.morphology import disk, erosion

    padded = np.pad(mask, band + 1, constant_values=False).astype(np.uint8)  # beyond the frame counts as outside
    return erosion(padded, disk(band))[band + 1 : -band - 1, band + 1 : -band - 1] > 0


def depth_regions(depth: np.ndarray, sel: np.ndarray, jump: float) -> np.ndarray:
    """Labels (H, W) int64 of the depth-connected regions of the pixels `sel` (-1 elsewhere): two 4-neighbours
    are connected when both are selected and their depths differ by at most `jump` metres. A region's label is
    the flat index of its first pixel (min-label propagation with pointer jumping; exact)."""
    H, W = sel.shape
    big = H * W
    lab = np.where(sel, np.arange(big).reshape(H, W), big)
    right = sel[:, :-1] & sel[:, 1:] & (np.abs(depth[:, :-1] - depth[:, 1:]) <= jump)
    down = sel[:-1] & sel[1:] & (np.abs(depth[:-1] - depth[1:]) <= jump)
    while True:
        new = lab.copy()
        m = np.where(right, np.minimum(new[:, :-1], new[:, 1:]), big)  # each edge's smaller label (labels only fall)
        new[:, :-1] = np.minimum(new[:, :-1], m)
        new[:, 1:] = np.minimum(new[:, 1:], m)
        m = np.where(down, np.minimum(new[:-1], new[1:]), big)
        new[:-1] = np.minimum(new[:-1], m)
        new[1:] = np.minimum(new[1:], m)
        flat = new.reshape(-1)
        ok = flat < big
        flat[ok] = np.minimum(flat[ok], flat[flat[ok]])  # pointer jumping: take the label's own label
        if np.array_equal(new, lab):
            break
        lab = new
    return np.where(sel, lab, -1)


def fit_plane(P: np.ndarray, tol: float, trials: int = PLANE_TRIALS, seed: int = 0):
    """RANSAC: points P (N, 3) -> (unit normal n (3,), offset c, inliers (N,) bool) of the plane n . x = c that
    holds the most points within `tol`, over `trials` planes through 3 random points; None if no trial spans a
    plane. The inliers are those of the best trial (no refit: the tolerance is what decides)."""
    rng = np.random.default_rng(seed)
    a, b, c = (P[rng.integers(0, len(P), trials)] for _ in range(3))
    nrm = np.cross(b - a, c - a)
    length = np.linalg.norm(nrm, axis=1)
    ok = length > 1e-12
    if not ok.any():
        return None
    nrm, a = nrm[ok] / length[ok, None], a[ok]
    off = np.einsum("ij,ij->i", nrm, a)
    counts = (np.abs(P @ nrm.T - off) < tol).sum(0)
    best = int(np.argmax(counts))
    return nrm[best], float(off[best]), np.abs(P @ nrm[best] - off[best]) < tol


def _box(mask: np.ndarray, pad: int) -> tuple[slice, slice]:
    """The mask's bounding box grown by `pad` pixels (clipped at the frame): where a rule needs to look."""
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return (slice(max(rows[0] - pad, 0), min(rows[-1] + pad + 1, mask.shape[0])),
            slice(max(cols[0] - pad, 0), min(cols[-1] + pad + 1, mask.shape[1])))  # fmt: skip


def _box_points(depth: np.ndarray, box: tuple[slice, slice], K: np.ndarray) -> np.ndarray:
    """(h, w, 3) camera points of the box's pixels (geometry.backproject at the pixel centres)."""
    jj, ii = np.mgrid[box]
    return backproject(np.stack([ii + 0.5, jj + 0.5], -1), depth[box], K)


def _background_planes(depth: np.ndarray, mask: np.ndarray, K: np.ndarray, tol: float) -> list[tuple]:
    """[(n, c)]: up to two planes n . x = c fitted by RANSAC to the valid pixels of the ring RING_PX outside the
    mask (rule 4), each holding PLANE_MIN of the ring pixels no plane before it holds and a tenth of the ring."""
    from skimage.morphology import dilation, disk

    box = _box(mask, RING_PX[1] + 2)
    m, d = mask[box].astype(np.uint8), depth[box]
    ring = (dilation(m, disk(RING_PX[1])) > 0) & ~(dilation(m, disk(RING_PX[0])) > 0) & np.isfinite(d) & (d > 0)
    if ring.sum() < 3 / PLANE_MIN:
        return []
    P, planes = _box_points(depth, box, K)[ring], []
    for _ in range(2):  # the table, then the wall (or the other way round)
        fit = fit_plane(P, tol) if len(P) >= 3 else None
        if fit is None or fit[2].sum() < max(PLANE_MIN * len(P), PLANE_MIN / 3 * ring.sum()):
            break
        planes.append(fit[:2])
        P = P[~fit[2]]
    return planes


def robust_point_mask(depth: np.ndarray, mask: np.ndarray, K: np.ndarray, category: str) -> tuple[np.ndarray, dict]:
    """The mask pixels that may become points, and what was dropped -> (keep (H, W) bool, report).

    depth (H, W) metres (0 or NaN: no measurement); mask (H, W) bool, a frame's (the rules count frame pixels);
    K (3, 3) the frame's intrinsics in this project's convention (pixel centres at i + 0.5); category: a
    registry name (its largest diagonal bounds the object).
    report: {"mask_pixels", "kept", "dropped": {"invalid_depth", "edge_band", "depth_outlier", "support_plane"},
    "edge_band_px"}.
    Raises BadInput, naming the counts and the minimum, when fewer than MIN_POINTS pixels remain: after rule 1 (no
    valid depth: the depth map, its units or its registration), or after all four. (The work runs on the mask's
    bounding box with a margin; a mask that touches the frame's border loses that margin there, and the
    neighbour shifts wrap around it: harmless unless the object touches two opposite borders.)
    """
    mask = np.asarray(mask, bool)
    depth = np.asarray(depth, np.float64)
    n_mask = int(mask.sum())
    valid = mask & np.isfinite(depth) & (depth > 0)
    n_valid = int(valid.sum())
    if n_valid < MIN_POINTS:
        what = "all of them are 0 or NaN" if n_valid == 0 else f"only {n_valid} {'is' if n_valid == 1 else 'are'} valid"
        raise BadInput(f"the mask has {n_mask} frame pixel{'s' * (n_mask != 1)} and {what} in the depth map; at least {MIN_POINTS} "
                       "valid depth pixels are needed (is the depth registered to the colour image, in the "
                       "frame's resolution, with 0 or NaN only where there is no measurement?)")  # fmt: skip
    win = _box(mask, EDGE_BAND_PX + 2)  # work on the mask's bounding box (plus a margin): the rest is not read
    m, d, v = mask[win], depth[win], valid[win]
    band = v & ~_interior(m, EDGE_BAND_PX)
    inner = v & ~band
    thin = inner.sum() < max(MIN_POINTS, EDGE_KEEP_MIN * n_valid)
    if thin:  # a thin or tiny object: its rim is most of it
        inner, band = v, np.zeros_like(v)
    jump = DEPTH_JUMP * float(np.median(d[v]))
    xyz = _box_points(depth, win, K)
    try:
        limit = SIZE_SLACK * get_category(category).diag_range[1]
    except ValueError as e:
        raise BadInput(str(e)) from e

    def join(sel, lo, hi):  # the box of the object with region `sel` added, or None if it grows too large
        p = xyz[sel]
        lo2, hi2 = np.minimum(lo, p.min(0)), np.maximum(hi, p.max(0))
        return (lo2, hi2) if np.linalg.norm(hi2 - lo2) <= limit else None

    # the object: the largest depth-connected region of the interior, and what joins it within the size bound
    lab = depth_regions(np.where(inner, d, 0.0), inner, jump)
    ids, counts = np.unique(lab[inner], return_counts=True)
    order = ids[np.argsort(-counts, kind="stable")]
    obj = lab == order[0]
    far = float(d[obj].max()) + BEHIND * jump  # nothing of the object is seen this far behind its largest region
    deep = float(d[obj].min()) + limit  # ... except a surface of its own, no farther behind its front than its size
    lo, hi = xyz[obj].min(0), xyz[obj].max(0)
    n_far = 0
    for i in order[1:]:
        sel = lab == i
        z = float(np.median(d[sel]))
        own = not thin and sel.sum() >= DEEP_MIN * inner.sum()  # a surface, not pixels a bleed left in the interior
        box = join(sel, lo, hi) if z <= far or (own and z <= deep) else None
        if box is None:
            n_far += int(sel.sum())  # the union would be larger than any object of the category
            continue
        obj |= sel
        lo, hi = box
    # its rim: band pixels reached from it in at most EDGE_BAND_PX depth-continuous steps, none behind `far`
    for _ in range(EDGE_BAND_PX):
        grow = np.zeros_like(obj)
        for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            src = np.roll(obj, (dr, dc), (0, 1))  # src[r, c] = obj[r - dr, c - dc]
            dz = np.abs(d - np.roll(d, (dr, dc), (0, 1)))
            grow |= src & (dz <= jump)
        grow &= band & ~obj & (d <= far)
        if not grow.any():
            break
        obj |= grow
    lo, hi = xyz[obj].min(0), xyz[obj].max(0)
    # the rest of the band. A depth-connected region of it that continues the object where it touches it (the
    # median depth step across the contact at most the jump) and lies, all of it (its 95th percentile), no
    # farther than `far` is part of it: a thin part cut off from the interior, such as a handle. Any other pixel
    # is kept only where some object pixel within EDGE_BAND_PX + 1 px in the image lies at its depth (within half
    # the jump): the table at the contact line stays, the wall or table behind the silhouette goes (a region of
    # both, joined where the table meets the wall, is split this way).
    rest = band & ~obj
    lab = depth_regions(np.where(rest, d, 0.0), rest, jump)
    pair_lab, pair_dz = [], []  # (region, depth step) of every 4-neighbour pair of a rest pixel and an object one
    for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        touch = rest & np.roll(obj, (dr, dc), (0, 1))
        pair_lab.append(lab[touch])
        pair_dz.append((d - np.roll(d, (dr, dc), (0, 1)))[touch])
    pair_lab, pair_dz = np.concatenate(pair_lab), np.concatenate(pair_dz)
    core = obj.copy()
    for i in np.unique(lab[rest]):
        sel = lab == i
        contact = pair_dz[pair_lab == i]
        if len(contact) and np.median(contact) <= jump and float(np.percentile(d[sel], 95)) <= far:
            box = join(sel, lo, hi)
            if box is not None:
                obj |= sel
                lo, hi = box
    near = np.zeros_like(rest)
    w = EDGE_BAND_PX + 1
    for dr in range(-w, w + 1):
        for dc in range(-w, w + 1):
            src = np.roll(core, (dr, dc), (0, 1))
            near |= src & (np.abs(d - np.roll(d, (dr, dc), (0, 1))) <= jump / 2)
    local = rest & ~obj & near
    if local.any():
        box = join(local, lo, hi)
        if box is not None:
            obj |= local
            lo, hi = box
    n_edge = int((rest & ~obj).sum())
    # rule 4: the band's pixels on the table or the wall beside the object (the mask's own band, thin objects too)
    tol = PLANE_TOL * float(np.median(d[v]))
    candidates, on_plane = obj & m & ~_interior(m, EDGE_BAND_PX), np.zeros_like(obj)
    for n, c in _background_planes(depth, mask, K, tol):
        on_plane |= candidates & (np.abs(xyz @ n - c) < tol)
    keep = np.zeros_like(mask)
    keep[win] = obj & ~on_plane
    n_keep = int(keep.sum())
    report = {"mask_pixels": n_mask, "kept": n_keep,
              "dropped": {"invalid_depth": n_mask - n_valid, "edge_band": n_edge, "depth_outlier": n_far,
                          "support_plane": int(on_plane.sum())},
              "edge_band_px": EDGE_BAND_PX}  # fmt: skip
    if n_keep < MIN_POINTS:
        raise BadInput(f"after filtering only {n_keep} of the mask's {n_mask} frame pixels are left (invalid "
                       f"depth {report['dropped']['invalid_depth']}, edge band {report['dropped']['edge_band']}, "
                       f"depth outliers {report['dropped']['depth_outlier']}, on the table or wall "
                       f"{report['dropped']['support_plane']}); at least {MIN_POINTS} are needed")  # fmt: skip
    return keep, report


def describe(report: dict) -> str:
    """One line for the command line: how many mask pixels were kept, and why the others were dropped."""
    d = report["dropped"]
    return (f"points from {report['kept']} of the mask's {report['mask_pixels']} pixels (dropped: "
            f"{d['invalid_depth']} without valid depth, {d['edge_band']} behind the silhouette in the "
            f"{report['edge_band_px']} px edge band, {d['depth_outlier']} too far from the object for its category, "
            f"{d.get('support_plane', 0)} on the table or wall beside it)")  # fmt: skip


# --------------------------------------------------------------------------------------------------
# Artefacts of real frames: what bench-robust applies to rendered frames (the truth stays exact)
# --------------------------------------------------------------------------------------------------

ARTEFACTS = ("clean", "dilate", "erode", "shift", "holes")
"""clean; the mask dilated or eroded by k px (a disk), or shifted by k px (a random direction: colour and depth
registered k px apart, or a detector's offset); depth holes: a fraction of the mask's pixels loses its depth in
small blobs, and every pixel within 3 px of the object's silhouette does (structured light and time-of-flight
lose the edges)."""


def _disk_op(mask: np.ndarray, k: int, op: str) -> np.ndarray:
    from skimage.morphology import dilation, disk, erosion

    f = dilation if op == "dilate" else erosion
    return f(np.asarray(mask, np.uint8), disk(k)) > 0


def apply_artefact(depth: np.ndarray, mask: np.ndarray, kind: str, strength: float, rng, edge_px: int = 3) -> tuple:
    """(depth, mask) of a frame with one artefact -> the corrupted (depth, mask); the inputs are not changed.

    kind in ARTEFACTS; strength: pixels for dilate/erode/shift (an integer), the fraction of mask pixels for
    holes (edges always lost: every pixel within edge_px of the silhouette, 3 for a 640 x 480 frame; a 64 px
    training crop is about 0.43 of the frame's scale, so make-data uses 1). rng: numpy Generator (the shift's
    direction, the holes' places).
    """
    depth, mask = np.array(depth, np.float64), np.asarray(mask, bool)
    if kind == "clean" or not strength:
        return depth, mask.copy()
    if kind in ("dilate", "erode"):
        return depth, _disk_op(mask, int(strength), kind)
    if kind == "shift":
        a = rng.uniform(0, 2 * np.pi)
        dy, dx = (int(round(strength * np.sin(a))), int(round(strength * np.cos(a))))
        out = np.zeros_like(mask)
        H, W = mask.shape
        out[max(dy, 0) : H + min(dy, 0), max(dx, 0) : W + min(dx, 0)] = \
            mask[max(-dy, 0) : H + min(-dy, 0), max(-dx, 0) : W + min(-dx, 0)]  # fmt: skip
        return depth, out
    if kind == "holes":
        edge = _disk_op(mask, edge_px, "dilate") & ~_disk_op(mask, edge_px, "erode")  # either side of the silhouette
        depth[edge] = 0.0
        inner = (mask & ~edge).reshape(-1)
        inside = np.flatnonzero(inner)
        # the wanted fraction counts the whole mask, the blobs fall inside the edge band: a small mask may have
        # fewer interior pixels than wanted, so the blobs stop once every interior pixel is a hole
        want = min(int(strength * mask.sum()), len(inside))
        holes = np.zeros(mask.size, bool)
        W, made = mask.shape[1], 0
        while made < want:  # 3 x 3 blobs at random interior pixels
            c = int(rng.choice(inside))
            r, q = divmod(c, W)
            for dr in (-1, 0, 1):
                for dq in (-1, 0, 1):
                    rr, qq = r + dr, q + dq
                    if 0 <= rr < mask.shape[0] and 0 <= qq < W and not holes[rr * W + qq]:
                        holes[rr * W + qq] = True
                        made += int(inner[rr * W + qq])
        depth.reshape(-1)[holes] = 0.0
        return depth, mask.copy()
    raise ValueError(f"unknown artefact {kind!r}; known: {', '.join(ARTEFACTS)}")


def add_background(depth: np.ndarray, ids: np.ndarray, K: np.ndarray, inst: dict, rng, gap=(0.10, 0.25)) -> np.ndarray:
    """A frame's background given depth: the table the object stands on, and a wall behind it.

    The table is the plane through the bottom of the object's box, perpendicular to its up axis (R's y column);
    the wall faces the camera, tilted by up to 15 deg, `gap` metres (drawn) behind the farthest object pixel.
    depth (H, W) metres with 0 where nothing was rendered; ids (H, W) instance ids, 255 = background
    (render_frame's); K (3, 3) this project's convention; inst: the object's record (R, t, size). Returns the
    new depth (H, W): the object where it was, else the nearer of table and wall."""
    H, W = depth.shape
    far = float(depth[ids != 255].max()) + rng.uniform(*gap)
    tilt = np.tan(np.deg2rad(rng.uniform(-15, 15, 2)))
    jj, ii = np.mgrid[0:H, 0:W]
    wall = far * (1 + tilt[0] * (ii - W / 2) / W + tilt[1] * (jj - H / 2) / H)
    R, t, size = (np.asarray(inst[k], np.float64) for k in ("R", "t", "size"))
    up = R[:, 1]
    bottom = t - up * size[1] / 2
    ray = np.stack([(ii + 0.5 - K[0, 2]) / K[0, 0], (jj + 0.5 - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        z_table = (up @ bottom) / (ray @ up)  # ray z: the table's depth along each pixel's ray
    table = np.isfinite(z_table) & (z_table > 0) & (z_table < wall)
    back = np.where(table, z_table, wall)
    return np.where(ids == 255, back, depth)
