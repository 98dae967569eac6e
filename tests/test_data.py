"""Samples, supervision views and the on-disk dataset, checked against the geometry they must satisfy."""

import hashlib

import numpy as np
import pytest
import torch

from legau_min import data
from legau_min.categories import CATEGORY_NAMES, HELD_OUT_SEED_OFFSET
from legau_min.geometry import project, rot_y
from legau_min.render import render_mesh
from legau_min.shapes import make_object

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def batch():
    return data.generate_batch(n=12, seed=0)


@pytest.fixture(scope="module")
def clean_batch():
    return data.generate_batch(n=6, seed=1, cfg=data.DataConfig(occlusion=0, depth_noise=0))


def _nocs_to_camera(b, i):
    return (b.scale[i] * (b.nocs[i] - 0.5)) @ b.R[i].T + b.t[i]


def test_batch_fields_shapes_and_dtypes(batch):
    B, N, V = 12, 1024, 8
    expect = {
        "rgb": (B, 3, 64, 64), "depth": (B, 1, 64, 64), "mask": (B, 1, 64, 64), "K": (B, 3, 3),
        "points": (B, N, 3), "uv": (B, N, 2), "nocs": (B, N, 3), "R": (B, 3, 3), "t": (B, 3), "size": (B, 3),
        "category_id": (B,), "text_emb": (B, 4, 384), "handle_visible": (B,), "sup_rgb": (B, V, 3, 32, 32),
        "sup_depth": (B, V, 1, 32, 32), "sup_mask": (B, V, 1, 32, 32), "sup_viewmat": (B, V, 4, 4),
        "sup_K": (B, V, 3, 3),
    }  # fmt: skip
    for k, shape in expect.items():
        assert tuple(getattr(batch, k).shape) == shape, k
    assert batch.mask.dtype == torch.bool and batch.category_id.dtype == torch.int64
    assert len(batch.sym) == B and set(batch.sym) <= {"none", "y-cone"}
    assert batch.rgb.min() >= 0 and batch.rgb.max() <= 1 and batch.nocs.min() >= 0 and batch.nocs.max() <= 1


