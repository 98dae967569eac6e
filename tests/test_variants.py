"""The rejected variants (variants.py) against what they computed inside model.py, and the builder.

- Every variant trains as it did: three training steps of the plain model and of each variant give the state_dict
  keys (in order) and the initial weights bit for bit, and the loss terms and trained weights to float rounding
  (the matrix kernels' last bits differ between CPUs), as recorded in
  variant_fingerprints.json by the model.py that had the variants inline (the first five arms before the
  couplings moved; the front-pose arms, pose_heads="three" and nocs_confidence, before they moved, with the
  study's LossWeights in the arm's own "weights", and nocs_confidence also with the file's default weights). The
  file holds the full Config and TrainConfig of each run, so a later change of a default does not move them.
- `build_model` picks the class; LEGAU refuses a variant's Config; the plain model has none of the variant parts,
  and model.py's source names none of them; with every switch off, CoupledLEGAU computes exactly what LEGAU does
  (its heads and decoder_inputs are LEGAU's with the variants' branches: this catches the two drifting apart).
- A variant's checkpoint loads as its variant; each variant builds and backpropagates; the couplings start as the
  model without them and read the field where they say (a bilinear read by hand); `project_to_planes` is a
  scatter-mean (a loop over the points).
"""

import hashlib
import inspect
import json
import sys
from dataclasses import asdict, replace
from pathlib import Path

import pytest
import torch
from test_model import assert_builds_and_backpropagates, bilinear_by_hand, make_batch, make_cfg

from legau_min.model import (
    LEGAU,
    PLANE_AXES,
    VARIANT_SWITCHES,
    Config,
    GaussianDecoder,
    NOCSHead,
    PoseHead,
    sample_triplane,
    sample_triplane_grid,
    variant_switches,
)
from legau_min.variants import (
    CoupledLEGAU,
    FieldPoseHead,
    FieldThreePoseHeads,
    NOCSConfidence,
    PointsDecoder,
    SecondPassNOCSHead,
    ThreePoseHeads,
    build_model,
    project_to_planes,
)

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parent.parent
FINGERPRINTS = Path(__file__).resolve().parent / "variant_fingerprints.json"
ARMS = {
    "plain": {},
    "nocs_from_field": {"nocs_from_field": True},
    "nocs_second_pass": {"nocs_second_pass": True},
    "pose_reads_field": {"pose_reads_field": True},
    "field_from_points": {"field_from_points": True},
    "pose_heads_three": {"pose_heads": "three"},
    "nocs_confidence": {"nocs_confidence": True},
    "observed_planes": {"observed_planes": True},
    "nocs_confidence_default_weights": {"nocs_confidence": True},
    "pose_heads_three_nocs_confidence": {"pose_heads": "three", "nocs_confidence": True},
}
SHIPPED = ("plain", "observed_planes")
"""Arms of the model that ships (model.LEGAU): the template before the observed planes, and with them (recorded
while they were a variant, before they moved into model.py)."""
STUDY_WEIGHTS = ("pose_heads_three", "nocs_confidence", "pose_heads_three_nocs_confidence")
"""Arms trained with the front-pose study's LossWeights(pose_length=0.2, rotation_form="angle"), held in the arm."""
VARIANT_NAMES = ("self.second", "def correct", "self.from_field", "field_mix", "read_centres", "FIELD_READ",
                 "points_context", "nocs_first", "NOCSConfidence",
                 "self.nocs_confidence", "out_R", "out_t", "out_s", 'pose_heads == "three"')  # fmt: skip
"""What model.py held of the variants (PoseHead's own `from_points`, MLP(P), is not one of them)."""


def build(cfg, seed=0):
    torch.manual_seed(seed)
    return build_model(cfg).eval()


# --- the fingerprints ---------------------------------------------------------------------------


def _digests(model):
    """Per state_dict entry, the first 12 hex digits of the SHA-1 of its bytes (bitwise)."""
    return [
        hashlib.sha1(v.detach().contiguous().numpy().tobytes()).hexdigest()[:12] for v in model.state_dict().values()
    ]


def _checksums(model):
    """Per state_dict entry, [float64 sum, float64 sum of squares]."""
    return [[float(v.double().sum()), float(v.double().square().sum())] for v in model.state_dict().values()]


