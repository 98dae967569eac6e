"""Evaluation: an oracle that returns the ground truth scores perfectly, the NOCS baseline on true NOCS is
near-perfect, the per-category averaging and the mug split match hand computations, the medoid is found by
brute force (also the canonical one of training seeds 0-15), the field's silhouette IoU and PSNR match numpy
loops and fields whose images are known by hand, and --meshes renders the user's mesh at the requested size."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import trimesh

from legau_min.data import SAMPLES_DIR, DataConfig, LegauDataset, make_instance
from legau_min.evaluate import (
    FIELD_KEYS,
    canonical_medoid_surfaces,
    evaluate_indices,
    flat_colour_views,
    format_tables,
    masked_psnr,
    medoid_surfaces,
    mesh_batches,
    silhouette_iou,
    summarise,
    write_results,
)
from legau_min.metrics import chamfer_l1, metrics_from_errors

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def ds():
    return LegauDataset(SAMPLES_DIR, "val")


class Oracle:
    """Returns the ground truth of the batch (and the true surface as fully opaque, small grey Gaussians)."""

    def __init__(self, ds, nocs_only=False):
        self.surface = torch.as_tensor(ds.instances["surface"])
        self.nocs_only = nocs_only

    def eval(self):
        return self

    def __call__(self, b, image_features=None):
        s = self.surface[b.instance_id]
        B = len(b)
        R = b.R if not self.nocs_only else torch.eye(3).expand(B, 3, 3)
        n = s.shape[:2]
        return SimpleNamespace(nocs=b.nocs, rotation=R, translation=b.t, size=b.size, means=s,
                               quats=torch.tensor([1.0, 0, 0, 0]).expand(*n, 4), scales=torch.full((*n, 3), 0.01),
                               opacities=torch.ones(n), colors=torch.full((*n, 3), 0.5))  # fmt: skip


class FlatField(Oracle):
    """One huge opaque Gaussian per sample, coloured like view 0 of its instance: every supervision view renders
    (almost) exactly that flat colour everywhere (alpha 0.996-0.999 over the 32 x 32 view). With opacity 0 the
    field is empty: alpha 0 and a black image."""

    def __init__(self, ds, opacity=1.0):
        super().__init__(ds)
        self.opacity = opacity

    def __call__(self, b, image_features=None):
        o = super().__call__(b, image_features)
        B = len(b)
        m = b.sup_mask[:, 0].float()  # (B, 1, h, w)
        colour = (b.sup_rgb[:, 0] * m).sum((-2, -1)) / m.sum((-2, -1))  # (B, 3) mean colour of view 0
        o.means, o.quats = torch.zeros(B, 1, 3), torch.tensor([[[1.0, 0, 0, 0]]]).expand(B, 1, 4)
        o.scales, o.opacities, o.colors = torch.full((B, 1, 3), 10.0), torch.full((B, 1), self.opacity), colour[:, None]
        return o


def test_oracle_scores_perfectly(ds):
    idx = np.arange(0, len(ds), 10)
    res = evaluate_indices(Oracle(ds), ds, idx, medoids=medoid_surfaces(ds.instances))
    o = res["overall"]
    for k in ("IoU75", "5deg2cm", "10deg5cm", "AUC@IoU75", "VUS@5deg2cm"):
        assert o[k] == pytest.approx(1.0), k
    assert o["chamfer_l1"] == pytest.approx(0.0, abs=1e-9) and o["empty_fields"] == 0
    assert o["n"] == len(idx)
    # the true surface splatted with small Gaussians covers the true silhouette, wider by about half a pixel at
    # the rims (the splatter's 0.3 px^2 blur), which at 32 x 32 costs a quarter of the IoU: by hand, one
    # rasterize per view, alpha > 0.5 against the true mask, for four of the samples
    from legau_min.splat import rasterize

    per = res["per_sample"]
    for k in (0, 3, 7, len(idx) - 1):
        b = ds.batch([int(per["index"][k])])
        g = Oracle(ds)(b)
        h, w = b.sup_mask.shape[-2:]
        ious = []
        for v in range(b.sup_mask.shape[1]):
            a = rasterize(g.means[0], g.quats[0], g.scales[0], g.opacities[0], g.colors[0], b.sup_viewmat[0, v],
                          b.sup_K[0, v], w, h).alpha > 0.5  # fmt: skip
            m = b.sup_mask[0, v, 0].bool()
            ious.append(float((a & m).sum() / (a | m).sum()))
        assert per["silhouette_iou"][k] == pytest.approx(np.mean(ious), abs=1e-6)
    assert 0.65 < o["silhouette_iou"] <= 1 and 0.65 < per["silhouette_iou"].min()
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
    # overall = per-class metrics averaged over the two classes (each class weighs the same): the accuracies by
    # hand (strict thresholds), the AUCs and VUSs from each class's own errors alone
    ok = {"IoU25": per["iou"] > 0.25, "IoU50": per["iou"] > 0.5, "IoU75": per["iou"] > 0.75}
    ok.update({f"{a}deg{b}cm": (per["rot_deg"] < a) & (per["trans_cm"] < b) for a in (5, 10) for b in (2, 5)})
    for k, hit in ok.items():
        assert res["overall"][k] == pytest.approx((hit[cats == "mug"].mean() + hit[cats == "can"].mean()) / 2), k
    one = [metrics_from_errors(per["iou"][cats == c], per["rot_deg"][cats == c], per["trans_cm"][cats == c],
                               cats[cats == c]) for c in ("mug", "can")]  # fmt: skip
    for k in [k for k in one[0] if k.startswith(("AUC", "VUS"))]:
        assert res["overall"][k] == pytest.approx((one[0][k] + one[1][k]) / 2), k
    hid = res["per_category"]["mug (handle hidden)"]
    assert hid["n"] == 3
    sel = np.array([2, 4, 5])
    assert hid["rot_deg_mean"] == pytest.approx(per["rot_deg"][sel].mean())
    assert hid["10deg5cm"] == pytest.approx(np.mean((per["rot_deg"][sel] < 10) & (per["trans_cm"][sel] < 5)))
    assert res["overall"]["rot_deg_mean"] == pytest.approx((per["rot_deg"][:6].mean() + per["rot_deg"][6:].mean()) / 2)


def test_silhouette_iou_and_psnr_match_numpy_loops():
    rng = np.random.default_rng(3)
    V, h, w = 5, 6, 7
    alpha = rng.uniform(0, 1, (V, h, w))
    mask = rng.uniform(size=(V, h, w)) < 0.4
    rgb, true = rng.uniform(0, 1, (V, 3, h, w)), rng.uniform(0, 1, (V, 3, h, w))
    alpha[1], mask[1] = 0.2, False  # both empty: IoU 1, no pixel for PSNR
    mask[2] = False  # empty mask, something drawn: IoU 0
    rgb[3] = true[3]  # perfect colour: MSE 0, clamped at 1e-10 -> 100 dB
    iou = silhouette_iou(torch.tensor(alpha), torch.tensor(mask)).numpy()
    psnr = masked_psnr(torch.tensor(rgb), torch.tensor(true), torch.tensor(mask[:, None])).numpy()
    flat = flat_colour_views(torch.tensor(true), torch.tensor(mask[:, None])).numpy()
    for v in range(V):
        inter = union = 0
        se, n = 0.0, 0
        for i in range(h):
            for j in range(w):
                inter += (alpha[v, i, j] > 0.5) and mask[v, i, j]
                union += (alpha[v, i, j] > 0.5) or mask[v, i, j]
                if mask[v, i, j]:
                    se += sum((rgb[v, c, i, j] - true[v, c, i, j]) ** 2 for c in range(3))
                    n += 3
                    for c in range(3):  # the oracle's colour: the channel's mean over the mask's pixels
                        assert flat[v, c, i, j] == pytest.approx(true[v, c][mask[v]].mean())
        assert iou[v] == pytest.approx(inter / union if union else 1.0)
        if n:
            assert psnr[v] == pytest.approx(10 * np.log10(1 / max(se / n, 1e-10)))
        else:
            assert np.isnan(psnr[v])
    assert iou[1] == 1.0 and iou[2] == 0.0 and psnr[3] == pytest.approx(100.0)


def test_masked_depth_error_matches_a_loop():
    """The mean |depth - true depth| over the pixels in the true mask with alpha > 0.5, per view, by a loop; NaN
    where no pixel is in both."""
    from legau_min.evaluate import masked_depth_error

    rng = np.random.default_rng(4)
    V, h, w = 4, 5, 6
    depth, true = rng.uniform(1, 2, (V, h, w)), rng.uniform(1, 2, (V, h, w))
    alpha, mask = rng.uniform(0, 1, (V, h, w)), rng.uniform(size=(V, h, w)) < 0.5
    alpha[2] = 0.3  # nothing rendered in view 2
    err = masked_depth_error(*(torch.tensor(x) for x in (depth, true, alpha, mask))).numpy()
    for v in range(V):
        vals = [abs(depth[v, i, j] - true[v, i, j]) for i in range(h) for j in range(w)
                if mask[v, i, j] and alpha[v, i, j] > 0.5]  # fmt: skip
        assert (np.isnan(err[v]) and not vals) if v == 2 else err[v] == pytest.approx(np.mean(vals))


def _hand_psnr(img, true, mask):
    """PSNR over the mask's pixels x 3 channels of (3, h, w) images, numpy."""
    return 10 * np.log10(1 / np.mean((img - true)[:, mask] ** 2))


