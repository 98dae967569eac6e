"""Procedural category meshes in the canonical NOCS frame, and `load_mesh` for your own mesh files.

`make_object(category, seed)` builds one instance of a parametric family with trimesh and returns it in
the canonical NOCS frame (README, "Conventions"): y up, centred at the tight bounding-box centre, bounding-box
diagonal 1. The same (category, seed) always gives the same bytes: every draw comes from
`np.random.default_rng([category_id, seed])`, never from a global generator.

Every mesh is a union of *parts*. Each part is a closed surface with consistent outward winding (so a
renderer may cull back faces) and every thin wall has real thickness (a closed profile). Parts may overlap
(a handle's ends are buried in the mug wall); nothing is booleaned. The returned `trimesh.Trimesh` carries

- `visual.face_colors`: (F, 4) uint8, an instance palette with part patterns (a label, a keyboard, a lens
  ring, an inside glaze), so that RGB tells parts and orientation apart;
- `metadata["part_names"]`: list[str], `metadata["face_part"]`: (F,) int64 index into it, aligned with
  `faces` (the mesh is built with `process=False`, so trimesh never merges or reorders faces);
- `metadata["category"]`, `metadata["seed"]` and `metadata["params"]` (the drawn family parameters).

The families (sizes are relative, before the final NOCS normalisation; "p" is the probability of a part):

- bottle (y-cone): a lathe of base (optional punt and foot chamfer), straight or waisted body, shoulder
  of variable roundness (superellipse exponent 1 = cone ... 3 = square), neck of variable radius and
  length, optional lip bead, an open mouth; a cap (p = 0.75) of variable height, optionally ribbed.
  Colours: glass/plastic tint, a label band (sometimes two-tone), cap.
- bowl (y-cone): a closed thick-walled lathe: depth, base radius, flare (wall curve exponent), wall
  thickness, optional foot ring (p = 0.7), optional flat flange at the rim (p = 0.3). Colours: outside,
  a different inside glaze, a rim band, the foot.
- camera (front +z): a box body (wider than tall), a stepped lens barrel toward +z (mount, barrel, grip
  ring, front rim, recessed glass; radius, length and x offset vary), a shutter button on top (right
  side seen from behind, at +x), optional viewfinder/flash hump (p = 0.6), grip on the front (p = 0.6)
  and mode dial (p = 0.5). Colours: body, lens ring accent, dark glass, red or silver button.
- can (y-cone): a lathe with a domed bottom and foot ring, body, necked-in top (neck taper), a rim bead
  standing above a recessed lid; a pull tab (a thin box) lies on the lid. The top and the bottom differ
  (rim, recess and neck on top, dome and foot below), which is what makes it y-cone, not y-cylinder.
  Height/diameter ratio 0.8 ... 2.0. Colours: a body colour, a label band with a logo patch, metal ends.
- laptop (front +z): a base slab with a keyboard and touchpad drawn in face colours on its top, a lid
  hinged along x at the back (-z) and opened 95 ... 130 degrees from the base (the screen, drawn in face
  colours inside a bezel, faces the user at +z), an optional hinge barrel (p = 0.5). Aspect, base and
  lid thickness vary.
- mug (front +x): a closed thick-walled lathe (height, radius, taper, belly, wall thickness), a handle
  toward +x swept along a superellipse arc (exponent 2 = C-shaped ... 5 = D-shaped, width, reach and
  elliptical cross-section vary). Part "handle" is what the data generator uses to decide handle
  visibility. Colours: an unglazed foot, outside, a different inside, optional stripe, handle (same or
  accent colour); no logo, so a mug whose handle is hidden stays as ambiguous as a real one.

`load_mesh(path, category, up="z", front="y")` reads any mesh trimesh can (obj, stl, ply, glb, ...; the
geometries of a scene are merged with their transforms), rotates the file's `up` axis to +y and its
`front` axis to the category's front, and returns the same conventions as `make_object`.
"""

from __future__ import annotations

import colorsys
import os
import sys
import time
from dataclasses import dataclass

import numpy as np
import trimesh

from .categories import CATEGORY_NAMES, category_id, get_category
from .geometry import axis_angle_to_matrix, rot_x

DEFAULT_COLOR = np.array([190, 190, 190, 255], dtype=np.uint8)
"""The plain light-grey material `load_mesh` gives a file (or a part of one) that carries no colour."""

N_SEG = 32  # segments around a lathe's axis for the big parts (small parts use fewer)


# --- parts: closed, outward-wound pieces that know their colours -------------------------------------------