def _config(d: dict) -> Config:
    """The recorded Config; a switch added after the recording takes the value it had then (ADDED_SWITCHES)."""
    from legau_min.checkpoints import ADDED_SWITCHES

    return Config(**{**ADDED_SWITCHES, **{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}})


def fingerprint(cfg: Config, tc, data) -> dict:
    """3 training steps of build_model(cfg) (seed tc.seed): keys, initial digests, every step's numbers, trained sums."""
    from legau_min.train import make_optimizer, train_step

    torch.manual_seed(tc.seed)
    model = build_model(cfg, image_encoder=data.encoder)
    init = _digests(model)
    opt = make_optimizer(model, tc)
    steps = [train_step(model, opt, data, s, tc) for s in range(tc.steps)]
    return {"config": asdict(cfg), "keys": list(model.state_dict()), "init": init, "trained": _checksums(model),
            "trained_digest": _digests(model), "steps": steps, "class": type(model)}  # fmt: skip


def _recipe(stored: dict, arm: dict | None = None):
    """The TrainConfig of the recording; an arm's own "weights" (the front-pose study's) replace the file's."""
    from legau_min.losses import ADDED_WEIGHTS, LossWeights
    from legau_min.train import TrainConfig

    weights = {**ADDED_WEIGHTS, **(arm or {}).get("weights", stored["weights"])}  # added later: the value it had then
    return TrainConfig(**stored["train_config"], data=str(ROOT / stored["data"]), weights=LossWeights(**weights))


@pytest.fixture(scope="module")
def recorded():
    stored = json.loads(FINGERPRINTS.read_text())
    if stored["torch"] != torch.__version__:
        pytest.skip(f"fingerprints recorded with torch {stored['torch']}, this is {torch.__version__}: bits may differ")
    from legau_min.encoder import load_feature_pca, load_image_encoder
    from legau_min.train import TrainData

    data = TrainData(ROOT / stored["data"], "train", load_image_encoder(), load_feature_pca(), cache=False)
    return stored, _recipe(stored), data


ROUNDING = dict(rel=1e-5, abs=1e-7)
"""How far a fingerprint's loss terms may drift from the recording: float rounding only (measured on a CPU other
than the recording's: 7e-8 relative)."""
TRAINED_ROUNDING = dict(rel=1e-4, abs=5e-5)
"""The same for the trained weights' sums and sums of squares. Measured there: at most 7e-6 absolute; the keys'
LayerNorm biases, whose gradient is zero but for rounding (softmax ignores a shift shared by every key), move by
Adam's normalised noise and differ by up to 6 times their recorded value (about 1e-7)."""


@pytest.mark.parametrize("arm", list(ARMS))
def test_each_variant_trains_as_it_did_inside_model_py(arm, recorded):
    """A refactor guard, not a proof of behaviour: each variant's first training steps against the fingerprints
    recorded when it still lived inside model.py (what each variant does is tested below, against hand
    computations). Skipped under another torch version, whose kernels may round otherwise."""
    stored, _, data = recorded
    want = stored["arms"][arm]
    cfg = _config(want["config"])
    switches = [] if arm in SHIPPED else list(ARMS[arm])
    assert [s for s, on in VARIANT_SWITCHES.items() if getattr(cfg, s) == on] == switches
    got = fingerprint(cfg, _recipe(stored, want), data)
    assert got["class"] is (LEGAU if arm in SHIPPED else CoupledLEGAU)
    assert got["keys"] == want["keys"]  # an old checkpoint's keys, in their order
    assert got["init"] == want["init"], [k for k, a, b in zip(want["keys"], got["init"], want["init"]) if a != b]
    # the training itself to float rounding: the matrix kernels' last bits differ between CPUs (AVX2, AVX-512), so
    # on another machine than the recording's the losses of step 0 already differ by one unit in the last place;
    # a moved line, a changed default or another draw order changes them by far more than ROUNDING
    for s, (a, b) in enumerate(zip(got["steps"], want["steps"], strict=True)):
        assert a.keys() == b.keys() and all(a[k] == pytest.approx(b[k], **ROUNDING) for k in a), (
            s, {k: (a.get(k), b.get(k)) for k in a.keys() | b.keys() if a.get(k) != b.get(k)})  # fmt: skip
    bad = [k for k, a, b in zip(want["keys"], got["trained"], want["trained"], strict=True)
           if a != pytest.approx(b, **TRAINED_ROUNDING)]  # fmt: skip
    assert not bad, bad