def test_field_metrics_of_known_images(ds):
    """An empty field renders black (alpha 0): IoU 0 and the PSNR of a black image; a flat field renders the view-0
    mean colour everywhere: IoU = mask area / view area, and the PSNR of that flat image, per view by hand."""
    idx = np.array([0, 37, 75, 119])
    b = ds.batch(idx)
    true, mask = b.sup_rgb.double().numpy(), b.sup_mask[:, :, 0].numpy()
    B, V = true.shape[:2]
    res = evaluate_indices(FlatField(ds, opacity=0.0), ds, idx)["per_sample"]
    assert np.all(res["empty"]) and np.allclose(res["silhouette_iou"], 0.0)
    black = [[_hand_psnr(0 * true[i, v], true[i, v], mask[i, v]) for v in range(V)] for i in range(B)]
    assert np.allclose(res["psnr_masked"], np.mean(black, 1))
    oracle = [[_hand_psnr(np.broadcast_to(true[i, v][:, mask[i, v]].mean(1)[:, None, None], true[i, v].shape),
                          true[i, v], mask[i, v]) for v in range(V)] for i in range(B)]  # fmt: skip
    assert np.allclose(res["psnr_flat_oracle"], np.mean(oracle, 1))
    assert np.all(res["psnr_flat_oracle"] > res["psnr_masked"])  # the mean colour beats black

    res = evaluate_indices(FlatField(ds), ds, idx)["per_sample"]
    assert np.allclose(res["silhouette_iou"], mask.mean((2, 3)).mean(1))
    flat = [[_hand_psnr(np.broadcast_to(true[i, 0][:, mask[i, 0]].mean(1)[:, None, None], true[i, v].shape),
                        true[i, v], mask[i, v]) for v in range(V)] for i in range(B)]  # fmt: skip
    assert np.allclose(res["psnr_masked"], np.mean(flat, 1), atol=0.05)  # alpha 0.996-0.999, not 1
    assert np.allclose(res["psnr_flat_oracle"], np.mean(oracle, 1))  # the oracle does not depend on the model
    off = evaluate_indices(FlatField(ds), ds, idx, field_metrics=False)
    assert not set(FIELD_KEYS) & (set(off["per_sample"]) | set(off["overall"]))