@dataclass
class Part:
    """One closed surface of an object, with a colour per face."""

    name: str  # part name, e.g. "handle"; several pieces may share a name (they become one part)
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64, counter-clockwise seen from outside (trimesh's outward normals)
    colors: np.ndarray  # (F, 4) uint8 RGBA

    def moved(self, R: np.ndarray | None = None, t=(0.0, 0.0, 0.0)) -> Part:
        """The part with its vertices mapped to R v + t (a rotation keeps the winding outward)."""
        v = self.vertices if R is None else self.vertices @ np.asarray(R).T
        return Part(self.name, v + np.asarray(t, dtype=np.float64), self.faces, self.colors)


def lathe(profile, n_seg: int = N_SEG):
    """Revolve a profile about the y axis into one closed surface.

    profile: (P, 2) points (r, y). The first and the last lie on the axis (r = 0: they become the two
      poles); every other point has r > 0. Walk the profile with the solid on your left (counter-clockwise
      around the cross-section, r to the right and y up): e.g. a cylinder is (0,0) (R,0) (R,h) (0,h).
    Returns vertices (2 + (P-2) n, 3), faces (2 n (P-2), 3), seg (F,) the profile edge of each face (edge s
    joins profile[s] and profile[s+1]; this is how colour bands are addressed) and ang (F,) the angular
    step j of each face (angle 2 pi j / n_seg, for patches such as a logo).
    """
    p = np.asarray(profile, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3:
        raise ValueError(f"a lathe profile must be (P >= 3, 2) points (r, y), got shape {p.shape}")
    if p[0, 0] != 0 or p[-1, 0] != 0 or np.any(p[1:-1, 0] <= 0):
        raise ValueError("a lathe profile must start and end on the axis (r = 0) with r > 0 in between")
    rings = len(p) - 2
    theta = 2 * np.pi * np.arange(n_seg) / n_seg
    r, y = p[1:-1, 0, None], p[1:-1, 1, None]
    ring_v = np.stack([r * np.cos(theta), np.broadcast_to(y, r.shape[:1] + theta.shape), r * np.sin(theta)], -1)
    vertices = np.concatenate([[[0.0, p[0, 1], 0.0]], ring_v.reshape(-1, 3), [[0.0, p[-1, 1], 0.0]]])
    j = np.arange(n_seg)
    jn = (j + 1) % n_seg
    ring = lambda i, jj: 1 + i * n_seg + jj  # vertex index of ring i, angular step jj
    top = 1 + rings * n_seg
    faces = [np.stack([np.zeros(n_seg, int), ring(0, j), ring(0, jn)], 1)]  # bottom fan (normal -y side)
    segs, angs = [np.zeros(n_seg, int)], [j]
    for i in range(rings - 1):  # quad (a, b, c, d) = (i j, i j+1, i+1 j+1, i+1 j), split as (a c b) (a d c)
        a, b, c, d = ring(i, j), ring(i, jn), ring(i + 1, jn), ring(i + 1, j)
        faces += [np.stack([a, c, b], 1), np.stack([a, d, c], 1)]
        segs += [np.full(2 * n_seg, i + 1)]
        angs += [j, j]
    faces.append(np.stack([np.full(n_seg, top), ring(rings - 1, jn), ring(rings - 1, j)], 1))  # top fan
    segs.append(np.full(n_seg, rings))
    angs.append(j)
    return vertices, np.concatenate(faces).astype(np.int64), np.concatenate(segs), np.concatenate(angs)


def grid_box(extents, counts=(1, 1, 1)):
    """A closed axis-aligned box centred at the origin whose six sides are subdivided into grids.

    extents: (3,) side lengths; counts: (nx, ny, nz) cells along each axis (every side that spans an axis
    uses that axis's count, so neighbouring sides share their boundary vertices and the box is watertight).
    Returns vertices (V, 3), faces (F, 3), side (F,) = 2 axis + (1 on the + side, 0 on the - side), and cell
    (F, 2) the grid cell (u, v) of each face on its side, with (u, v) = the cyclic axes after the normal
    (x side: (y, z), y side: (z, x), z side: (x, y)); cell indices count from the - end of each axis.
    """
    ext = np.asarray(extents, dtype=np.float64)
    n = [int(c) for c in counts]
    axes = [np.linspace(-e / 2, e / 2, c + 1) for e, c in zip(ext, n)]
    ii, jj, kk = np.meshgrid(*(np.arange(c + 1) for c in n), indexing="ij")
    on_surface = (ii == 0) | (ii == n[0]) | (jj == 0) | (jj == n[1]) | (kk == 0) | (kk == n[2])
    index = np.full(on_surface.shape, -1, dtype=np.int64)
    index[on_surface] = np.arange(on_surface.sum())
    vertices = np.stack([axes[0][ii[on_surface]], axes[1][jj[on_surface]], axes[2][kk[on_surface]]], -1)
    faces, side, cell = [], [], []
    for ax in range(3):
        u, v = (ax + 1) % 3, (ax + 2) % 3
        for hi in (0, 1):
            uu, vv = np.meshgrid(np.arange(n[u]), np.arange(n[v]), indexing="ij")
            uu, vv = uu.ravel(), vv.ravel()

            def vid(du, dv, uu=uu, vv=vv, ax=ax, u=u, v=v, hi=hi):
                idx = [None, None, None]
                idx[ax] = np.full_like(uu, n[ax] * hi)
                idx[u], idx[v] = uu + du, vv + dv
                return index[idx[0], idx[1], idx[2]]

            a, b, c, d = vid(0, 0), vid(1, 0), vid(1, 1), vid(0, 1)  # b = one step along u, d along v
            # u x v = the axis normal, so (a b c) (a c d) face the + side; reverse them on the - side
            tris = (
                [np.stack([a, b, c], 1), np.stack([a, c, d], 1)]
                if hi
                else [np.stack([a, c, b], 1), np.stack([a, d, c], 1)]
            )
            faces += tris
            side += [np.full(2 * len(uu), 2 * ax + hi)]
            cell += [np.stack([uu, vv], 1)] * 2
    return vertices, np.concatenate(faces), np.concatenate(side), np.concatenate(cell)


def tube(path, a: float, b: float, n_seg: int = 10):
    """A closed tube swept along a planar path in the xy plane, elliptical section, flat end caps.

    path: (M, 3) points with z = 0, M >= 2; a: half-width of the section in the path's plane; b: half-width
    along z. Returns vertices (2 + M n, 3) and faces (2 n M, 3).
    """
    path = np.asarray(path, dtype=np.float64)
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.cross([0.0, 0.0, 1.0], tangent)  # in-plane, 90 degrees counter-clockwise of the tangent
    phi = 2 * np.pi * np.arange(n_seg) / n_seg
    ring_v = (
        path[:, None]
        + a * np.cos(phi)[None, :, None] * normal[:, None]
        + b * np.sin(phi)[None, :, None] * np.array([0.0, 0.0, 1.0])
    )
    m = len(path)
    vertices = np.concatenate([path[:1], ring_v.reshape(-1, 3), path[-1:]])
    j = np.arange(n_seg)
    jn = (j + 1) % n_seg
    ring = lambda i, jj: 1 + i * n_seg + jj
    last = 1 + m * n_seg
    # the section (normal, z) is right-handed about the tangent, so the swept quads face outward as
    # (a b c) (a c d) with b one step along phi and d one step along the path; the caps close the ends
    faces = [np.stack([np.zeros(n_seg, int), ring(0, jn), ring(0, j)], 1)]
    for i in range(m - 1):
        a_, b_, c_, d_ = ring(i, j), ring(i, jn), ring(i + 1, jn), ring(i + 1, j)
        faces += [np.stack([a_, b_, c_], 1), np.stack([a_, c_, d_], 1)]
    faces.append(np.stack([np.full(n_seg, last), ring(m - 1, j), ring(m - 1, jn)], 1))
    return vertices, np.concatenate(faces).astype(np.int64)


# --- colours -------------------------------------------------------------------------------------------------


def _rgb(h: float, s: float, v: float) -> np.ndarray:
    """An opaque RGBA uint8 colour from HSV in [0, 1] (hue wraps)."""
    r, g, b = colorsys.hsv_to_rgb(h % 1.0, float(np.clip(s, 0, 1)), float(np.clip(v, 0, 1)))
    return np.array([round(255 * r), round(255 * g), round(255 * b), 255], dtype=np.uint8)


def _random_color(rng: np.random.Generator, s=(0.45, 0.9), v=(0.45, 0.95)) -> np.ndarray:
    return _rgb(rng.uniform(), rng.uniform(*s), rng.uniform(*v))


def _distinct(rng: np.random.Generator, base: np.ndarray, min_dist: float = 90.0) -> np.ndarray:
    """A random colour at least `min_dist` (RGB units) away from `base`, so two parts never look alike."""
    for _ in range(64):
        c = _random_color(rng, s=(0.2, 0.9), v=(0.25, 0.98))
        if np.linalg.norm(c[:3].astype(float) - base[:3].astype(float)) >= min_dist:
            return c
    return _rgb(0, 0, 0.1 if base[:3].mean() > 128 else 0.95)  # black or white, whichever is far


def _metal(rng: np.random.Generator) -> np.ndarray:
    return _rgb(rng.uniform(0.5, 0.65), rng.uniform(0.0, 0.12), rng.uniform(0.6, 0.85))


def _lathe_part(name, profile, color_of_seg, n_seg=N_SEG, color_of_face=None) -> Part:
    """A lathe part whose face colours come from its profile edge (and optionally the angular step)."""
    v, f, seg, ang = lathe(profile, n_seg)
    colors = np.stack([color_of_seg(int(s)) for s in range(len(profile) - 1)])[seg]
    if color_of_face is not None:
        colors = color_of_face(colors, seg, ang)
    return Part(name, v, f, colors)


def _box_part(name, extents, color, counts=(1, 1, 1), center=(0.0, 0.0, 0.0)) -> Part:
    v, f, _, _ = grid_box(extents, counts)
    return Part(name, v + np.asarray(center, dtype=np.float64), f, np.tile(color, (len(f), 1)))


def _bands(edges: list[tuple[int, np.ndarray]], n_edges: int) -> list[np.ndarray]:
    """Expand [(first_edge, colour), ...] (sorted by first_edge) into one colour per profile edge."""
    out = []
    for s in range(n_edges):
        out.append([c for first, c in edges if first <= s][-1])
    return out


# --- the six families ------------------------------------------------------------------------------------------


def _bottle(rng: np.random.Generator):
    R = 1.0
    body_h = rng.uniform(2.2, 4.0)  # straight (or waisted) body
    shoulder_h = rng.uniform(0.35, 1.0)
    shoulder_e = rng.uniform(1.0, 3.0)  # superellipse exponent: 1 cone, 2 round, 3 square-ish
    neck_r = rng.uniform(0.25, 0.45)
    neck_h = rng.uniform(0.25, 1.3)
    waist = rng.uniform(0.0, 0.12) if rng.uniform() < 0.4 else 0.0  # body pinched at mid height
    punt = rng.uniform(0.05, 0.25) if rng.uniform() < 0.5 else 0.0  # the bottom pushed up inside
    lip = rng.uniform() < 0.6  # a bead around the mouth
    has_cap = rng.uniform() < 0.75
    cap_h = rng.uniform(0.2, 0.6)
    label_lo, label_hi = sorted(rng.uniform(0.15, 0.9, size=2) * body_h)
    if label_hi - label_lo < 0.3:
        label_hi = min(label_lo + 0.3, 0.95 * body_h)

    foot = 0.08
    # profile (r, y), solid on the left: bottom centre -> base -> body -> shoulder -> neck -> mouth
    prof = [(0.0, punt), (0.5 * R, punt * 0.35), (R - foot, 0.0), (R, foot)]
    body_ys = sorted({*np.linspace(foot, body_h, 5)[1:], label_lo, label_hi})
    for y in body_ys:
        t = (y - foot) / (body_h - foot)
        prof.append((R * (1 - waist * np.sin(np.pi * t) ** 2), y))
    i_label = [i for i, (_, y) in enumerate(prof) if y == label_lo][0]
    i_label_end = [i for i, (_, y) in enumerate(prof) if y == label_hi][0]
    for t in np.linspace(0, 1, 6)[1:]:  # superellipse quadrant from (R, body_h) to (neck_r, body_h + sh)
        prof.append((neck_r + (R - neck_r) * (1 - t**shoulder_e) ** (1 / shoulder_e), body_h + shoulder_h * t))
    top = body_h + shoulder_h + neck_h
    if lip:
        prof += [(neck_r, top - 0.12), (neck_r * 1.15, top - 0.09), (neck_r * 1.15, top - 0.02)]
    prof += [(neck_r, top), (neck_r * 0.75, top), (neck_r * 0.75, top - 0.15), (0.0, top - 0.15)]
    i_mouth = len(prof) - 4

    glass = _rgb(rng.choice([0.1, 0.3, 0.55, 0.6, 0.0]), rng.uniform(0.2, 0.8), rng.uniform(0.35, 0.9))
    label = _distinct(rng, glass)
    two_tone = rng.uniform() < 0.4  # the label's upper half in a second colour
    label2 = _distinct(rng, label, 60) if two_tone else label
    inside = (glass.astype(int) * 0.4).astype(np.uint8)  # the mouth, seen into the dark neck
    inside[3] = 255
    mid = (i_label + i_label_end) // 2 if two_tone else i_label_end
    colors = _bands(
        [(0, glass), (i_label, label), (mid, label2), (i_label_end, glass), (i_mouth, inside)], len(prof) - 1
    )
    parts = [_lathe_part("body", prof, lambda s: colors[s])]
    ribbed = False
    if has_cap:
        cap_r = neck_r * (1.22 if lip else 1.12)
        y0 = top - min(cap_h, neck_h) * 0.85  # the cap sits over the neck top
        ribbed = bool(rng.uniform() < 0.5)
        cap_color = _distinct(rng, glass)
        cp = [(0.0, y0), (cap_r, y0)]
        if ribbed:  # a grip ring near the bottom of the cap
            cp += [(cap_r * 1.06, y0 + 0.03), (cap_r * 1.06, y0 + 0.09), (cap_r, y0 + 0.12)]
        cp += [(cap_r, top + 0.04), (cap_r * 0.9, top + 0.07), (0.0, top + 0.07)]
        parts.append(_lathe_part("cap", cp, lambda s: cap_color, n_seg=24))
    params = dict(
        body_h=body_h, shoulder_h=shoulder_h, shoulder_e=shoulder_e, neck_r=neck_r, neck_h=neck_h,
        waist=waist, punt=punt, lip=lip, cap=has_cap, cap_h=cap_h, cap_ribbed=ribbed, two_tone=two_tone,
    )  # fmt: skip
    return parts, params


def _bowl(rng: np.random.Generator):
    R = 1.0  # rim radius
    depth = rng.uniform(0.45, 0.9)
    r_base = rng.uniform(0.3, 0.6)
    flare = rng.uniform(0.35, 1.0)  # wall r(t) = r_base + (R - r_base) t^flare: < 1 rounder, 1 conical
    w = rng.uniform(0.03, 0.07)  # wall thickness
    has_foot = rng.uniform() < 0.7
    foot_h = rng.uniform(0.04, 0.1) if has_foot else 0.0
    foot_r = r_base * rng.uniform(0.6, 0.85)
    flange = rng.uniform(0.06, 0.15) if rng.uniform() < 0.3 else 0.0
    n_wall = 7

    y0 = foot_h  # underside of the bowl proper
    prof = [(0.0, y0)]
    if has_foot:
        fw = 0.05
        prof += [(foot_r - fw, y0), (foot_r - fw, 0.0), (foot_r, 0.0), (foot_r + 0.02, y0)]
    i_wall = len(prof)
    ts = np.linspace(0, 1, n_wall)
    for t in ts:
        prof.append((r_base + (R - r_base) * t**flare, y0 + depth * t))
    top = y0 + depth
    if flange:  # a flat ring sticking out at the rim, then back over its top
        prof += [(R + flange, top), (R + flange, top + w), (R - w / 2, top + w)]
    else:  # a rounded lip
        prof += [(R - w / 2 + w / 2 * np.cos(a), top + w / 2 * np.sin(a)) for a in np.linspace(0, np.pi, 5)[1:-1]]
    i_inside = len(prof)
    rb_in, rim_in = r_base - w, R - w
    floor = y0 + w
    for t in ts[::-1]:  # the inner wall, walked downward
        prof.append((rb_in + (rim_in - rb_in) * t**flare, floor + (top - floor) * t))
    prof.append((0.0, floor))

    outside = _random_color(rng)
    inside = _distinct(rng, outside)
    rim = _distinct(rng, inside, 60) if rng.uniform() < 0.5 else outside
    foot_c = _distinct(rng, outside, 50) if has_foot else outside
    colors = _bands([(0, foot_c), (i_wall, outside), (i_wall + n_wall - 2, rim), (i_inside - 1, inside)], len(prof) - 1)
    params = dict(depth=depth, r_base=r_base, flare=flare, wall=w, foot=has_foot, foot_h=foot_h, flange=flange)
    return [_lathe_part("body", prof, lambda s: colors[s])], params


def _camera(rng: np.random.Generator):
    W = 1.0
    H = rng.uniform(0.55, 0.8) * W
    D = rng.uniform(0.3, 0.5) * W
    lens_r = rng.uniform(0.18, min(0.3, 0.38 * H))
    lens_l = rng.uniform(0.15, 0.6)
    has_hump = rng.uniform() < 0.6
    has_grip = rng.uniform() < 0.6
    has_dial = rng.uniform() < 0.5
    lens_x = rng.uniform(0.0, 0.12) if has_grip else rng.uniform(-0.12, 0.1)  # clear of the grip
    lens_y = rng.uniform(-0.08, 0.0) * H

    body_c = _rgb(rng.uniform(), rng.uniform(0.0, 0.5), rng.choice([rng.uniform(0.08, 0.2), rng.uniform(0.6, 0.9)]))
    accent = _distinct(rng, body_c)
    glass = _rgb(rng.uniform(0.55, 0.75), rng.uniform(0.5, 0.9), rng.uniform(0.15, 0.3))
    barrel = _metal(rng) if rng.uniform() < 0.4 else (body_c.astype(int) * 0.8).astype(np.uint8)
    barrel[3] = 255
    button = _rgb(0.0, 0.85, 0.8) if rng.uniform() < 0.5 else _metal(rng)

    parts = [_box_part("body", (W, H, D), body_c)]
    # the lens is a lathe about its own y axis, then turned so that y -> +z (rot_x(+90 deg)); it starts
    # inside the body so the join is hidden
    L, r = lens_l, lens_r
    lp = [(0.0, 0.0), (r * 1.1, 0.0), (r * 1.1, 0.08 + 0.02), (r, 0.1), (r, 0.3 * L + 0.1)]
    lp += [(r * 1.06, 0.3 * L + 0.1), (r * 1.06, 0.7 * L + 0.1), (r, 0.7 * L + 0.1), (r, L + 0.1)]
    lp += [(r * 0.82, L + 0.1), (r * 0.82, L + 0.06), (0.0, L + 0.04)]
    lens_colors = _bands([(0, barrel), (5, accent), (7, barrel), (9, glass)], len(lp) - 1)
    lens = _lathe_part("lens", lp, lambda s: lens_colors[s])
    parts.append(lens.moved(rot_x(np.pi / 2), (lens_x, lens_y, D / 2 - 0.03)))
    hump_w = hump_h = 0.0
    if has_hump:  # viewfinder / flash housing above the lens
        hump_w, hump_h = rng.uniform(0.2, 0.3) * W, rng.uniform(0.08, 0.18) * H
        parts.append(
            _box_part("hump", (hump_w, hump_h + 0.02, D * 0.7), body_c, center=(lens_x, H / 2 + hump_h / 2 - 0.01, 0.0))
        )
    # shutter button on top, on the right when seen from behind (+x), clear of the hump
    br, bh = rng.uniform(0.04, 0.07), rng.uniform(0.03, 0.06)
    bx = min(max(rng.uniform(0.28, 0.38), lens_x + hump_w / 2 + br + 0.02), W / 2 - br - 0.02)
    bz = rng.uniform(-0.1, 0.1) * D
    bp = [(0.0, 0.0), (br, 0.0), (br, bh + 0.02), (br * 0.8, bh + 0.03), (0.0, bh + 0.03)]
    parts.append(_lathe_part("button", bp, lambda s: button, n_seg=16).moved(t=(bx, H / 2 - 0.02, bz)))
    grip_w = 0.0
    if has_grip:  # a hand grip on the front, on the left when seen from behind (-x)
        grip_w, grip_d = rng.uniform(0.1, 0.15) * W, rng.uniform(0.06, 0.14)
        parts.append(
            _box_part(
                "grip",
                (grip_w, 0.88 * H, grip_d + 0.02),
                accent,
                center=(-W / 2 + grip_w / 2 + 0.02, 0.0, D / 2 + grip_d / 2 - 0.01),
            )
        )
    if has_dial:  # mode dial on top, left
        dr, dh = rng.uniform(0.06, 0.1), rng.uniform(0.03, 0.06)
        dp = [(0.0, 0.0), (dr, 0.0), (dr, dh + 0.02), (0.0, dh + 0.02)]
        dx = -W / 2 + dr + 0.04
        if has_hump:
            dx = min(dx, lens_x - hump_w / 2 - dr - 0.02)
        parts.append(_lathe_part("dial", dp, lambda s: barrel, n_seg=16).moved(t=(dx, H / 2 - 0.02, 0.0)))
    params = dict(
        height=H, depth=D, lens_r=lens_r, lens_l=lens_l, lens_x=lens_x, hump=has_hump, hump_w=hump_w,
        hump_h=hump_h, grip=has_grip, grip_w=grip_w, dial=has_dial,
    )  # fmt: skip
    return parts, params


def _can(rng: np.random.Generator):
    R = 1.0
    H = rng.uniform(1.6, 4.0)  # height / diameter 0.8 ... 2.0
    neck_r = rng.uniform(0.78, 0.9) * R  # the top is necked in
    neck_h = rng.uniform(0.18, 0.32)
    rim_h = rng.uniform(0.03, 0.06)  # the rim bead stands above the lid by this
    recess = rng.uniform(0.06, 0.12)  # the lid sits this far below the rim top
    dome = rng.uniform(0.08, 0.2)  # the bottom is pushed up in the middle
    foot_r = rng.uniform(0.7, 0.82) * R

    prof = [(0.0, dome), (0.55 * foot_r, dome * 0.6), (foot_r, 0.0), (foot_r + 0.06, 0.0), (R, 0.1)]
    i_body = len(prof) - 1
    label_lo, label_hi = 0.1 + (H - 0.1 - neck_h) * np.array(sorted(rng.uniform(0.05, 0.95, 2)))
    if label_hi - label_lo < 0.25:
        label_lo, label_hi = 0.2, H - neck_h - 0.05
    prof += [(R, label_lo), (R, label_hi), (R, H - neck_h)]
    i_top = len(prof) - 1
    y_rim = H - rim_h
    prof += [(neck_r, y_rim - 0.02), (neck_r + 0.02, y_rim), (neck_r + 0.02, H), (neck_r - 0.05, H)]
    prof += [(neck_r - 0.06, H - recess), (0.0, H - recess)]

    body_c = _random_color(rng)
    label_c = _distinct(rng, body_c)
    logo_c = _distinct(rng, label_c)
    metal = _metal(rng)
    colors = _bands(
        [(0, metal), (i_body, body_c), (i_body + 1, label_c), (i_body + 2, body_c), (i_top, metal)], len(prof) - 1
    )
    logo_j0 = int(rng.integers(0, N_SEG))
    logo_w = int(rng.integers(3, 8))

    def logo(colors, seg, ang):  # a patch of the label band in a third colour (breaks colour symmetry only)
        hit = (seg == i_body + 1) & (((ang - logo_j0) % N_SEG) < logo_w)
        colors = colors.copy()
        colors[hit] = logo_c
        return colors

    parts = [_lathe_part("body", prof, lambda s: colors[s], color_of_face=logo)]
    # the pull tab: a thin slab lying on the lid, off centre toward +z
    tab_l, tab_w, tab_t = rng.uniform(0.25, 0.4) * neck_r, rng.uniform(0.14, 0.22) * neck_r, 0.025
    tab_z = rng.uniform(0.15, 0.3) * neck_r
    tab_y = H - recess + tab_t / 2 - 0.005
    parts.append(_box_part("tab", (tab_w, tab_t, tab_l), _metal(rng), center=(0.0, tab_y, tab_z)))
    params = dict(height=H, neck_r=neck_r, neck_h=neck_h, rim_h=rim_h, recess=recess, dome=dome, tab_l=tab_l)
    return parts, params


def _laptop(rng: np.random.Generator):
    W = 1.0
    Db = rng.uniform(0.6, 0.75) * W  # base depth along z
    tb = rng.uniform(0.02, 0.045) * W  # base thickness
    Dl = Db * rng.uniform(0.93, 1.0)  # lid depth (its length from the hinge)
    tl = rng.uniform(0.012, 0.03) * W
    angle = np.radians(rng.uniform(95.0, 130.0))  # opening angle between the base top and the screen
    has_hinge = rng.uniform() < 0.5
    nx, nz = 16, 12

    shell = _rgb(rng.uniform(), rng.uniform(0.0, 0.35), rng.uniform(0.2, 0.9))
    keys = _rgb(0, 0, rng.uniform(0.05, 0.2)) if shell[:3].mean() > 110 else _rgb(0, 0, rng.uniform(0.75, 0.9))
    keys2 = (keys.astype(int) * 0.8 + 20).astype(np.uint8)
    keys2[3] = 255
    pad = _distinct(rng, shell, 40)
    bezel = _rgb(0, 0, rng.uniform(0.03, 0.12))
    screen_hue = rng.uniform()
    logo = _distinct(rng, shell)

    # base: keyboard rows at the back (small z cell index = -z), touchpad in front of it, on the top side
    v, f, side, cell = grid_box((W, tb, Db), (nx, 1, nz))
    colors = np.tile(shell, (len(f), 1))
    top = side == 3  # the +y side; its cells are (u, v) = (z, x)
    kz, kx = cell[:, 0], cell[:, 1]
    key_rows = top & (kz >= 1) & (kz <= int(0.55 * nz)) & (kx >= 1) & (kx <= nx - 2)
    colors[key_rows] = np.where(((kz + kx) % 2 == 0)[key_rows, None], keys, keys2)
    touch = top & (kz >= int(0.7 * nz)) & (kz <= nz - 2) & (kx >= nx // 3) & (kx < nx - nx // 3)
    colors[touch] = pad
    parts = [Part("base", v + np.array([0.0, tb / 2, 0.0]), f, colors)]

    # lid, closed position: lying above the base from the hinge (z = 0) toward +z, screen facing -y
    lx, lz = 8, 6
    v, f, side, cell = grid_box((W * 0.99, tl, Dl), (lx, 1, lz))
    colors = np.tile(shell, (len(f), 1))
    sz, sx = cell[:, 0], cell[:, 1]
    screen = side == 2  # the -y side
    colors[screen] = bezel
    inner = screen & (sz >= 1) & (sz <= lz - 2) & (sx >= 1) & (sx <= lx - 2)
    shade = 0.45 + 0.4 * sz[inner] / lz  # a vertical gradient: the screen's top and bottom differ
    colors[inner] = np.stack([_rgb(screen_hue, 0.6, s) for s in shade])
    back_logo = (side == 3) & (sz >= lz // 2 - 1) & (sz <= lz // 2) & (sx >= lx // 2 - 1) & (sx <= lx // 2)
    colors[back_logo] = logo
    lid = Part("lid", v + np.array([0.0, tl / 2, Dl / 2]), f, colors)
    # open it: rot_x(-angle) turns the lid's +z (hinge -> front edge) to (0, sin a, cos a): up and back
    parts.append(lid.moved(rot_x(-angle), (0.0, tb, -Db / 2 + 0.005)))
    if has_hinge:  # a hinge barrel along x at the back edge
        hr = max(tb, tl) * 0.6
        hp = [(0.0, -0.35 * W), (hr, -0.35 * W), (hr, 0.35 * W), (0.0, 0.35 * W)]
        barrel = _lathe_part("hinge", hp, lambda s: keys, n_seg=16)
        R_yx = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # a rotation with y -> x
        parts.append(barrel.moved(R_yx, (0.0, tb, -Db / 2 + 0.005)))
    params = dict(
        base_depth=Db, base_thick=tb, lid_depth=Dl, lid_thick=tl, angle_deg=float(np.degrees(angle)), hinge=has_hinge
    )
    return parts, params


def _mug(rng: np.random.Generator):
    rb = 1.0  # bottom radius
    rt = rb * rng.uniform(0.85, 1.15)  # top radius (taper)
    h = rng.uniform(1.6, 2.8)
    belly = rng.uniform(-0.06, 0.1) if rng.uniform() < 0.4 else 0.0  # bulge at mid height
    w = rng.uniform(0.05, 0.1)  # wall thickness
    wb = rng.uniform(0.08, 0.15)  # bottom thickness
    chamfer = rng.uniform(0.03, 0.1)
    n_wall = 6
    r_out = lambda t: rb + (rt - rb) * t + belly * np.sin(np.pi * t)

    prof = [(0.0, 0.0), (rb - chamfer, 0.0)]
    ts = np.linspace(0, 1, n_wall)
    for t in ts:
        prof.append((r_out(t), chamfer + (h - chamfer) * t))
    prof += [(r_out(1) - w / 2 + w / 2 * np.cos(a), h + w / 2 * np.sin(a)) for a in np.linspace(0, np.pi, 5)[1:-1]]
    i_inside = len(prof) - 1
    for t in ts[::-1]:  # the inner wall, walked downward to the inner floor
        prof.append((r_out(t) - w, wb + (h - wb) * t))
    prof.append((0.0, wb))

    outside = _random_color(rng)
    inside = _distinct(rng, outside)
    has_stripe = rng.uniform() < 0.4
    stripe = _distinct(rng, outside, 60)
    clay = _rgb(rng.uniform(0.05, 0.12), rng.uniform(0.15, 0.4), rng.uniform(0.55, 0.8))  # unglazed foot
    if np.linalg.norm(clay[:3].astype(float) - outside[:3]) < 40:
        clay = _distinct(rng, outside, 60)
    edges = [(0, clay), (2, outside), (i_inside, inside)]  # edges 0, 1: the underside and its chamfer
    if has_stripe:
        edges = [(0, clay), (2, outside), (3, stripe), (4, outside), (i_inside, inside)]
    colors = _bands(edges, len(prof) - 1)
    parts = [_lathe_part("body", prof, lambda s: colors[s])]

    # the handle: a superellipse arc in the xy plane from the top attachment out to +x and back down;
    # both ends sit in the middle of the wall, so they are buried in it
    shape_e = rng.uniform(2.0, 5.0)  # 2: C-shaped (elliptic arc), 5: D-shaped (squarish)
    y_top, y_bot = h * rng.uniform(0.72, 0.88), h * rng.uniform(0.15, 0.35)
    reach = rng.uniform(0.45, 0.85)  # how far the handle stands out from the wall
    ta, tb = rng.uniform(0.06, 0.1), rng.uniform(0.08, 0.16)  # section half-widths (in plane, along z)
    th = np.linspace(np.pi / 2, -np.pi / 2, 15)
    c, s = np.cos(th), np.sin(th)
    sx = np.abs(c) ** (2 / shape_e)
    sy = np.sign(s) * np.abs(s) ** (2 / shape_e)
    y = (y_top + y_bot) / 2 + sy * (y_top - y_bot) / 2
    attach = r_out((y - chamfer) / (h - chamfer)) - w / 2
    x = attach + reach * sx
    path = np.stack([x, y, np.zeros_like(x)], 1)
    hv, hf = tube(path, ta, tb)
    handle_c = outside if rng.uniform() < 0.6 else _distinct(rng, outside, 60)
    parts.append(Part("handle", hv, hf, np.tile(handle_c, (len(hf), 1))))
    params = dict(
        height=h, top_r=rt, belly=belly, wall=w, bottom=wb, stripe=has_stripe, handle_e=shape_e,
        handle_reach=reach, handle_top=y_top, handle_bottom=y_bot, handle_a=ta, handle_b=tb,
    )  # fmt: skip
    return parts, params


FAMILIES = {"bottle": _bottle, "bowl": _bowl, "camera": _camera, "can": _can, "laptop": _laptop, "mug": _mug}
"""category name -> family builder `f(rng) -> (parts, params)` (parts in the family's relative units)."""


# --- assembling and normalising ----------------------------------------------------------------------------


def _assemble(parts: list[Part]):
    """Concatenate parts: vertices (V, 3), faces (F, 3), colours (F, 4), face_part (F,), part names."""
    names: list[str] = []
    for p in parts:
        if p.name not in names:
            names.append(p.name)
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    vertices = np.concatenate([p.vertices for p in parts])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets)])
    colors = np.concatenate([p.colors for p in parts]).astype(np.uint8)
    face_part = np.concatenate([np.full(len(p.faces), names.index(p.name), dtype=np.int64) for p in parts])
    return vertices, faces, colors, face_part, names


def to_nocs_frame(vertices: np.ndarray) -> np.ndarray:
    """Recentre at the tight bounding-box centre and rescale to bounding-box diagonal 1.

    vertices: (V, 3). Raises ValueError when they are not finite or span no box (all in one point).
    """
    v = np.asarray(vertices, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise ValueError("mesh vertices contain NaN or inf; fix or remove those vertices before loading")
    lo, hi = v.min(0), v.max(0)
    diag = float(np.linalg.norm(hi - lo))
    if not diag > 0:
        raise ValueError("mesh vertices all lie at one point (bounding-box diagonal 0); nothing to normalise")
    return (v - (lo + hi) / 2) / diag


def _mesh(vertices, faces, colors, face_part, names, **metadata) -> trimesh.Trimesh:
    """A trimesh.Trimesh that keeps the given face order (process=False) with colours and part labels."""
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, face_colors=colors, process=False, validate=False)
    mesh.metadata["part_names"] = list(names)
    mesh.metadata["face_part"] = np.asarray(face_part, dtype=np.int64)
    mesh.metadata.update(metadata)
    return mesh


def make_object(category: str, seed: int) -> trimesh.Trimesh:
    """One instance of `category`'s family, in the canonical NOCS frame, deterministic in (category, seed).

    Returns a trimesh.Trimesh (built with process=False) with face_colors (F, 4) uint8 and metadata
    part_names / face_part (F,) / category / seed / params; see the module docstring. Its bounding box is
    centred at 0 and has diagonal 1; y is up and the category's front is `canonical_front(category)`.
    """
    get_category(category)  # a clear error listing the known categories
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng([category_id(category), int(seed)])
    parts, params = FAMILIES[category](rng)
    params = {k: bool(v) if isinstance(v, (bool, np.bool_)) else float(v) for k, v in params.items()}
    vertices, faces, colors, face_part, names = _assemble(parts)
    return _mesh(
        to_nocs_frame(vertices), faces, colors, face_part, names, category=category, seed=int(seed), params=params
    )


def measured_mean_size(category: str, n_instances: int = 16) -> np.ndarray:
    """Mean metric bounding-box size (3,) in metres of the first `n_instances` training shapes of `category`,
    each scaled to the middle of the category's diagonal range: what categories.MEAN_SIZES tabulates."""
    diag = float(np.mean(get_category(category).diag_range))
    return np.stack([make_object(category, s).extents for s in range(n_instances)]).mean(0) * diag


def canonical_front(category: str) -> np.ndarray:
    """The unit vector (3,) the category's front points to in the NOCS frame; zeros(3) for y-cone categories.

    mug +x (the handle), laptop +z (the user's side), camera +z (the lens). A y-symmetric category has no
    front: its x axis is arbitrary, so it returns the zero vector (never None, so callers can stack it).
    """
    cat = get_category(category)
    return _axis(cat.front) if cat.front else np.zeros(3)


# --- your own meshes -----------------------------------------------------------------------------------------

_AXES = {"x": 0, "y": 1, "z": 2}


def _axis(name: str) -> np.ndarray:
    """ "x", "-y", "+z", ... -> the unit vector (3,)."""
    s = str(name).strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    s = s.lstrip("+-")
    if s not in _AXES:
        raise ValueError(f"axis must be one of x, y, z, -x, -y, -z (optionally +x, ...), got {name!r}")
    v = np.zeros(3)
    v[_AXES[s]] = sign
    return v


def file_to_canonical_rotation(category: str, up: str = "z", front: str = "y") -> np.ndarray:
    """The rotation (3, 3) that takes a file's axes to the NOCS frame: R up = +y, R front = category front.

    For a y-cone category `front` is ignored (its front is arbitrary): R is the smallest rotation taking
    `up` to +y (identity for "y", a half turn about x for "-y", a quarter turn about up x y otherwise).
    """
    u = _axis(up)
    f_cat = canonical_front(category)
    ey = np.array([0.0, 1.0, 0.0])
    if not f_cat.any():
        _axis(front)  # still reject a malformed axis name
        if u @ ey > 0.5:
            return np.eye(3)
        if u @ ey < -0.5:
            return np.round(rot_x(np.pi))  # rounded: exactly diag(1, -1, -1)
        return np.round(axis_angle_to_matrix(np.cross(u, ey), np.pi / 2))
    f = _axis(front)
    if abs(u @ f) > 0.5:
        raise ValueError(f"up={up!r} and front={front!r} must be perpendicular axes (e.g. up='z', front='y')")
    src = np.stack([u, f, np.cross(u, f)], 1)  # columns: the file's up, front, third axis
    dst = np.stack([ey, f_cat, np.cross(ey, f_cat)], 1)  # where they must go
    return dst @ src.T


def _geometry_face_colors(g: trimesh.Trimesh) -> np.ndarray:
    """(F, 4) uint8 face colours of one loaded geometry, or DEFAULT_COLOR where the file gives none.

    Face colours are kept; vertex colours (and textures, sampled at each vertex's uv by trimesh) become
    face colours by averaging the face's three vertex colours. A texture whose image is missing falls back
    to the material's own colour when the file states one (OBJ `Kd`, glTF baseColorFactor), else the default.
    """
    F = len(g.faces)
    vis = g.visual
    if isinstance(vis, trimesh.visual.ColorVisuals):
        if vis.kind == "face":
            return np.asarray(vis.face_colors, dtype=np.uint8).copy()
        if vis.kind == "vertex":
            vc = np.asarray(vis.vertex_colors, dtype=np.float64)
            return np.round(vc[g.faces].mean(1)).astype(np.uint8)
        return np.tile(DEFAULT_COLOR, (F, 1))
    if isinstance(vis, trimesh.visual.TextureVisuals):
        mat = vis.material
        image = getattr(mat, "image", None)
        if image is None:
            image = getattr(mat, "baseColorTexture", None)
        uv = vis.uv
        if image is not None and uv is not None and len(uv) == len(g.vertices):
            vc = np.asarray(vis.to_color().vertex_colors, dtype=np.float64)
            return np.round(vc[g.faces].mean(1)).astype(np.uint8)
        stated = None
        if isinstance(mat, trimesh.visual.material.PBRMaterial) and mat.baseColorFactor is not None:
            stated = mat.baseColorFactor
        elif isinstance(mat, trimesh.visual.material.SimpleMaterial) and "kd" in getattr(mat, "kwargs", {}):
            stated = mat.main_color
        if stated is not None:
            return np.tile(np.asarray(stated, dtype=np.uint8), (F, 1))
    return np.tile(DEFAULT_COLOR, (F, 1))


MESH_EXTENSIONS = {".obj", ".ply", ".stl", ".glb", ".gltf", ".off"}
"""The mesh files a `--meshes` folder is read for (trimesh's formats)."""


def mesh_files(folder, option: str = "--meshes") -> list:
    """The mesh files (MESH_EXTENSIONS) of `folder`, sorted; errors.MissingFile naming `option` if none."""
    from pathlib import Path

    from .errors import MissingFile

    if not Path(folder).is_dir():
        raise MissingFile(f"{option}: no folder {folder}")
    paths = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in MESH_EXTENSIONS)
    if not paths:
        raise MissingFile(f"{option}: no mesh files ({', '.join(sorted(MESH_EXTENSIONS))}) in {folder}")
    return paths


