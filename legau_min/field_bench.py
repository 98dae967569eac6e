"""`python -m legau_min bench-field`: what a field on the Gaussian grid can reach, and why its anchor term is stuck.

Two measurements that need no training:
- `grid_floors`: the two perfect fields of the 16^3 grid, per category. Every cell the true surface passes through
  (`losses.surface_cells`) holds one Gaussian, (a) at the cell's centre, (b) at the centroid of the surface inside
  the cell. Each is scored as the model's field is (metrics.chamfer_l1 to the instance's own surface, and to the next
  instance of the category in the split, `evaluate.other_instances`): (a) is the best a field can do without
  sub-cell positions, (b) what it reaches with them.
- `anchor_diagnosis`: the anchor term (losses.shape_losses: the L1 from each shell Gaussian's mean to the centroid of
  the surface in its cell) of a trained checkpoint on a split, against three references on the same cells: every
  offset at zero (the cell centres), the category's template (each cell's mean centroid offset over the training
  instances that occupy it: the best a decoder that cannot tell instances apart can do), and the decoder's own
  offset rows fitted to one sample (200 Adam steps, everything else frozen: whether the tanh bound, the gradient
  scale or the L1's form stop it from reaching the centroids when it is told which instance it sees).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from .categories import CATEGORY_NAMES
from .errors import ArgumentParser
from .evaluate import other_instances
from .losses import surface_cells
from .metrics import chamfer_l1


def grid_centres(grid: tuple) -> torch.Tensor:
    """(K, 3) float64 centres of the cells of `grid` (gx, gy, gz) in the canonical cube, x slowest, z fastest: the
    order of `losses.surface_cells` and of the decoder's Gaussians (model.GaussianDecoder.centres)."""
    axes = [(torch.arange(n, dtype=torch.float64) + 0.5) / n - 0.5 for n in grid]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).view(-1, 3)


def floor_points(surface: np.ndarray, grid: tuple, at: str) -> np.ndarray:
    """(k, 3) the perfect field of one surface (P, 3) on `grid`: one point per cell the surface passes through,
    at the cell's centre (at="centre") or at the centroid of the surface points inside it (at="centroid")."""
    if at not in ("centre", "centroid"):
        raise ValueError(f"floor_points: at must be 'centre' or 'centroid', got {at!r}")
    occupied, centroid = surface_cells(torch.as_tensor(surface, dtype=torch.float64)[None], grid)
    return (centroid[0] if at == "centroid" else grid_centres(grid))[occupied[0]].numpy()


def grid_floors(instances: dict, grid: tuple = (16, 16, 16)) -> dict:
    """{category: {"n", "centre_own", "centre_other", "centre_ratio", "centroid_own", "centroid_other",
    "centroid_ratio"}} over a split's instances (instances.npz: category_id (I,), surface (I, P, 3)).

    *_own: mean Chamfer-L1 of the perfect field to its own surface; *_other: to the next instance of the category
    (None with one instance); *_ratio: own / other of the means, as evaluate reports the model's field.
    """
    cats, surf = np.asarray(instances["category_id"]), np.asarray(instances["surface"])
    other = other_instances(cats)
    out = {}
    for c in np.unique(cats):
        ids = np.flatnonzero(cats == c)
        row = {"n": len(ids)}
        for at in ("centre", "centroid"):
            own, oth = [], []
            for i in ids:
                pts = floor_points(surf[i], grid, at)
                own.append(float(chamfer_l1(pts, surf[i])))
                if other[i] >= 0:
                    oth.append(float(chamfer_l1(pts, surf[other[i]])))
            row[f"{at}_own"] = float(np.mean(own))
            row[f"{at}_other"] = float(np.mean(oth)) if oth else None
            row[f"{at}_ratio"] = row[f"{at}_own"] / row[f"{at}_other"] if oth else None
        out[CATEGORY_NAMES[int(c)]] = row
    return out


