"""Tests for legau_min.shapes: the procedural families and load_mesh.

Every check uses a computation independent of the code under test: bounding boxes and signed volumes
from the raw arrays, edge pairing for closure, closed-form volumes (regular n-gon sections), exact
point-to-surface distances from trimesh's proximity queries, trimesh ray casting, and hand-written
axis permutations and files for load_mesh.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from legau_min.categories import CATEGORY_NAMES, get_category
from legau_min.geometry import rot_x, rot_y
from legau_min.shapes import (
    DEFAULT_COLOR,
    canonical_front,
    grid_box,
    lathe,
    load_mesh,
    make_object,
    tube,
)

torch.set_num_threads(1)

SEEDS = range(6)
Y_CONE = [n for n in CATEGORY_NAMES if get_category(n).sym == "y-cone"]


def signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    """Divergence theorem: sum over faces of det(a, b, c) / 6; > 0 when the faces wind outward."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


def is_closed_and_consistent(f: np.ndarray) -> bool:
    """Every directed edge appears exactly once and its reverse exists (a closed, consistently wound surface)."""
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    edges = set(map(tuple, e.tolist()))
    return len(edges) == len(e) and all((b, a) in edges for a, b in edges)


def part_faces(mesh: trimesh.Trimesh, name: str) -> np.ndarray:
    return mesh.faces[mesh.metadata["face_part"] == mesh.metadata["part_names"].index(name)]


def part_vertices(mesh: trimesh.Trimesh, name: str) -> np.ndarray:
    return mesh.vertices[np.unique(part_faces(mesh, name))]