def test_laptop_rear_views_by_hand():
    """A camera behind the laptop (its centre at object z < 0) sees the lid's back: the 'laptop (rear views)' group."""
    from legau_min.evaluate import rear_views

    def rot_y(deg):
        a = np.deg2rad(deg)
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    # the object 1 m ahead; R = I: its +z (front) points away from the camera, so the camera is behind it
    Rs = np.stack([np.eye(3), rot_y(180), rot_y(80), rot_y(100)])
    ts = np.tile([0.0, 0.0, 1.0], (4, 1))
    # camera centre in the object frame = -R^T t = -(third row of R): z = -cos(angle)
    assert rear_views(Rs, ts).tolist() == [True, False, True, False]
    per = {"category": np.array(["laptop"] * 4 + ["can"]), "iou": np.full(5, 0.8), "rot_deg": np.array([20, 1, 3, 4, 1.0]),
           "trans_cm": np.ones(5), "handle_visible": np.ones(5, bool), "gt_R": np.concatenate([Rs, np.eye(3)[None]]),
           "gt_t": np.concatenate([ts, ts[:1]])}  # fmt: skip
    res = summarise(per)["per_category"]
    rear, other = res["laptop (rear views)"], res["laptop (other views)"]
    assert rear["n"] == 2 and rear["share"] == 0.5 and rear["10deg5cm"] == 0.5 and other["10deg5cm"] == 1.0