def format_floors(floors: dict) -> str:
    """Markdown table of `grid_floors`."""
    f = lambda v, d: "none" if v is None else f"{v:.{d}f}"  # noqa: E731
    lines = ["| category | instances | centres: own | other | own / other | centroids: own | other | own / other |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, r in floors.items():
        lines.append(f"| {name} | {r['n']} | {f(r['centre_own'], 4)} | {f(r['centre_other'], 4)} | "
                     f"{f(r['centre_ratio'], 2)} | {f(r['centroid_own'], 4)} | {f(r['centroid_other'], 4)} | "
                     f"{f(r['centroid_ratio'], 2)} |")  # fmt: skip
    return "\n".join(lines)


def template_offsets(train_instances: dict, grid: tuple) -> dict[int, tuple[torch.Tensor, torch.Tensor]]:
    """{category id: (offset (K, 3), count (K,))}: each cell's mean (centroid - centre) over the training instances
    whose surface passes through it, and how many do; the category's template of sub-cell positions."""
    cats, surf = np.asarray(train_instances["category_id"]), train_instances["surface"]
    centres, out = grid_centres(grid), {}
    for c in np.unique(cats):
        total, count = torch.zeros_like(centres), torch.zeros(len(centres), dtype=torch.float64)
        for i in np.flatnonzero(cats == c):
            occ, cen = surface_cells(torch.as_tensor(np.asarray(surf[i]), dtype=torch.float64)[None], grid)
            total += torch.where(occ[0, :, None], cen[0] - centres, 0)
            count += occ[0]
        out[int(c)] = (total / count.clamp_min(1)[:, None], count)
    return out


def _anchor(means: torch.Tensor, occupied: torch.Tensor, centroid: torch.Tensor) -> float:
    """The anchor term's value (losses.shape_losses) for one set of means, as a float."""
    return float((means - centroid).abs().sum(-1)[occupied].mean())


def anchor_diagnosis(model, ds, train_instances: dict, n_samples: int = 96, fit_steps: int = 200) -> dict:
    """The anchor L1 of the model's Gaussians on `n_samples` evenly spaced samples of `ds`, with its references.

    Returns {"learned", "zero", "template", "fit_one", "fit_one_zero", "fit_one_start"}: the anchor L1 (canonical
    units) of the decoded means; of the cell centres; of the centres moved by the category's template offsets
    (`template_offsets`, the cells no training instance occupies left at their centre); and, for the first sample,
    the anchor after fitting the decoder's three offset output rows (weights and biases, on the hidden features the
    decoder computed for that sample) to it for `fit_steps` Adam steps (lr 1e-2) with everything else frozen,
    against that sample's zero-offset and starting values.
    """
    grid = model.cfg.gaussian_grid
    idx = np.unique(np.linspace(0, len(ds) - 1, n_samples).round().astype(np.int64))
    template = template_offsets(train_instances, grid)
    dec = model.gaussians
    vals = {"learned": [], "zero": [], "template": []}
    surf = ds.instances["surface"]
    for i in range(0, len(idx), 16):
        b = ds.batch(idx[i : i + 16])
        s = torch.as_tensor(np.asarray(surf[b.instance_id.numpy()]), dtype=torch.float32)
        with torch.no_grad():
            out = model(b)
        occ, cen = surface_cells(s, grid)
        for j in range(len(b)):
            off, _ = template[int(b.category_id[j])]
            vals["learned"].append(_anchor(out.means[j], occ[j], cen[j]))
            vals["zero"].append(_anchor(dec.centres, occ[j], cen[j]))
            vals["template"].append(_anchor(dec.centres + off.float(), occ[j], cen[j]))
    res = {k: float(np.mean(v)) for k, v in vals.items()}
    b = ds.batch(idx[:1])
    s = torch.as_tensor(np.asarray(surf[b.instance_id.numpy()]), dtype=torch.float32)
    occ, cen = surface_cells(s, grid)
    seen = {}
    hook = dec.act.register_forward_hook(lambda m, i, o: seen.setdefault("h", o.detach()))
    try:
        with torch.no_grad():
            out = model(b)
    finally:
        hook.remove()
    h = seen["h"]  # (1, K, hidden): what the decoder's output layer reads for this sample
    w = dec.out.weight[:3].detach().clone().requires_grad_(True)  # the offset rows: raw = h w^T + b
    bias = dec.out.bias[:3].detach().clone().requires_grad_(True)
    bound = model.cfg.offset_cells * dec.cell

    def means():  # the decoder's own means from the fitted rows (model.GaussianDecoder.attributes)
        return dec.centres + torch.tanh(h @ w.T + bias) * bound

    res["fit_one_start"] = _anchor(out.means[0], occ[0], cen[0])
    res["fit_one_zero"] = _anchor(dec.centres, occ[0], cen[0])
    opt = torch.optim.Adam([w, bias], lr=1e-2)
    for _ in range(fit_steps):
        loss = (means() - cen).abs().sum(-1)[occ].mean()  # the anchor term of losses.shape_losses
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        res["fit_one"] = _anchor(means()[0], occ[0], cen[0])
    return res


def offset_gradients(model, data, tc, steps=range(4000, 4004)) -> dict[str, float]:
    """{term: mean norm of its weighted gradient on the decoder's three offset output rows (weights and biases)}, over
    the training batches of `steps` (train.step_choices, the trainer's loss_terms and factors): which terms move the
    Gaussians' means, and how hard, where Adam scales every row's step by its total gradient."""
    from .losses import term_factors
    from .train import loss_terms, step_choices

    model.train()
    factors, dec, acc = term_factors(tc.weights), model.gaussians, {}
    for step in steps:
        idx, views = step_choices(step, tc, len(data), data.targets.shape[1])
        b, feats, targets = data.batch(idx)
        terms = loss_terms(model, b, feats, targets, views, tc)
        for k, v in terms.items():
            g = torch.autograd.grad(
                factors[k] * v, [dec.out.weight, dec.out.bias], retain_graph=True, allow_unused=True
            )
            if g[0] is not None:
                acc.setdefault(k, []).append(float(torch.cat([g[0][:3].flatten(), g[1][:3]]).norm()))
    model.eval()
    return {k: float(np.mean(v)) for k, v in acc.items()}


def main(argv=None) -> int:
    ap = ArgumentParser(prog="python -m legau_min bench-field", description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="data/t", help="dataset root (default data/t)")
    ap.add_argument("--split", default="test", help="the split whose instances are scored (default test)")
    ap.add_argument("--train-data", default="data/legau_small",
                    help="dataset whose train split gives the template offsets (default data/legau_small)")  # fmt: skip
    ap.add_argument("--checkpoint", default=None, help="also run the anchor diagnosis of this checkpoint")
    ap.add_argument("--samples", type=int, default=96, help="samples of the anchor diagnosis (default 96)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    from .data import LegauDataset

    ds = LegauDataset(a.data, a.split)
    t0 = time.perf_counter()
    grid = (16, 16, 16)
    print(f"perfect fields on the {grid} grid, {ds.root} {a.split} ({len(ds.instances['category_id'])} instances):")
    print(format_floors(grid_floors(ds.instances, grid)))
    print(f"({time.perf_counter() - t0:.1f} s)")
    if a.checkpoint:
        from .checkpoints import load_checkpoint

        model, blob = load_checkpoint(a.checkpoint)
        if not model.cfg.use_field:
            print(f"{a.checkpoint}: no field, no anchor diagnosis")
            return 0
        train = LegauDataset(a.train_data, "train").instances
        r = anchor_diagnosis(model, ds, train, a.samples)
        print(f"anchor L1 (canonical units) of {a.checkpoint} on {a.samples} samples of {a.split}: learned offsets "
              f"{r['learned']:.4f}, every offset zero {r['zero']:.4f}, the category's template offsets "
              f"{r['template']:.4f}; one sample's offset rows fitted to it: {r['fit_one_start']:.4f} -> "
              f"{r['fit_one']:.4f} (zero offsets {r['fit_one_zero']:.4f})")  # fmt: skip
        from .encoder import load_feature_pca
        from .train import TrainConfig, TrainData

        data = TrainData(a.train_data, "train", model.image_encoder, load_feature_pca(model.cfg.image_encoder))
        from .losses import ADDED_WEIGHTS, LossWeights

        saved = (blob.get("train_config") or {}).get("weights") or {}  # the loss weights the checkpoint trained with
        tc = TrainConfig(data=a.train_data, weights=LossWeights(**{**ADDED_WEIGHTS, **saved}))
        g = offset_gradients(model, data, tc)
        print("gradient norm on the decoder's offset rows, per weighted term (training batches of steps 4000-4003): "
              + ", ".join(f"{k} {v:.3f}" for k, v in sorted(g.items(), key=lambda kv: -kv[1])))  # fmt: skip
    return 0