def surface_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Exact unsigned distance from each point to the mesh surface (trimesh's closest-point query)."""
    return np.abs(trimesh.proximity.ProximityQuery(mesh).signed_distance(points))


# --- the building blocks against closed forms ---------------------------------------------------------------


def test_lathe_volume_matches_closed_form_and_is_closed():
    # the solid of revolution of a polygonal profile with n segments has regular n-gon sections whose
    # circumradius is linear along each profile edge: V = (n/2) sin(2 pi/n) * sum (y1-y0)(r0^2 + r0 r1 + r1^2)/3
    prof = np.array([(0, 0.1), (0.8, 0.0), (1.0, 0.3), (0.9, 1.2), (0.95, 1.3), (0.6, 1.3), (0.5, 0.4), (0, 0.4)])
    for n in (7, 16, 32):
        v, f, seg, ang = lathe(prof, n)
        r0, r1, y0, y1 = prof[:-1, 0], prof[1:, 0], prof[:-1, 1], prof[1:, 1]
        expected = n / 2 * np.sin(2 * np.pi / n) * np.sum((y1 - y0) * (r0**2 + r0 * r1 + r1**2) / 3)
        assert signed_volume(v, f) == pytest.approx(expected, rel=1e-12)
        assert expected > 0 and is_closed_and_consistent(f)
        assert len(f) == 2 * n * (len(prof) - 2) and seg.max() == len(prof) - 2 and ang.max() == n - 1
        # the faces of profile edge s lie between the heights of its two end points
        cy = v[f].mean(1)[:, 1]
        assert np.all(cy >= np.minimum(y0, y1)[seg] - 1e-12) and np.all(cy <= np.maximum(y0, y1)[seg] + 1e-12)


def test_lathe_rejects_profiles_off_the_axis():
    with pytest.raises(ValueError, match="axis"):
        lathe([(0.5, 0), (1, 0), (0, 1)])
    with pytest.raises(ValueError, match=r"\(P >= 3, 2\)"):
        lathe([(0, 0), (0, 1)])


def test_grid_box_is_a_closed_box_of_the_right_volume():
    ext = np.array([0.7, 0.2, 0.5])
    v, f, side, cell = grid_box(ext, (5, 2, 3))
    assert signed_volume(v, f) == pytest.approx(np.prod(ext), rel=1e-12)
    assert is_closed_and_consistent(f)
    # each side's faces have the normal of that side: side 2 axis + hi -> +-e_axis
    n = trimesh.Trimesh(v, f, process=False).face_normals
    expected = np.zeros((len(f), 3))
    expected[np.arange(len(f)), side // 2] = np.where(side % 2 == 1, 1.0, -1.0)
    np.testing.assert_allclose(n, expected, atol=1e-12)
    assert len(f) == 2 * 2 * (2 * 3 + 3 * 5 + 5 * 2)  # two triangles per cell, two sides per axis pair


def test_tube_is_an_elliptic_prism_for_a_straight_path():
    # a straight sweep of a regular n-gon scaled to semi-axes (a, b): area (n/2) sin(2 pi/n) a b times length
    n, a, b, length = 12, 0.1, 0.25, 2.0
    path = np.stack([np.linspace(0, length, 5), np.zeros(5), np.zeros(5)], 1)
    v, f = tube(path, a, b, n_seg=n)
    assert signed_volume(v, f) == pytest.approx(n / 2 * np.sin(2 * np.pi / n) * a * b * length, rel=1e-12)
    assert is_closed_and_consistent(f)
    # a curved path is still closed and outward
    t = np.linspace(np.pi / 2, -np.pi / 2, 9)
    v, f = tube(np.stack([np.cos(t), np.sin(t), 0 * t], 1), a, b)
    assert is_closed_and_consistent(f) and signed_volume(v, f) > 0


# --- every object: frame, determinism, size, parts ----------------------------------------------------------


@pytest.mark.parametrize("name", CATEGORY_NAMES)
def test_objects_are_in_the_nocs_frame_with_valid_parts(name):
    for seed in SEEDS:
        m = make_object(name, seed)
        v = np.asarray(m.vertices)
        lo, hi = v.min(0), v.max(0)
        assert np.abs((lo + hi) / 2).max() < 1e-9, "bounding box must be centred at 0"
        assert abs(np.linalg.norm(hi - lo) - 1) < 1e-9, "bounding-box diagonal must be 1"
        assert 300 <= len(m.faces) <= 2000
        fc = np.asarray(m.visual.face_colors)
        assert fc.dtype == np.uint8 and fc.shape == (len(m.faces), 4)
        names, fp = m.metadata["part_names"], m.metadata["face_part"]
        assert all(isinstance(s, str) for s in names) and len(set(names)) == len(names)
        assert fp.shape == (len(m.faces),) and set(fp.tolist()) == set(range(len(names)))
        for pn in names:  # each part: closed, consistently wound, outward (positive volume)
            f = part_faces(m, pn)
            assert is_closed_and_consistent(f), f"{name} {seed}: part {pn} is not closed"
            assert signed_volume(v, f) > 0, f"{name} {seed}: part {pn} winds inward"
            sub = trimesh.Trimesh(v, f, process=False)
            assert sub.is_watertight and sub.is_winding_consistent


@pytest.mark.parametrize("name", CATEGORY_NAMES)
def test_same_seed_same_bytes_other_seed_other_object(name):
    a, b, c = make_object(name, 7), make_object(name, 7), make_object(name, 8)
    for x, y in [(a.vertices, b.vertices), (a.faces, b.faces), (a.visual.face_colors, b.visual.face_colors)]:
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
    assert a.metadata["face_part"].tobytes() == b.metadata["face_part"].tobytes()
    assert a.export(file_type="ply") == b.export(file_type="ply")
    assert a.vertices.shape != c.vertices.shape or not np.allclose(a.vertices, c.vertices)
    # a different instance palette
    assert {tuple(x) for x in a.visual.face_colors} != {tuple(x) for x in c.visual.face_colors}


@pytest.mark.parametrize("name", CATEGORY_NAMES)
def test_instances_vary_but_stay_in_family(name):
    meshes = [make_object(name, s) for s in range(12)]
    ext = np.stack([m.extents for m in meshes])
    # proportions vary: the spread of an extents ratio across seeds is a visible fraction of its mean
    ratio = ext[:, 1] / ext[:, [0, 2]].max(1)  # height over the larger horizontal side
    assert ratio.std() / ratio.mean() > 0.05, f"{name}: proportions barely vary {ratio}"
    # and the shapes differ beyond tessellation: most of instance 1's surface lies more than 1% of the
    # diagonal away from instance 0's (a lathe's own tessellation error is below 0.0015, see the y-cone test)
    pts, _ = trimesh.sample.sample_surface(meshes[1], 800, seed=0)
    assert np.percentile(surface_distance(meshes[0], pts), 90) > 0.01
    # in family: the height-over-width range a real object of the category has (generous bounds)
    family = {
        "bottle": (1.1, 4.0),  # taller than wide
        "bowl": (0.15, 0.8),  # wider than tall
        "camera": (0.3, 1.2),
        "can": (0.6, 2.5),
        "laptop": (0.2, 1.3),
        "mug": (0.5, 1.8),
    }[name]
    assert family[0] < ratio.min() and ratio.max() < family[1], f"{name}: {ratio.min():.3f}..{ratio.max():.3f}"


def test_parts_vary_with_the_seed():
    # bottle caps, bowl foot rings, camera humps/grips/dials, laptop hinges come and go; face counts change
    for name in ["bottle", "bowl", "camera", "laptop"]:
        meshes = [make_object(name, s) for s in range(16)]
        part_sets = {tuple(m.metadata["part_names"]) for m in meshes}
        n_faces = {len(m.faces) for m in meshes}
        assert len(part_sets) > 1 or len(n_faces) > 1, name
    # a can's tab and a mug's handle change shape with the seed
    for name, part in [("can", "tab"), ("mug", "handle")]:
        sizes = np.stack([np.ptp(part_vertices(make_object(name, s), part), 0) for s in range(8)])
        assert (sizes.std(0) / sizes.mean(0)).max() > 0.1, name


def test_colours_carry_information():
    for name in CATEGORY_NAMES:
        for seed in range(4):
            m = make_object(name, seed)
            assert len({tuple(c) for c in m.visual.face_colors}) >= 3, f"{name} {seed}: too few colours"
    # bowls and mugs: the colour seen from straight above (the inside floor) is not the colour seen from
    # straight below (the outside), found by casting rays
    for name in ["bowl", "mug"]:
        for seed in range(4):
            m = make_object(name, seed)
            origins = np.array([[0.0, 2.0, 0.0], [0.0, -2.0, 0.0]])
            if name == "mug":  # the body's axis: the centre of the body part's x range (the handle is at +x)
                bv = part_vertices(m, "body")
                origins[:, 0] = (bv[:, 0].min() + bv[:, 0].max()) / 2
            _, ray, tri = m.ray.intersects_location(origins, np.array([[0, -1.0, 0], [0, 1.0, 0]]), multiple_hits=False)
            cols = {int(r): tuple(m.visual.face_colors[t]) for r, t in zip(ray, tri)}
            assert len(cols) == 2 and cols[0] != cols[1], f"{name} {seed}: inside and outside look the same"


# --- the canonical orientation of each category --------------------------------------------------------------


def test_canonical_front():
    np.testing.assert_array_equal(canonical_front("mug"), [1, 0, 0])
    np.testing.assert_array_equal(canonical_front("laptop"), [0, 0, 1])
    np.testing.assert_array_equal(canonical_front("camera"), [0, 0, 1])
    for name in Y_CONE:
        np.testing.assert_array_equal(canonical_front(name), [0, 0, 0])
    with pytest.raises(ValueError, match="known categories: bottle, bowl"):
        canonical_front("sofa")


def test_y_up_and_fronts():
    for seed in SEEDS:
        # bottle: the top is the narrow neck (+cap), the bottom is the full body
        v = make_object("bottle", seed).vertices
        r = np.linalg.norm(v[:, [0, 2]], axis=1)
        h = v[:, 1]
        top, bottom = h > h.max() - 0.1 * np.ptp(h), h < h.min() + 0.1 * np.ptp(h)
        assert r[top].max() < 0.6 * r.max() and r[bottom].max() > 0.9 * r.max()
        # bowl and mug open upward: a ray down the axis from above goes in to the inner floor, near the bottom
        for name in ["bowl", "mug"]:
            m = make_object(name, seed)
            x0 = 0.0
            if name == "mug":
                bv = part_vertices(m, "body")
                x0 = (bv[:, 0].min() + bv[:, 0].max()) / 2
            loc, _, _ = m.ray.intersects_location([[x0, 2.0, 0.0]], [[0.0, -1.0, 0.0]], multiple_hits=False)
            assert loc[0, 1] < m.vertices[:, 1].min() + 0.3 * m.extents[1], f"{name} {seed} is not open on top"
        # mug: the handle is the +x extreme and lies in the z = 0 plane
        m = make_object("mug", seed)
        hv = part_vertices(m, "handle")
        assert hv[:, 0].max() == pytest.approx(m.vertices[:, 0].max()) and hv[:, 0].mean() > 0.1
        assert abs(hv[:, 2].mean()) < 1e-9
        # laptop: base at the bottom, the screen's top edge behind the hinge (-z), keyboard on the base top
        m = make_object("laptop", seed)
        base, lid = part_vertices(m, "base"), part_vertices(m, "lid")
        assert base[:, 1].min() == pytest.approx(m.vertices[:, 1].min()) and base[:, 1].max() < lid[:, 1].max()
        assert lid[lid[:, 1].argmax(), 2] < base[:, 2].min() + 0.05
        bf = m.metadata["face_part"] == m.metadata["part_names"].index("base")
        n = m.face_normals
        up_cols = {tuple(c) for c in m.visual.face_colors[bf & (n[:, 1] > 0.99)]}
        down_cols = {tuple(c) for c in m.visual.face_colors[bf & (n[:, 1] < -0.99)]}
        assert len(up_cols) >= 3 and len(down_cols) == 1  # keys and touchpad on top, plain bottom
        # the screen (lid faces that look toward +z) shows more colours than the lid's back
        lf = m.metadata["face_part"] == m.metadata["part_names"].index("lid")
        screen = {tuple(c) for c in m.visual.face_colors[lf & (n[:, 2] > 0.3)]}
        back = {tuple(c) for c in m.visual.face_colors[lf & (n[:, 2] < -0.3)]}
        assert len(screen) > len(back)
        # camera: the lens is the +z extreme, the shutter button sits on top at +x, the body is wider than tall
        m = make_object("camera", seed)
        body, lens, button = (part_vertices(m, p) for p in ("body", "lens", "button"))
        assert lens[:, 2].max() == pytest.approx(m.vertices[:, 2].max()) and lens[:, 2].mean() > body[:, 2].max()
        assert button[:, 1].min() > body[:, 1].max() - 0.03 and button[:, 0].mean() > 0
        assert np.ptp(body[:, 0]) > np.ptp(body[:, 1])
        # can: the tab lies on the top
        m = make_object("can", seed)
        assert part_vertices(m, "tab")[:, 1].min() > m.vertices[:, 1].max() - 0.1


@pytest.mark.parametrize("name", Y_CONE)
def test_y_cone_objects_differ_upside_down_but_not_about_y(name):
    for seed in range(3):
        m = make_object(name, seed)
        pts, _ = trimesh.sample.sample_surface(m, 1500, seed=seed)
        # the same surface points, turned about y by an angle that is no multiple of the lathe step: only
        # tessellation (and a can's tab) keeps them off the surface
        d_about_y = surface_distance(m, pts @ rot_y(0.7).T)
        d_flip = surface_distance(m, pts @ rot_x(np.pi).T)  # upside down
        assert d_about_y.mean() < 0.002 and d_about_y.max() < 0.01
        assert d_flip.mean() > 4 * d_about_y.mean() and d_flip.max() > 0.015, (
            f"{name} {seed}: upside down only {d_flip.mean():.4f} (about y {d_about_y.mean():.4f})"
        )


def test_make_object_bad_input():
    with pytest.raises(ValueError, match="unknown category 'sofa'; known categories: bottle, bowl, camera"):
        make_object("sofa", 0)
    for seed in (-1, 1.5, "3", True):
        with pytest.raises(ValueError, match="non-negative integer"):
            make_object("mug", seed)


# --- load_mesh ------------------------------------------------------------------------------------------------

# canonical -> file axes, written out by hand. mug, up="z", front="y": canonical y (up) -> file z, canonical
# x (the handle, the mug's front) -> file y, so canonical z = x cross y -> file y cross z = file x.
MUG_Z_UP_Y_FRONT = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
# laptop, up="-x", front="y": canonical y -> -x, canonical z (front) -> y, canonical x = y cross z -> (-x) cross y = -z
LAPTOP_MX_UP_Y_FRONT = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])