def test_points_nocs_and_pose_agree_exactly_without_noise(clean_batch):
    """points = R (scale (nocs - 0.5)) + t, up to the storage steps (0.1 mm depth, 1/65535 NOCS)."""
    b = clean_batch
    for i in range(len(b)):
        err = (_nocs_to_camera(b, i) - b.points[i]).norm(dim=-1)
        assert err.max() < 2e-4, (i, err.max())
        uv, _ = project(b.points[i].double(), b.K[i].double())
        assert torch.allclose(uv.float(), b.uv[i], atol=1e-3)
        assert torch.allclose(b.size[i], (b.R[i].new_tensor(make_object(CATEGORY_NAMES[b.category_id[i]], i // 6).extents) * b.scale[i]), atol=1e-6)  # fmt: skip


def test_depth_noise_level(batch):
    """Default noise: the point-to-surface residual along z has the configured 1.5 mm std."""
    res = torch.cat([(_nocs_to_camera(batch, i) - batch.points[i])[:, 2] for i in range(len(batch))])
    assert 0.0013 < res.std().item() < 0.0017 and abs(res.mean().item()) < 2e-4


def test_points_come_from_the_visible_mask(batch):
    for i in range(len(batch)):
        cols, rows = (batch.uv[i] - 0.5).long().T
        assert batch.mask[i, 0, rows, cols].all()
        assert torch.allclose(batch.uv[i] % 1, torch.full_like(batch.uv[i], 0.5))  # pixel centres


def test_occlusion_fraction_and_rate():
    cfg = data.DataConfig()
    mesh = make_object("bowl", 3)
    recs = [data.make_sample(mesh, "bowl", np.random.default_rng([9, k]), cfg) for k in range(200)]
    occ = np.array([r["occluded"] for r in recs])
    hit = occ > 0
    assert 0.2 < hit.mean() < 0.4  # 30 % of samples by default
    assert np.all((occ[hit] > 0.09) & (occ[hit] < 0.41))  # each hides 10-40 % of the object
    none = [
        data.make_sample(mesh, "bowl", np.random.default_rng([9, k]), data.DataConfig(occlusion=0)) for k in range(20)
    ]
    assert all(r["occluded"] == 0 for r in none)


def test_mug_handle_visibility_follows_the_view():
    """Handle toward the camera: visible; handle straight away from it behind the body: hidden."""
    mesh = make_object("mug", 0)
    K = np.array([[120.0, 0, 32], [0, 120, 32], [0, 0, 1]])
    upright = np.diag([1.0, -1.0, -1.0])  # object y up in the image, object z toward the camera
    handle_faces = np.asarray(mesh.metadata["face_part"]) == mesh.metadata["part_names"].index("handle")
    seen = {}
    for name, yaw in [("toward", -np.pi / 2), ("away", np.pi / 2)]:
        R = upright @ rot_y(yaw)
        assert np.isclose((R @ [1.0, 0, 0])[2], -1 if name == "toward" else 1)  # +x toward / away from camera
        r = render_mesh(mesh, R, np.array([0, 0, 0.8]), K, 64, 64, scale=0.15)
        seen[name] = handle_faces[r["face"][r["mask"]]].sum()
    assert seen["toward"] >= 8 and seen["away"] == 0


def test_handle_visible_flag_and_symmetry_label():
    b = data.generate_batch(["mug"], n=24, seed=5)
    hv = b.handle_visible.numpy()
    assert 0 < hv.mean() < 1  # both cases occur under the default distribution
    assert [s == "y-cone" for s in b.sym] == list(~hv)


def test_supervision_views_are_canonical():
    """Back-projected supervision depth lands in the canonical cube, and the cameras look at the origin."""
    b = data.generate_batch(["laptop"], n=1, seed=0)
    for v in range(b.sup_rgb.shape[1]):
        M, K = b.sup_viewmat[0, v].double(), b.sup_K[0, v].double()
        m = b.sup_mask[0, v, 0]
        assert m.sum() > 50
        rows, cols = torch.nonzero(m, as_tuple=True)
        z = b.sup_depth[0, v, 0][m].double()
        x = ((cols + 0.5 - K[0, 2]) / K[0, 0]) * z
        y = ((rows + 0.5 - K[1, 2]) / K[1, 1]) * z
        X = (torch.stack([x, y, z], 1) - M[:3, 3]) @ M[:3, :3]
        assert X.abs().max() < 0.5 + 2e-3
        assert torch.allclose(torch.linalg.norm(M[:3, :3].T @ -M[:3, 3]), torch.tensor(2.0, dtype=torch.float64))


def _digest(folder):
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(folder).as_posix().encode() + p.read_bytes())
    return h.hexdigest()


def test_dataset_round_trip_same_seed_same_bytes(tmp_path):
    kw = dict(categories=["can", "mug"], instances_per_category=2, samples_per_instance=3, progress=False)
    s1 = data.make_dataset(tmp_path / "a", seed=4, **kw)
    data.make_dataset(tmp_path / "b", seed=4, **kw)
    data.make_dataset(tmp_path / "c", seed=5, **kw)
    assert s1["train"] == 12 and s1["val"] == 6
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b") != _digest(tmp_path / "c")
    ds = data.LegauDataset(tmp_path / "a", "train")
    val = data.LegauDataset(tmp_path / "a", "val")
    assert len(ds) == 12 and len(val) == 6
    b = ds.batch([0, 4, 11])
    assert b.points.shape == (3, 1024, 3) and b.sup_rgb.shape == (3, 8, 3, 32, 32)
    assert [CATEGORY_NAMES[c] for c in b.category_id] == ["can", "can", "mug"]
    # held-out instance seeds never overlap the training ones
    assert set(ds.instances["seed"]) == {0, 1} and set(val.instances["seed"]) == {HELD_OUT_SEED_OFFSET}
    # the DataLoader path gives the same batch
    loader = torch.utils.data.DataLoader(ds, batch_size=3, collate_fn=data.collate)
    first = next(iter(loader))
    assert torch.equal(first.points, ds.batch([0, 1, 2]).points)
    assert not list(tmp_path.glob("*.tmp"))  # nothing half-written left behind


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match="known categories: bottle, bowl"):
        data.make_dataset(tmp_path / "x", categories=["giraffe"], progress=False)
    with pytest.raises(ValueError, match="occlusion"):
        data.DataConfig(occlusion=1.5)
    with pytest.raises(ValueError, match="depth_noise"):
        data.DataConfig(depth_noise=-1)
    with pytest.raises(FileNotFoundError, match="make-data"):
        data.LegauDataset(tmp_path / "nothing")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "f").write_text("x")
    with pytest.raises(FileExistsError, match="not empty"):
        data.make_dataset(tmp_path / "full", progress=False)
    # a pose that can never be visible: the sampler refuses clearly instead of returning an empty sample
    cfg = data.DataConfig(min_visible=64 * 64 + 1)  # more visible pixels than the crop has
    with pytest.raises(RuntimeError, match="could not place a visible"):
        data.make_sample(make_object("can", 0), "can", np.random.default_rng(0), cfg)


def test_user_mesh_without_handle_label(tmp_path):
    """A mug loaded from a file has no labelled handle: it samples fine and counts as handle-visible ("none")."""
    from legau_min.shapes import load_mesh

    path = tmp_path / "mug.ply"
    make_object("mug", 2).export(path)
    mesh = load_mesh(path, "mug", up="y", front="x")
    rec = data.make_sample(mesh, "mug", np.random.default_rng(0), data.DataConfig())
    assert rec["handle_visible"] and rec["mask"].sum() >= data.DataConfig().min_visible


def test_generated_instance_ids_are_unique_per_instance_and_crop_is_bounded():
    b = data.generate_batch(["can", "mug"], n=6, seed=0)  # can 0, mug 0, can 1, mug 1, can 2, mug 2
    assert b.instance_id.tolist() == [0, 1, 2, 3, 4, 5]
    assert [CATEGORY_NAMES[c] for c in b.category_id] == ["can", "mug"] * 3
    with pytest.raises(ValueError, match="crop must be <= 255"):
        data.DataConfig(crop=256)  # flat pixel indices are uint16


def test_test_split_held_out_seeds_and_train_val_unchanged(tmp_path):
    """--test-instances-per-category writes test/ with shape seeds 2,000,000 + i, drawn from its own sample stream
    (split code 3); train/ and val/ are the same bytes with or without it."""
    kw = dict(categories=["can", "mug"], instances_per_category=2, samples_per_instance=2, seed=3, progress=False)
    s0 = data.make_dataset(tmp_path / "plain", **kw)
    s1 = data.make_dataset(tmp_path / "with", test_instances_per_category=3, test_samples_per_instance=2, **kw)
    assert s0["test"] == 0 and not (tmp_path / "plain" / "test").exists()
    assert (s1["train"], s1["val"], s1["test"]) == (8, 4, 12)
    for split in ("train", "val"):
        assert _digest(tmp_path / "plain" / split) == _digest(tmp_path / "with" / split), split
    splits = {n: data.LegauDataset(tmp_path / "with", n) for n in ("train", "val", "test")}
    test = splits["test"]
    assert len(test) == 12 and test.meta["split"] == "test" and test.meta["held_out"]
    assert test.meta["format_version"] == 1
    assert test.instances["seed"].tolist() == [2_000_000, 2_000_001, 2_000_002] * 2
    seeds = {n: {(int(c), int(s)) for c, s in zip(d.instances["category_id"], d.instances["seed"])}
             for n, d in splits.items()}  # fmt: skip
    assert not (seeds["train"] & seeds["val"] or seeds["train"] & seeds["test"] or seeds["val"] & seeds["test"])
    # sample 3 of test/ (can instance 1, seed 2,000,001, its sample 1) recomputed from scratch with split code 3
    cid = CATEGORY_NAMES.index("can")
    mesh, inst = data.make_instance("can", 2_000_001, data.DataConfig())
    rec = data.make_sample(mesh, "can", np.random.default_rng([3, 3, cid, 2_000_001, 1]), data.DataConfig())
    got = test.record(3)
    for k in ("rgb", "depth", "nocs", "pix", "R", "t"):
        assert np.array_equal(got[k], rec[k]), k
    assert np.array_equal(test.instances["surface"][1], inst["surface"])
    b = test.batch([0, 11])
    assert [CATEGORY_NAMES[c] for c in b.category_id] == ["can", "mug"]


def test_split_counts_and_names_are_checked(tmp_path, capsys):
    with pytest.raises(ValueError, match="test_instances_per_category .--test-instances-per-category. must be"):
        data.make_dataset(tmp_path / "a", ["can"], 1, 1, test_instances_per_category=-1, progress=False)
    with pytest.raises(ValueError, match="--val-instances-per-category"):
        data.make_dataset(tmp_path / "a", ["can"], 1, 1, val_instances_per_category=-2, progress=False)
    with pytest.raises(ValueError, match="--test-samples-per-instance"):
        data.make_dataset(tmp_path / "a", ["can"], 1, 1, test_instances_per_category=1, test_samples_per_instance=0,
                          progress=False)  # fmt: skip
    assert not (tmp_path / "a").exists()
    with pytest.raises(SystemExit):
        data.make_data_main(["--out", str(tmp_path / "a"), "--test-instances-per-category", "-1"])
    assert "--test-instances-per-category) must be an integer >= 0, got -1" in capsys.readouterr().err
    data.make_dataset(tmp_path / "b", ["can"], 1, 1, progress=False)
    with pytest.raises(FileNotFoundError, match=r"no split 'test' in .*the splits present are train, val"):
        data.LegauDataset(tmp_path / "b", "test")
    assert len(data.LegauDataset(tmp_path / "b" / "val")) == 1  # a split's own folder still works
    assert data.instance_seed(4, "test") == 2_000_004 and data.instance_seed(4, True) == HELD_OUT_SEED_OFFSET + 4


def test_training_crops_with_real_masks_keep_the_truth_exact(tmp_path):
    """DataConfig.mask_artefacts / depth_holes (the training split only): the points come from a corrupted mask
    over a table and a wall, the stored mask and NOCS stay the true ones, the points off the true mask are flagged
    (no NOCS target), val stays exact, and with the options off a sample is the same bytes as before."""
    from legau_min.losses import nocs_loss

    mesh = make_object("mug", 0)
    for k in range(3):  # off: exactly the sample the default distribution draws
        a = data.make_sample(mesh, "mug", np.random.default_rng([0, k]), data.DataConfig())
        b = data.make_sample(mesh, "mug", np.random.default_rng([0, k]), data.DataConfig(mask_artefact_px=3))
        assert all(np.array_equal(a[key], b[key]) for key in a)
    cfg = data.DataConfig(mask_artefacts=1.0, depth_holes=0.5)
    data.make_dataset(tmp_path / "d", ["mug"], 1, 24, 1, 4, seed=0, progress=False, cfg=cfg)
    tr, va = data.LegauDataset(tmp_path / "d", "train"), data.LegauDataset(tmp_path / "d", "val")
    assert tr.cfg.mask_artefacts == 1.0 and va.cfg.mask_artefacts == 0.0  # what each split's meta says
    bt, bv = tr.batch(range(len(tr))), va.batch(range(len(va)))
    assert bool(bv.point_on_object.all())
    off = ~bt.point_on_object
    assert off.any(1).sum() >= 3 and off.float().mean() < 0.2  # dilated or shifted masks add a rim of points
    # the flag is the true mask at each point's pixel, and the points are real measurements (depth > 0)
    for i in range(len(tr)):
        rec = tr.record(i)
        pix = rec["pix"].astype(np.int64)
        assert np.array_equal(bt.point_on_object[i].numpy(), rec["mask"].reshape(-1)[pix])
        assert (rec["depth"].reshape(-1)[pix] > 0).all()
    assert (bt.depth[~bt.mask] > 0).float().mean() > 0.9  # the background has depth: a table and a wall
    # the NOCS loss ignores the flagged points: equal to the loss over the on-object points alone, by hand
    pred = torch.rand_like(bt.nocs)
    i = int(off.any(1).nonzero()[0])
    sel = bt.point_on_object[i]
    got = nocs_loss(pred[i : i + 1], bt.nocs[i : i + 1], ["none"], bt.point_on_object[i : i + 1])
    want = torch.nn.functional.smooth_l1_loss(pred[i][sel], bt.nocs[i][sel], beta=0.1)
    assert torch.allclose(got, want, atol=1e-6)
    with pytest.raises(ValueError, match="mask_artefacts is a fraction"):
        data.DataConfig(mask_artefacts=1.5)


def test_make_samples_replaces_the_folder_only_once_the_new_one_is_complete(tmp_path, monkeypatch):
    """A make-samples that fails (here: the disk fills) leaves the committed samples as they were, and no stray
    folder; one that succeeds replaces them."""
    out = tmp_path / "legau_samples"
    out.mkdir()
    (out / "old.txt").write_text("the committed samples")

    def full_disk(target, *a, **k):
        raise data.UserError("the disk is full")

    monkeypatch.setattr(data, "make_dataset", full_disk)
    with pytest.raises(data.UserError, match="disk is full"):
        data.make_samples_main(["--out", str(out)])
    assert (out / "old.txt").read_text() == "the committed samples" and sorted(tmp_path.iterdir()) == [out]

    def tiny(target, *a, **k):
        target.mkdir()
        (target / "new.txt").write_text("new")
        return {"out": str(target), "train": 1, "val": 1, "seconds": 0.0}

    monkeypatch.setattr(data, "make_dataset", tiny)
    assert data.make_samples_main(["--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["new.txt"] and sorted(tmp_path.iterdir()) == [out]