def load_mesh(path, category: str, up: str = "z", front: str = "y") -> trimesh.Trimesh:
    """Load your own mesh file into the canonical NOCS frame of `category`.

    path: any mesh trimesh reads (obj, stl, ply, glb, off, ...); a scene's mesh geometries are merged with
      their scene transforms (points and curves are ignored).
    up, front: the file's axes ("x", "y", "z", "-x", "-y", "-z") that point up and toward the category's
      front (mug: where the handle points; laptop: the user's side; camera: where the lens points). They
      must be perpendicular. For a y-cone category (bottle, bowl, can) `front` is ignored.
    Returns a trimesh.Trimesh with the file's faces in their order (process=False), recentred at the
    bounding-box centre and scaled to diagonal 1, face_colors (F, 4) uint8 (see `_geometry_face_colors`:
    vertex colours and textures are averaged per face; no colour -> DEFAULT_COLOR, light grey; a missing
    texture file is not an error), metadata part_names ["body"], face_part zeros, category, source path.
    Raises FileNotFoundError for a missing path and ValueError for an unreadable file, a file without
    faces, non-finite vertices, an unknown category or bad axes.
    """
    get_category(category)
    R = file_to_canonical_rotation(category, up, front)
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"mesh file not found: {path!r}")
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as e:  # trimesh raises many exception types for unreadable files
        raise ValueError(
            f"could not read a mesh from {path!r} ({type(e).__name__}: {e}); trimesh reads obj, stl, ply, glb, off, ..."
        ) from e
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
    else:
        geoms = [loaded] if isinstance(loaded, trimesh.Trimesh) else []
    geoms = [g for g in geoms if len(g.faces)]
    if not geoms:
        raise ValueError(f"{path!r} holds no triangle faces (an empty file, points or curves only); give it a mesh")
    offsets = np.cumsum([0] + [len(g.vertices) for g in geoms])
    vertices = np.concatenate([np.asarray(g.vertices, dtype=np.float64) for g in geoms])
    faces = np.concatenate([np.asarray(g.faces, dtype=np.int64) + o for g, o in zip(geoms, offsets)])
    colors = np.concatenate([_geometry_face_colors(g) for g in geoms])
    if not np.all(np.isfinite(vertices)):
        raise ValueError(f"{path!r} has NaN or inf vertex coordinates; repair the mesh before loading it")
    vertices = to_nocs_frame(vertices @ R.T)
    return _mesh(vertices, faces, colors, np.zeros(len(faces), np.int64), ["body"], category=category, source=path)