# --- the builder and the plain model ------------------------------------------------------------------


def test_build_model_picks_the_class_and_legau_refuses_a_variant():
    parts = lambda m: (type(m.gaussians) if m.gaussians is not None else None, type(m.nocs_head), type(m.pose_head))
    G, N, P, C, T = GaussianDecoder, NOCSHead, PoseHead, CoupledLEGAU, ThreePoseHeads
    cases = [  # Config overrides, the switches that count, the class, its (decoder, NOCS head, pose head)
        (dict(), [], LEGAU, (G, N, P)),
        (dict(nocs_from_field=True), ["nocs_from_field"], C, (G, SecondPassNOCSHead, P)),
        (dict(nocs_second_pass=True), ["nocs_second_pass"], C, (G, SecondPassNOCSHead, P)),
        (dict(use_field=False, nocs_second_pass=True), ["nocs_second_pass"], C, (None, SecondPassNOCSHead, P)),
        (dict(pose_reads_field=True), ["pose_reads_field"], C, (G, N, FieldPoseHead)),
        (dict(observed_planes=False), [], LEGAU, (G, N, P)),
        (dict(field_from_points=True, observed_planes=False), ["field_from_points"], C, (PointsDecoder, N, P)),
        (dict(nocs_from_field=True, pose_reads_field=True, field_from_points=True, observed_planes=False),
         ["nocs_from_field", "pose_reads_field", "field_from_points"], C, (PointsDecoder, SecondPassNOCSHead, FieldPoseHead)),
        (dict(pose_heads="three"), ["pose_heads"], C, (G, N, T)),
        (dict(nocs_confidence=True), ["nocs_confidence"], C, (G, N, P)),
        (dict(use_field=False, pose_heads="three", nocs_confidence=True), ["pose_heads", "nocs_confidence"], C,
         (None, N, T)),
        (dict(pose_reads_field=True, pose_heads="three"), ["pose_reads_field", "pose_heads"], C,
         (G, N, FieldThreePoseHeads)),
        # without the field there is nothing to write the points into: the 5,000-step no-field checkpoint has it on
        (dict(use_field=False, field_from_points=True), [], LEGAU, (None, N, P)),
    ]  # fmt: skip
    for kw, switches, cls, want in cases:
        cfg = make_cfg(**kw)
        m = build(cfg)
        assert variant_switches(cfg) == switches and type(m) is cls and parts(m) == want, kw
        conf = getattr(m, "nocs_confidence", None)
        assert isinstance(conf, NOCSConfidence) if cfg.nocs_confidence else conf is None, kw
        if cfg.nocs_confidence:  # built last, under the prefix train.OWN_CLIP names
            assert list(m.state_dict())[-len(m.nocs_confidence.state_dict()) :] == [
                "nocs_confidence." + k for k in m.nocs_confidence.state_dict()
            ]
        if cls is CoupledLEGAU:
            with pytest.raises(ValueError, match="a variant; build it with variants.build_model"):
                LEGAU(cfg)


def test_the_plain_model_has_none_of_the_variant_parts():
    m = build(make_cfg())
    names = [n for n, _ in m.named_modules()] + list(m.state_dict()) + [n for n, _ in m.named_buffers()]
    for part in ("second", "from_field", "field_mix", "read_centres", "points_context"):
        assert not [n for n in names if part in n.split(".")], part
    assert not hasattr(m.gaussians, "from_points") and not hasattr(m.nocs_head, "correct")
    assert not hasattr(m.pose_head, "FIELD_READ") and not hasattr(m, "nocs_confidence")
    assert not [n for n in names if n.split(".")[-1] in ("out_R", "out_t", "out_s")]
    assert m(make_batch(2)).nocs_log_b is None  # the field stays, for estimators.py and train.py
    assert list(inspect.signature(PoseHead.forward).parameters) == ["self", "tokens", "interp", "nocs", "points"]
    assert list(inspect.signature(GaussianDecoder.forward).parameters) == ["self", "plane_tokens", "base_colour",
                                                                           "points"]  # fmt: skip
    src = (ROOT / "legau_min" / "model.py").read_text()
    assert not [w for w in VARIANT_NAMES if w in src], [w for w in VARIANT_NAMES if w in src]