def test_field_and_shape_metrics_combine_per_category_then_over_categories():
    rng = np.random.default_rng(2)
    cats = np.array(["mug"] * 6 + ["can"] * 4 + ["bowl"] * 2)
    hv = np.array([1, 1, 0, 1, 0, 0] + [1] * 6, bool)
    per = {"category": cats, "iou": rng.uniform(0.3, 1, 12), "rot_deg": rng.uniform(0, 20, 12),
           "trans_cm": rng.uniform(0, 6, 12), "handle_visible": hv,
           "empty": np.array([0, 1, 0, 0, 1, 1, 0, 0, 0, 1, 0, 0], bool)}  # fmt: skip
    for k in ["chamfer_l1", "chamfer_l1_medoid"] + FIELD_KEYS:
        per[k] = rng.uniform(0, 30, 12)
    res = summarise(per)
    groups = {"mug": np.arange(6), "can": np.arange(6, 10), "bowl": np.arange(10, 12),
              "mug (handle visible)": np.array([0, 1, 3]), "mug (handle hidden)": np.array([2, 4, 5])}  # fmt: skip
    for name, sel in groups.items():
        m = res["per_category"][name]
        for k in ["chamfer_l1", "chamfer_l1_medoid"] + FIELD_KEYS:
            assert m[k] == pytest.approx(per[k][sel].mean()), (name, k)
        assert m["empty_fields"] == per["empty"][sel].sum()
    o = res["overall"]
    for k in ["chamfer_l1", "chamfer_l1_medoid"] + FIELD_KEYS:  # the three categories weigh the same
        want = (per[k][:6].mean() + per[k][6:10].mean() + per[k][10:].mean()) / 3
        assert o[k] == pytest.approx(want), k
    assert o["empty_fields"] == 4  # a count over all samples, not a mean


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


def _chamfer_numpy(a, b):
    d = np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1))
    return (d.min(1).mean() + d.min(0).mean()) / 2


def test_canonical_medoid_is_the_brute_force_medoid_of_training_seeds_0_to_15():
    """For the mug: the medoid of make_instance's surfaces of seeds 0-15 (chosen on their first 512 points),
    whatever dataset is evaluated; cached (the second call is instant) and read-only."""
    import time

    med = canonical_medoid_surfaces()
    assert sorted(med) == list(range(6))
    surf = np.stack([make_instance("mug", s, DataConfig())[1]["surface"] for s in range(16)]).astype(np.float64)
    sub = surf[:, :512]
    D = np.array([[_chamfer_numpy(sub[i], sub[j]) for j in range(16)] for i in range(16)])
    assert np.array_equal(med[5], surf[np.argmin(D.sum(1))].astype(np.float32))  # mug = category 5
    t0 = time.perf_counter()
    again = canonical_medoid_surfaces()
    assert time.perf_counter() - t0 < 0.01 and again[5] is med[5]
    with pytest.raises(ValueError):
        again[5][0, 0] = 1.0  # shared through the cache: nobody may change it


def test_tables_and_json(tmp_path, ds):
    res = evaluate_indices(Oracle(ds), ds, np.arange(0, len(ds), 12), medoids=medoid_surfaces(ds.instances))
    md = format_tables(res, "oracle")
    for k in ("AUC@IoU25", "VUS@10deg5cm", "5deg2cm", "mug (handle", "medoid shape", "silhouette IoU",
              "PSNR masked (dB)", "PSNR flat oracle (dB)"):  # fmt: skip
        assert k in md
    write_results(res, tmp_path / "r.json", "oracle")
    j = json.loads((tmp_path / "r.json").read_text())
    assert j["overall"]["IoU50"] == pytest.approx(1.0) and "chamfer_l1" in j["overall"]
    assert "camera" in j["per_category"] and (tmp_path / "r.md").read_text() == md
    for name, m in [("overall", j["overall"]), *j["per_category"].items()]:  # mug groups included
        for k in ["chamfer_l1", "chamfer_l1_medoid", "empty_fields"] + FIELD_KEYS:
            assert k in m and np.isfinite(m[k]), (name, k)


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


def test_cli_scores_a_test_split_and_names_the_splits_present(tmp_path, capsys):
    from legau_min.data import make_dataset
    from legau_min.encoder import load_image_encoder
    from legau_min.evaluate import main
    from legau_min.model import LEGAU, Config
    from legau_min.train import save_checkpoint

    torch.manual_seed(0)
    ck = tmp_path / "m.pt"
    save_checkpoint(ck, LEGAU(Config.tiny(feature_dim=16), image_encoder=load_image_encoder()), step=5)
    make_dataset(tmp_path / "d", ["can", "mug"], 1, 2, 1, 2, seed=0, progress=False, test_instances_per_category=1,
                 test_samples_per_instance=3)  # fmt: skip
    assert main(["--checkpoint", str(ck), "--data", str(tmp_path / "d"), "--split", "test",
                 "--json", str(tmp_path / "t.json")]) == 0  # fmt: skip
    j = json.loads((tmp_path / "t.json").read_text())
    assert j["overall"]["n"] == 6 and j["meta"]["data"].endswith("test")
    assert all(k in j["overall"] for k in ["chamfer_l1_medoid", *FIELD_KEYS])  # medoids without a train/ split
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["--checkpoint", str(ck), "--data", str(tmp_path / "d"), "--split", "tset"])
    assert e.value.code == 2
    assert "no split 'tset'" in (err := capsys.readouterr().err) and "the splits present are test, train, val" in err
