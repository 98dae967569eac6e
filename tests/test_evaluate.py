"""Evaluation: an oracle that returns the ground truth scores perfectly, the NOCS baseline on true NOCS is
near-perfect, the per-category averaging and the mug split match hand computations, the medoid is found by
brute force, and --meshes renders the user's mesh at the requested size."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import trimesh

from legau_min.data import SAMPLES_DIR, LegauDataset
from legau_min.evaluate import (
    evaluate_indices,
    format_tables,
    medoid_surfaces,
    mesh_batches,
    summarise,
    write_results,
)
from legau_min.metrics import chamfer_l1, metrics_from_errors

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def ds():
    return LegauDataset(SAMPLES_DIR, "val")


class Oracle:
    """Returns the ground truth of the batch (and the true surface as fully opaque Gaussians)."""

    def __init__(self, ds, nocs_only=False):
        self.surface = torch.as_tensor(ds.instances["surface"])
        self.nocs_only = nocs_only

    def eval(self):
        return self

    def __call__(self, b, image_features=None):
        s = self.surface[b.instance_id]
        B = len(b)
        R = b.R if not self.nocs_only else torch.eye(3).expand(B, 3, 3)
        return SimpleNamespace(nocs=b.nocs, rotation=R, translation=b.t, size=b.size, means=s,
                               opacities=torch.ones(s.shape[:2]))  # fmt: skip


def test_oracle_scores_perfectly(ds):
    idx = np.arange(0, len(ds), 10)
    res = evaluate_indices(Oracle(ds), ds, idx, medoids=medoid_surfaces(ds.instances))
    o = res["overall"]
    for k in ("IoU75", "5deg2cm", "10deg5cm", "AUC@IoU75", "VUS@5deg2cm"):
        assert o[k] == pytest.approx(1.0), k
    assert o["chamfer_l1"] == pytest.approx(0.0, abs=1e-9) and o["empty_fields"] == 0
    assert o["n"] == len(idx)
    assert set(res["per_category"]) >= {"bottle", "bowl", "camera", "can", "laptop", "mug"}


def test_nocs_baseline_on_true_nocs(ds):
    """pose_from nocs ignores the head's rotation (identity here): from the true NOCS the pose is recovered
    up to the depth noise (1.5 mm)."""
    idx = np.arange(0, len(ds), 8)
    res = evaluate_indices(Oracle(ds, nocs_only=True), ds, idx, pose_from="nocs")
    per = res["per_sample"]
    assert np.median(per["rot_deg"]) < 2.0 and np.median(per["trans_cm"]) < 0.3
    assert res["overall"]["10deg2cm"] > 0.9


def test_summarise_matches_hand_computation():
    rng = np.random.default_rng(0)
    cats = np.array(["mug"] * 6 + ["can"] * 4)
    per = {"category": cats, "iou": rng.uniform(0.3, 1, 10), "rot_deg": rng.uniform(0, 20, 10),
           "trans_cm": rng.uniform(0, 6, 10), "handle_visible": np.array([1, 1, 0, 1, 0, 0, 1, 1, 1, 1], bool)}  # fmt: skip
    res = summarise(per)
    # overall = per-class metrics averaged over the two classes (each class weighs the same)
    ref = metrics_from_errors(per["iou"], per["rot_deg"], per["trans_cm"], cats)
    for k, v in ref.items():
        assert res["overall"][k] == pytest.approx(v)
    hid = res["per_category"]["mug (handle hidden)"]
    assert hid["n"] == 3
    sel = np.array([2, 4, 5])
    assert hid["rot_deg_mean"] == pytest.approx(per["rot_deg"][sel].mean())
    assert hid["10deg5cm"] == pytest.approx(np.mean((per["rot_deg"][sel] < 10) & (per["trans_cm"][sel] < 5)))
    assert res["overall"]["rot_deg_mean"] == pytest.approx((per["rot_deg"][:6].mean() + per["rot_deg"][6:].mean()) / 2)


def test_medoid_by_brute_force():
    rng = np.random.default_rng(1)
    base = rng.normal(size=(64, 3))
    # instance 1 sits between 0 and 2 (shifted copies), so it is category 0's medoid
    surf = np.stack([base, base + 0.1, base + 0.2, base * 2])
    inst = {"category_id": np.array([0, 0, 0, 1]), "surface": surf}
    med = medoid_surfaces(inst, n_select=64)
    D = np.array([[chamfer_l1(surf[i], surf[j]) for j in range(3)] for i in range(3)])
    assert np.argmin(D.sum(1)) == 1
    assert np.array_equal(med[0], surf[1]) and np.array_equal(med[1], surf[3])


def test_tables_and_json(tmp_path, ds):
    res = evaluate_indices(Oracle(ds), ds, np.arange(0, len(ds), 12), medoids=medoid_surfaces(ds.instances))
    md = format_tables(res, "oracle")
    for k in ("AUC@IoU25", "VUS@10deg5cm", "5deg2cm", "mug (handle", "medoid shape"):
        assert k in md
    write_results(res, tmp_path / "r.json", "oracle")
    j = json.loads((tmp_path / "r.json").read_text())
    assert j["overall"]["IoU50"] == pytest.approx(1.0) and "chamfer_l1" in j["overall"]
    assert "camera" in j["per_category"] and (tmp_path / "r.md").read_text() == md


def test_mesh_batches_render_the_users_mesh_at_the_given_size(tmp_path):
    trimesh.creation.cylinder(radius=0.03, height=0.1, sections=24).export(tmp_path / "can.obj")
    ((b, feats, surf),) = list(mesh_batches([tmp_path / "can.obj"], "can", "z", "y", samples=3, seed=0, size=0.15))
    assert len(b) == 3 and feats is None and surf.shape == (3, 2048, 3)
    # the true size is the mesh's box at diagonal 0.15 m: a cylinder of diameter 0.06 and height 0.1
    d = np.hypot(np.hypot(0.06, 0.1), 0.06)
    assert np.allclose(b.size.numpy(), np.array([0.06, 0.1, 0.06]) * 0.15 / d, rtol=1e-3)
    assert np.allclose(b.scale.numpy(), 0.15)
    assert all(s == "y-cone" for s in b.sym)


def test_cli_on_samples_and_on_meshes(tmp_path, capsys):
    from legau_min.encoder import load_image_encoder
    from legau_min.evaluate import main
    from legau_min.model import LEGAU, Config
    from legau_min.train import save_checkpoint

    torch.manual_seed(0)
    ck = tmp_path / "m.pt"
    save_checkpoint(ck, LEGAU(Config.tiny(feature_dim=16), image_encoder=load_image_encoder()), step=5)
    assert (
        main(
            ["--checkpoint", str(ck), "--max-samples", "12", "--pose-from", "nocs", "--json", str(tmp_path / "e.json")]
        )
        == 0
    )
    j = json.loads((tmp_path / "e.json").read_text())
    assert j["overall"]["n"] == 12 and j["meta"]["pose_from"] == "nocs" and "VUS@5deg2cm" in j["overall"]
    assert "AUC@IoU50" in capsys.readouterr().out
    mesh_dir = tmp_path / "meshes"
    mesh_dir.mkdir()
    trimesh.creation.cylinder(radius=0.03, height=0.1, sections=24).export(mesh_dir / "a.obj")
    assert main(["--checkpoint", str(ck), "--meshes", str(mesh_dir), "--category", "can", "--samples", "2",
                 "--size", "0.15", "--json", str(tmp_path / "m.json")]) == 0  # fmt: skip
    assert json.loads((tmp_path / "m.json").read_text())["overall"]["n"] == 2