def test_with_every_switch_off_the_coupled_model_computes_what_legau_does():
    """CoupledLEGAU.heads and decoder_inputs repeat LEGAU's with the variants' branches: built with no switch on, it must give
    the same weights, the same outputs and the same gradients, to the bit (field rows and the gradient scale on)."""
    cfg = make_cfg()
    b = make_batch(3)
    res = []
    for cls in (LEGAU, CoupledLEGAU):
        torch.manual_seed(0)
        m = cls(cfg).train()
        out = m(b, field_rows=2, field_grad_scale=0.1)
        loss = out.nocs.square().sum() + out.rot6d.sum() + out.translation.sum() + out.size.sum()
        loss = loss + out.means.sum() + out.opacities.sum() + out.colors.sum() + out.features.sum()
        loss.backward()
        res.append((m, out))
    (m0, o0), (m1, o1) = res
    assert list(m0.state_dict()) == list(m1.state_dict())
    for k in ("nocs", "rot6d", "rotation", "translation", "size", "local_tokens", "plane_tokens", "means", "quats",
              "scales", "opacities", "colors", "features"):  # fmt: skip
        assert torch.equal(getattr(o0, k), getattr(o1, k)), k
    assert o0.nocs_log_b is None and o1.nocs_log_b is None
    assert o0.extras.keys() == o1.extras.keys() == {"base_colour", "field_points"}  # observed_planes, on
    for (n, p), (_, q) in zip(m0.named_parameters(), m1.named_parameters()):
        assert (p.grad is None) == (q.grad is None) and (p.grad is None or torch.equal(p.grad, q.grad)), n


def test_a_variant_checkpoint_loads_as_its_variant(tmp_path):
    from legau_min.checkpoints import load_checkpoint, save_checkpoint

    b = make_batch(2)
    for name, on in VARIANT_SWITCHES.items():
        m = build(make_cfg(**{name: on, **({"observed_planes": False} if name == "field_from_points" else {})}), seed=1)
        for p in m.parameters():  # off the zero-initialised last layers, so the variant's path shows in the outputs
            if p.requires_grad:
                p.data.add_(0.01 * torch.randn_like(p))
        save_checkpoint(tmp_path / f"{name}.pt", m, step=0)
        loaded, _ = load_checkpoint(tmp_path / f"{name}.pt")
        assert type(loaded) is CoupledLEGAU and getattr(loaded.cfg, name) == on
        with torch.no_grad():
            o0, o1 = m(b), loaded(b)
        assert torch.equal(o0.nocs, o1.nocs) and torch.equal(o0.rot6d, o1.rot6d) and torch.equal(o0.means, o1.means)
        assert (o0.nocs_log_b is None) == (name != "nocs_confidence")
        assert o0.nocs_log_b is None or torch.equal(o0.nocs_log_b, o1.nocs_log_b)


# --- what each variant computes (moved from test_model.py) -------------------------------------------


@pytest.mark.parametrize(
    "kw",
    [dict(nocs_from_field=True), dict(pose_reads_field=True), dict(nocs_second_pass=True),
     dict(use_field=False, nocs_second_pass=True), dict(field_from_points=True, observed_planes=False), dict(pose_heads="three"),
     dict(pose_reads_field=True, pose_heads="three")],
)  # fmt: skip
def test_variants_build_and_backpropagate(kw):
    assert_builds_and_backpropagates(build(make_cfg(**kw)).train())