def _export(mesh, R_file, path, scale=0.2, offset=(0.3, -0.2, 0.1)):
    """Write `mesh` to `path` in file axes v_file = scale R_file v + offset (so load_mesh must undo all three)."""
    v = scale * mesh.vertices @ R_file.T + np.asarray(offset)
    trimesh.Trimesh(v, mesh.faces, face_colors=mesh.visual.face_colors, process=False).export(path)


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "glb"])
def test_load_mesh_recovers_a_known_rotation(tmp_path, ext):
    m = make_object("mug", 3)
    path = tmp_path / f"mug.{ext}"
    _export(m, MUG_Z_UP_Y_FRONT, path)
    loaded = load_mesh(path, "mug", up="z", front="y")
    assert loaded.faces.shape == m.faces.shape
    # triangle by triangle (the file keeps the face order); stl, ply and glb store float32 coordinates
    np.testing.assert_allclose(loaded.vertices[loaded.faces], m.vertices[m.faces], atol=2e-6)
    assert loaded.metadata["part_names"] == ["body"] and not loaded.metadata["face_part"].any()
    if ext == "ply":  # ply stores face colours: they come back exactly
        np.testing.assert_array_equal(loaded.visual.face_colors, m.visual.face_colors)
    if ext == "stl":  # stl has no colour: the default material
        assert (loaded.visual.face_colors == DEFAULT_COLOR).all()