# --- benchmark ---------------------------------------------------------------------------------------------


def bench_main(argv: list[str] | None = None) -> int:
    """`python -m legau_min bench-shapes [--n N]`: median make_object time and face counts per category."""
    from .errors import ArgumentParser

    ap = ArgumentParser(prog="python -m legau_min bench-shapes", description=bench_main.__doc__)
    ap.add_argument("--n", type=int, default=50, help="instances (seeds 0..n-1) per category")
    args = ap.parse_args(argv)
    print(f"make_object, {args.n} seeds per category (single-threaded numpy + trimesh)")
    print(f"{'category':<8} {'median ms':>9} {'max ms':>7} {'faces min..max':>15} {'parts':>9}")
    for name in CATEGORY_NAMES:
        times, nf, npart = [], [], []
        for s in range(args.n):
            t0 = time.perf_counter()
            m = make_object(name, s)
            times.append(time.perf_counter() - t0)
            nf.append(len(m.faces))
            npart.append(len(m.metadata["part_names"]))
        print(
            f"{name:<8} {1e3 * np.median(times):9.2f} {1e3 * max(times):7.2f} {min(nf):>7}..{max(nf):<7}"
            f" {min(npart):>4}..{max(npart):<4}"
        )
    sys.stdout.flush()
    return 0