def test_couplings_start_as_the_model_without_them_and_read_the_field_where_they_say():
    """nocs_from_field and pose_reads_field: untrained (zero last layers) they give exactly the outputs of the
    model without them (the same weights); once their last layers move, the NOCS correction reads the decoded
    planes at the first estimate (checked against a bilinear read by hand), the pose head at the 4^3 centres of
    the cube (checked against `sample_triplane` there), and the NOCS and pose losses reach the decoder's plane
    stage, which without a coupling only the field's own losses reach."""
    b = make_batch(2)
    base = build(make_cfg())
    ref = base(b)
    for kw in (dict(nocs_from_field=True), dict(pose_reads_field=True), dict(nocs_second_pass=True)):
        m = build(make_cfg(**kw), seed=1)
        missing, unexpected = m.load_state_dict(base.state_dict(), strict=False)
        assert not unexpected and missing and all(k.startswith(("nocs_head.second", "pose_head.")) for k in missing)
        out = m(b)
        for k in ("nocs", "rot6d", "translation", "size", "means", "opacities"):
            assert torch.equal(getattr(out, k), getattr(ref, k)), (kw, k)

    def second_pass_model(**kw):  # its second pass moved off zero; -> model, output, tokens, refined sequence
        m = build(make_cfg(**kw), seed=2)
        torch.nn.init.normal_(m.nocs_head.second[-1].weight, std=0.1)
        t = m.tokens(b)
        x = t.sequence
        for blk in m.blocks:
            x = blk(x, t.n_groups, t.text_tokens, t.text_vec)
        return m, m(b), t, m.norm(x)

    # the NOCS correction, by hand: bilinear reads of the three decoded planes at the first estimate
    m, out, t, x = second_pass_model(nocs_from_field=True)
    first = out.extras["nocs_first"]
    M, R = m.cfg.n_local, m.cfg.plane_res
    planes = m.gaussians.planes(x[:, : 3 * M].view(2, 3, R, R, -1))  # (B, 3, R', R', C_F)
    point_tokens = t.interp @ x[:, -M:]
    for n in (0, 17, 511):
        q = (first[1, n] - 0.5).tolist()
        f = sum(bilinear_by_hand(planes[1, p].permute(2, 0, 1), q[a], q[c]) for p, (a, c) in
                enumerate(((0, 1), (0, 2), (1, 2))))  # fmt: skip
        feat = torch.cat([point_tokens[1, n], t.point_feats[1, n], f])
        want = first[1, n] + m.nocs_head.second(feat[None])[0]
        assert torch.allclose(out.nocs[1, n], want, atol=1e-5)
    # the control's second pass reads the first estimate itself
    m, out, t, x = second_pass_model(nocs_second_pass=True)
    first = out.extras["nocs_first"]
    point_tokens = t.interp @ x[:, -M:]
    want = first + m.nocs_head.second(torch.cat([point_tokens, t.point_feats, first - 0.5], -1))
    assert torch.allclose(out.nocs, want, atol=1e-5)
    # the pose head's read positions: the grid read equals grid_sample at the 64 centres
    m = build(make_cfg(pose_reads_field=True), seed=3)
    ph = m.pose_head
    field = torch.randn(2, 3, 8, 8, m.cfg.plane_channels)
    W = ph.read_weights
    got = sample_triplane_grid(field, (W, W, W)).flatten(1, 3)
    want = sample_triplane(field.permute(0, 1, 4, 2, 3), ph.read_centres.expand(2, -1, -1))
    assert ph.read_centres.shape == (64, 3) and torch.allclose(got, want, atol=1e-5)
    # the heads' losses reach the decoder's plane stage only through a coupling
    for kw, reached in ((dict(), False), (dict(nocs_from_field=True), True), (dict(pose_reads_field=True), True),
                        (dict(nocs_second_pass=True), False)):  # fmt: skip
        m = build(make_cfg(**kw), seed=4).train()
        for mod in (getattr(m.nocs_head, "second", None), getattr(m.pose_head, "field_mix", None)):
            if mod is not None:
                torch.nn.init.normal_(mod[-1].weight if isinstance(mod, torch.nn.Sequential) else mod.weight, std=0.1)
        out = m(b, field_rows=0)
        (out.nocs.square().mean() + out.rot6d.square().mean() + out.size.sum()).backward()
        g = m.gaussians.to_planes[1].weight.grad
        assert (g is not None and float(g.abs().sum()) > 0) == reached, kw


def test_field_from_points_writes_the_points_where_their_nocs_says():
    """The decoder's planes gain, before eq. 2 reads them, the points' projected features spread by a 3 x 3
    convolution: rebuilt by hand from the output's field_points (the NOCS minus 0.5 and the points' features), the
    Gaussians come out the same, and other point features give other Gaussians."""
    b = make_batch(2)
    m = build(make_cfg(field_from_points=True, observed_planes=False), seed=5)
    with torch.no_grad():
        out = m(b)
        xyz, feats = out.extras["field_points"]
        assert torch.equal(xyz, out.nocs - 0.5) and feats.shape == (2, m.cfg.n_points, 2 * m.cfg.width + 3)
        dec = m.gaussians
        planes = dec.planes(out.plane_tokens)
        obs = project_to_planes(xyz, dec.from_points(feats), planes.shape[2])[0]
        obs = torch.nn.functional.conv2d(obs.flatten(0, 1).permute(0, 3, 1, 2), dec.points_context.weight,
                                         dec.points_context.bias, padding=1).permute(0, 2, 3, 1)  # fmt: skip
        again = dec.attributes(planes + obs.reshape(planes.shape), out.extras["base_colour"])
        assert torch.allclose(again["features"], out.features, atol=1e-6)  # the zero-initialised rows: constant
        moved = dec(out.plane_tokens, out.extras["base_colour"], (xyz, feats + 1.0))
        assert (moved["features"] - out.features).abs().max() > 1e-4
    with pytest.raises(ValueError, match="needs points"):
        dec(out.plane_tokens)