def test_load_mesh_other_axes_and_y_cone(tmp_path):
    m = make_object("laptop", 5)
    _export(m, LAPTOP_MX_UP_Y_FRONT, tmp_path / "laptop.ply", scale=3.0)
    loaded = load_mesh(tmp_path / "laptop.ply", "laptop", up="-x", front="+y")
    np.testing.assert_allclose(loaded.vertices, m.vertices, atol=2e-6)
    # a bottle lying along file x: front is ignored for y-cone, the result is the bottle up to a turn about y
    b = make_object("bottle", 2)
    R_file = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # canonical y -> file x
    _export(b, R_file, tmp_path / "bottle.ply")
    loaded = load_mesh(tmp_path / "bottle.ply", "bottle", up="x", front="x")  # front ignored, not checked
    np.testing.assert_allclose(loaded.vertices[:, 1], b.vertices[:, 1], atol=2e-6)
    errs = [np.abs(loaded.vertices - b.vertices @ rot_y(k * np.pi / 2).T).max() for k in range(4)]
    assert min(errs) < 2e-6


def test_load_mesh_merges_a_scene(tmp_path):
    scene = trimesh.Scene()
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    scene.add_geometry(box, transform=trimesh.transformations.translation_matrix([2.0, 0.0, 0.0]))
    scene.add_geometry(box.copy(), transform=trimesh.transformations.translation_matrix([0.0, 0.0, -1.0]))
    scene.export(tmp_path / "two.glb")
    loaded = load_mesh(tmp_path / "two.glb", "bottle", up="y")
    assert len(loaded.faces) == 24
    # union box by hand: x in [-0.5, 2.5], y in [-0.5, 0.5], z in [-1.5, 0.5] -> extents (3, 1, 2) / sqrt(14)
    np.testing.assert_allclose(loaded.extents, np.array([3.0, 1.0, 2.0]) / np.sqrt(14), atol=1e-6)


