"""The field's instance measurements and the parts that let it read the object.

- metrics.nearest, seen_points and chamfer_parts against loops over the points;
- evaluate.other_instances (the next instance of the category, none for a lonely one) and what eval reports for a
  category with one instance (none and a note, not an error);
- field_bench.floor_points / grid_floors (the perfect fields) and template_offsets against loops;
- model.ObservedPlanes (Config.observed_planes, on in the shipped model): starts as the decoder without it, reads the
  points, and sends the trunk only its factor (LossWeights.means_from_shape: tests/test_train.py).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_model import make_batch, make_cfg  # noqa: E402

from legau_min.evaluate import format_tables, other_instances, summarise  # noqa: E402
from legau_min.field_bench import floor_points, grid_floors, template_offsets  # noqa: E402
from legau_min.metrics import chamfer_l1, chamfer_parts, nearest, seen_points  # noqa: E402
from legau_min.variants import build_model  # noqa: E402

torch.set_num_threads(1)


def _cloud(n, seed):
    return np.random.default_rng(seed).uniform(-0.5, 0.5, (n, 3))


def test_nearest_and_seen_points_by_a_loop():
    p, q = _cloud(40, 0), _cloud(30, 1)
    d, j = nearest(p, q, chunk=7)
    for i in range(len(p)):
        dist = [math.dist(p[i], x) for x in q]
        assert j[i] == int(np.argmin(dist)) and d[i] == pytest.approx(min(dist), abs=1e-12)
    seen = seen_points(p, q, tol=0.2)
    assert seen.tolist() == [min(math.dist(x, y) for y in q) < 0.2 for x in p]
    with pytest.raises(ValueError, match="non-empty"):
        nearest(p, q[:0])


def test_chamfer_parts_by_a_loop_and_on_named_cases():
    surf, pred = _cloud(50, 2), _cloud(20, 3)
    seen = surf[:, 0] > 0.1
    got = chamfer_parts(pred, surf, seen)
    for name, part in (("visible", seen), ("hidden", ~seen)):
        comp = np.mean([min(math.dist(s, x) for x in pred) for s in surf[part]])
        owner = [int(np.argmin([math.dist(x, s) for s in surf])) for x in pred]
        acc = [min(math.dist(x, s) for s in surf) for x, o in zip(pred, owner) if part[o]]
        want = 0.5 * (comp + (np.mean(acc) if acc else comp))
        assert got[name] == pytest.approx(want, abs=1e-12)
    exact = chamfer_parts(surf, surf, seen)  # the surface itself: nothing wrong on either part
    assert exact["visible"] == pytest.approx(0.0, abs=1e-7) and exact["hidden"] == pytest.approx(0.0, abs=1e-7)
    copy = chamfer_parts(surf[seen], surf, seen)  # the observation copied: perfect where seen, only half the hidden
    assert copy["visible"] == pytest.approx(0.0, abs=1e-7)
    hidden_comp = np.mean([min(math.dist(s, x) for x in surf[seen]) for s in surf[~seen]])
    assert copy["hidden"] == pytest.approx(hidden_comp, abs=1e-12)  # no predicted point there: its first mean alone
    assert math.isnan(chamfer_parts(pred, surf, np.ones(len(surf), bool))["hidden"])


def test_other_instances_is_the_next_of_the_category_and_none_when_alone():
    cats = np.array([0, 1, 0, 2, 0, 1])
    assert other_instances(cats).tolist() == [2, 5, 4, -1, 0, 1]


def _per(cats, own, other):
    n = len(cats)
    return {"category": np.array(cats), "iou": np.full(n, 0.8), "rot_deg": np.full(n, 3.0), "trans_cm": np.ones(n),
            "handle_visible": np.ones(n, bool), "chamfer_l1": np.array(own), "chamfer_l1_medoid": np.full(n, 0.03),
            "chamfer_l1_other": np.array(other)}  # fmt: skip


def test_a_category_with_one_instance_reports_none_and_a_note():
    per = _per(["bottle", "bottle", "can"], [0.02, 0.04, 0.03], [0.04, 0.04, float("nan")])
    res = summarise(per)
    assert res["per_category"]["bottle"]["own_other_ratio"] == pytest.approx(0.03 / 0.04)
    assert res["per_category"]["can"]["chamfer_l1_other"] is None
    assert res["per_category"]["can"]["own_other_ratio"] is None
    assert res["overall"]["own_other_ratio"] == pytest.approx(0.75)  # the mean over the categories that have one
    text = format_tables(res)
    assert "none (1)" in text and "(1) can: the split holds one instance of the category" in text


def _ball(n=3000, seed=4, r=0.3):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return (r * v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


def test_floor_points_by_a_loop_over_the_cells():
    s, g = _ball(), (4, 5, 6)
    cells = {}
    for x in s.astype(np.float64):
        ijk = tuple(min(int((x[a] + 0.5) * g[a]), g[a] - 1) for a in range(3))
        cells.setdefault(ijk, []).append(x)
    want_c = sorted(tuple((np.array(k) + 0.5) / np.array(g) - 0.5) for k in cells)
    got_c = sorted(map(tuple, floor_points(s, g, "centre")))
    assert np.allclose(want_c, got_c)
    want_m = sorted(tuple(np.mean(v, 0)) for v in cells.values())
    assert np.allclose(want_m, sorted(map(tuple, floor_points(s, g, "centroid"))), atol=1e-6)
    with pytest.raises(ValueError, match="centre"):
        floor_points(s, g, "middle")


def test_grid_floors_centroids_beat_centres_and_tell_instances_apart():
    big, small = _ball(r=0.35, seed=5), _ball(r=0.2, seed=6)
    inst = {"category_id": np.array([0, 0, 1]), "surface": np.stack([big, small, big])}
    f = grid_floors(inst, (16, 16, 16))
    b = f["bottle"]
    own = np.mean([chamfer_l1(floor_points(x, (16,) * 3, "centroid"), x) for x in (big, small)])
    assert b["centroid_own"] == pytest.approx(own)
    assert b["centroid_own"] < b["centre_own"] < b["centre_other"]
    assert b["centroid_ratio"] < b["centre_ratio"] < 1
    assert f["bowl"]["centre_other"] is None and f["bowl"]["centroid_ratio"] is None  # one instance: no other


def test_template_offsets_by_a_loop():
    g = (4, 4, 4)
    a, b = _ball(seed=7), _ball(seed=8, r=0.25)
    off, count = template_offsets({"category_id": np.array([3, 3]), "surface": np.stack([a, b])}, g)[3]
    acc = {}
    for s in (a, b):
        cells = {}
        for x in s.astype(np.float64):
            ijk = tuple(min(int((x[i] + 0.5) * g[i]), g[i] - 1) for i in range(3))
            cells.setdefault(ijk, []).append(x)
        for k, v in cells.items():
            acc.setdefault(k, []).append(np.mean(v, 0) - ((np.array(k) + 0.5) / 4 - 0.5))
    for (i, j, k), v in acc.items():
        c = (i * 4 + j) * 4 + k
        assert count[c] == len(v) and np.allclose(off[c].numpy(), np.mean(v, 0), atol=1e-6)
    assert int((count > 0).sum()) == len(acc)


def test_observed_planes_start_as_the_plain_decoder_then_read_the_points_behind_the_trunk_factor():
    torch.manual_seed(0)
    m = build_model(make_cfg(observed_planes=True)).eval()
    b = make_batch(2)
    out = m(b)
    xyz, feats = out.extras["field_points"]
    assert xyz.shape == (2, 1024, 3) and feats.shape == (2, 1024, 2 * m.cfg.width + 3)
    dec = m.gaussians
    plain = dec.attributes(dec.planes(out.plane_tokens), out.extras["base_colour"])
    assert torch.equal(plain["means"], out.means)  # the zero-initialised output layer: nothing added yet
    torch.nn.init.normal_(dec.observed.out.weight, std=0.1)
    torch.nn.init.normal_(dec.out.weight, std=0.1)
    moved = dec(out.plane_tokens, out.extras["base_colour"], (xyz, feats))
    assert not torch.allclose(moved["means"], dec.attributes(dec.planes(out.plane_tokens))["means"])
    again = dec(out.plane_tokens, out.extras["base_colour"], (xyz + 0.1, feats))  # the positions are read
    assert (again["opacities"] - moved["opacities"]).abs().max() > 1e-5
    with pytest.raises(ValueError, match="needs points"):
        dec(out.plane_tokens)
    grads = {}
    for factor in (1.0, 0.01):  # the point features reach the trunk behind the field's factor, like the planes
        m.zero_grad()
        o = m(b, field_grad_scale=factor)
        feats = o.extras["field_points"][1]
        feats.retain_grad()
        o.opacities.sum().backward()
        grads[factor] = feats.grad
        assert dec.observed.top.weight.grad.abs().sum() > 0  # its own parameters get the field's full gradient
    assert torch.allclose(grads[0.01], 0.01 * grads[1.0], rtol=1e-4, atol=1e-10)


def test_observed_planes_refuse_field_from_points():
    from legau_min.model import Config

    with pytest.raises(ValueError, match="set observed_planes=False"):
        Config.tiny(field_from_points=True)  # observed_planes is on by default


def test_bench_field_prints_the_floors_and_the_anchor_diagnosis(capsys):
    """The command on the shipped sample data: the floors table for every category, then the anchor diagnosis, in which
    fitting one sample's offset rows lowers its anchor L1, and the per-term gradients on those rows."""
    from legau_min.data import SAMPLES_DIR
    from legau_min.field_bench import main

    assert main(["--data", str(SAMPLES_DIR), "--split", "val", "--train-data", str(SAMPLES_DIR),
                 "--checkpoint", str(SAMPLES_DIR.parent / "legau_small.pt"), "--samples", "6"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    for name in ("bottle", "bowl", "camera", "can", "laptop", "mug"):
        assert f"| {name} | 2 |" in out
    line = next(x for x in out.splitlines() if x.startswith("anchor L1"))
    start, fitted = (float(v) for v in line.split("fitted to it: ")[1].split(" (")[0].split(" -> "))
    assert fitted < start
    assert "gradient norm on the decoder's offset rows" in out and "rgb_ssim" in out and "anchor" in out


def test_grid_centres_are_the_decoders():
    from legau_min.field_bench import grid_centres
    from legau_min.model import Config, GaussianDecoder

    cfg = Config.tiny(gaussian_grid=(4, 6, 8))
    assert torch.allclose(grid_centres(cfg.gaussian_grid).float(), GaussianDecoder(cfg).centres, atol=1e-7)