def test_project_to_planes_is_a_scatter_mean_by_a_loop_and_reads_back_where_sample_triplane_reads():
    """Each texel holds the mean of the points that fall in it (a loop over the points), on the texel layout that
    sample_triplane reads: a constant feature projected alone into each plane is read back at the point itself."""
    g = torch.Generator().manual_seed(2)
    B, N, D, R = 2, 50, 3, 4
    xyz = torch.rand(B, N, 3, generator=g, dtype=torch.float64) - 0.5
    f = torch.randn(B, N, D, generator=g, dtype=torch.float64)
    P, count = project_to_planes(xyz, f, R)
    for b in range(B):
        for p, (a, c) in enumerate(PLANE_AXES):
            acc: dict = {}
            for n in range(N):
                i, j = (min(int((xyz[b, n, ax] + 0.5) * R), R - 1) for ax in (a, c))
                acc.setdefault((j, i), []).append(f[b, n])
            for j in range(R):
                for i in range(R):
                    want = torch.stack(acc[(j, i)]).mean(0) if (j, i) in acc else torch.zeros(D, dtype=f.dtype)
                    assert torch.allclose(P[b, p, j, i], want)
                    assert count[b, p, j, i] == len(acc.get((j, i), []))
    one = torch.tensor([[[0.2, -0.4, 0.0]]], dtype=torch.float64)  # at a texel centre of R = 5 on every axis
    P1 = project_to_planes(one, torch.ones(1, 1, 1, dtype=torch.float64), 5)[0]  # (1, 3, 5, 5, 1)
    read = sample_triplane(P1.permute(0, 1, 4, 2, 3), one)  # the three planes' values at the point, summed
    assert torch.allclose(read, torch.full((1, 1, 1), 3.0, dtype=torch.float64))


def _write():
    """Rewrite variant_fingerprints.json from this code (only for a change meant to move the numbers)."""
    from legau_min.encoder import load_feature_pca, load_image_encoder
    from legau_min.losses import LossWeights
    from legau_min.train import TrainConfig, TrainData

    enc, pca = load_image_encoder(), load_feature_pca()
    data_rel = "data_samples/legau_samples"
    data = TrainData(ROOT / data_rel, "train", enc, pca, cache=False)
    tc = TrainConfig(config="tiny", data=str(ROOT / data_rel), steps=3, batch_size=2, render_objects=1,
                     field_samples=2, weights=LossWeights(means_without_colour=False), progress=False,
                     threads=1)  # fmt: skip
    tc_d = asdict(tc)
    weights = tc_d.pop("weights")
    for k in ("model", "out", "data"):
        tc_d.pop(k)
    old = json.loads(FINGERPRINTS.read_text())
    out = {"about": old["about"], "torch": torch.__version__, "data": data_rel, "train_config": tc_d,
           "weights": weights, "arms": {}}  # fmt: skip
    study = LossWeights(pose_length=0.2, rotation_form="angle")  # the front-pose study's recipe
    for name, kw in ARMS.items():
        cfg = Config.tiny(**{"feature_dim": pca.out_dim, "pose_heads": "one", "nocs_confidence": False,
                             "observed_planes": False, **kw})  # fmt: skip
        own = name in STUDY_WEIGHTS
        fp = fingerprint(cfg, replace(tc, weights=study) if own else tc, data)
        fp.pop("class")
        if own:
            fp["weights"] = asdict(study)
        out["arms"][name] = fp
    FINGERPRINTS.write_text(json.dumps(out, separators=(",", ":")) + "\n")


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    _write()