def test_load_mesh_colours(tmp_path):
    rng = np.random.default_rng(0)
    box = trimesh.creation.box()
    vc = rng.integers(0, 256, (len(box.vertices), 4)).astype(np.uint8)
    vc[:, 3] = 255
    trimesh.Trimesh(box.vertices, box.faces, vertex_colors=vc, process=False).export(tmp_path / "vc.ply")
    loaded = load_mesh(tmp_path / "vc.ply", "can", up="y")
    expected = np.round(vc[box.faces].astype(float).mean(1)).astype(np.uint8)  # the mean of each face's corners
    np.testing.assert_array_equal(loaded.visual.face_colors, expected)

    # a textured obj: left half of the texture red, right half blue
    from PIL import Image

    img = np.zeros((8, 8, 3), np.uint8)
    img[:, :4] = (255, 0, 0)
    img[:, 4:] = (0, 0, 255)
    Image.fromarray(img).save(tmp_path / "tex.png")
    obj = "mtllib t.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n"
    obj += "vt 0.1 0.5\nvt 0.2 0.5\nvt 0.3 0.5\nvt 0.9 0.5\nusemtl m\n"
    obj += "f 1/1 3/3 2/2\nf 1/1 2/2 4/4\nf 1/1 4/4 3/3\nf 2/2 3/3 4/4\n"
    (tmp_path / "t.obj").write_text(obj)
    (tmp_path / "t.mtl").write_text("newmtl m\nmap_Kd tex.png\n")
    loaded = load_mesh(tmp_path / "t.obj", "mug", up="y", front="x")
    # face 0 has its three uvs on the red half; the others have two red corners and one blue (u = 0.9)
    expected = [(255, 0, 0)] + [(170, 0, 85)] * 3  # round(2/3 255), 0, round(1/3 255)
    np.testing.assert_array_equal(loaded.visual.face_colors[:, :3], expected)

    # the same obj with its texture file missing: loads, with the default material
    (tmp_path / "tex.png").unlink()
    loaded = load_mesh(tmp_path / "t.obj", "mug", up="y", front="x")
    assert (loaded.visual.face_colors == DEFAULT_COLOR).all()
    # ... unless the material states its own colour (Kd)
    (tmp_path / "t.mtl").write_text("newmtl m\nKd 0.0 1.0 0.0\nmap_Kd tex.png\n")
    loaded = load_mesh(tmp_path / "t.obj", "mug", up="y", front="x")
    assert (loaded.visual.face_colors[:, :3] == (0, 255, 0)).all()


def test_load_mesh_bad_input(tmp_path):
    good = tmp_path / "good.ply"
    make_object("mug", 0).export(good)
    with pytest.raises(ValueError, match="known categories: bottle"):
        load_mesh(good, "sofa")
    with pytest.raises(FileNotFoundError, match="nope.obj"):
        load_mesh(tmp_path / "nope.obj", "mug")
    (tmp_path / "bad.glb").write_bytes(b"definitely not a glb file")
    with pytest.raises(ValueError, match="bad.glb"):
        load_mesh(tmp_path / "bad.glb", "mug")
    (tmp_path / "bad.xyz1").write_bytes(b"?")
    with pytest.raises(ValueError, match="bad.xyz1"):
        load_mesh(tmp_path / "bad.xyz1", "mug")
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(ValueError, match="points.obj.*no triangle faces"):
        load_mesh(tmp_path / "points.obj", "mug")
    (tmp_path / "empty.obj").write_text("")
    with pytest.raises(ValueError, match="empty.obj.*no triangle faces"):
        load_mesh(tmp_path / "empty.obj", "mug")
    (tmp_path / "nan.obj").write_text("v 0 0 nan\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\n")
    with pytest.raises(ValueError, match="nan.obj.*NaN or inf"):
        load_mesh(tmp_path / "nan.obj", "mug")
    with pytest.raises(ValueError, match="axis must be one of"):
        load_mesh(good, "mug", up="w")
    with pytest.raises(ValueError, match="must be perpendicular"):
        load_mesh(good, "mug", up="z", front="-z")


@pytest.mark.parametrize("name", CATEGORY_NAMES)
def test_mean_size_table_matches_the_shapes(name):
    # categories.MEAN_SIZES is a table (building a model builds no meshes); here the 16 training shapes are
    # built and measured from their raw vertices, independently of trimesh's extents and of measured_mean_size.
    from legau_min.categories import MEAN_SIZES, mean_size, mean_sizes
    from legau_min.shapes import measured_mean_size

    lo, hi = get_category(name).diag_range
    ext = [np.ptp(np.asarray(make_object(name, s).vertices), axis=0) for s in range(16)]
    expect = np.mean(ext, 0) * (lo + hi) / 2
    np.testing.assert_allclose(MEAN_SIZES[name], expect, rtol=1e-9)
    np.testing.assert_allclose(measured_mean_size(name), expect, rtol=1e-12)
    np.testing.assert_array_equal(mean_size(name), np.array(MEAN_SIZES[name]))
    assert mean_sizes().shape == (len(CATEGORY_NAMES), 3)
