"""`python -m legau_min schedule-length`: how long to train, from runs of the shipped recipe at several lengths.

Each length N is its own run with its own schedule (warm-up, then cosine decay to `min_lr_ratio` at step N), with
and without the field. The runs live in one folder, RUNS/ARM_N (ARM `full` or `no_field`):

    python -m legau_min train --config small --data data/legau_small --out RUNS/full_10000 --steps 10000 \\
        --threads 1 --val-every 500
    python -m legau_min train ... --out RUNS/no_field_10000 --steps 10000 --model '{"use_field": false}'
    python -m legau_min eval --checkpoint RUNS/full_10000/last.pt --data data/legau_small --split val \\
        --json RUNS/full_10000/eval_val.json

A run trained elsewhere (the 5,000-step runs: data_samples/legau_small_5000.pt, legau_small_nofield_5000.pt) is
adopted by a file RUNS/ARM_N/checkpoint.txt that holds its path, beside its eval_val.json. This command reads every run folder,
checks that each checkpoint is what its folder says (N steps, the arm's model, one recipe), and writes
OUT/NAME.json, NAME.md and NAME.png:

    {"runs": {"full": {"2500": {val metrics}, ...}, "no_field": {...}}, "chosen": N or null, ...}

The val metrics are eval's on the whole val split (576 samples of 48 held-out shapes); the curves in the figure are
the runs' own validations during training (240 of those samples every 500 steps). The chosen length is, per arm,
the shortest N at which doubling the length gains less than 1.5 points of val 5deg2cm (GAIN), or the longest
planned length (MAX_LENGTH) if none does; both checkpoints ship at one length, so `chosen` is the larger of the
two arms' choices (MAX_LENGTH once either arm chose it). While a length it needs is missing, an arm's choice is
null. One seed per length: two seeds of one recipe differ by about 2 points, so a gain near 1.5 points is a coin
toss; the page says so.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from .errors import ArgumentParser, BadInput
from .files import atomic_write
from .losses import ADDED_WEIGHTS, FIELD_WEIGHTS

ARMS = {"full": {}, "no_field": {"use_field": False}}
"""Each arm's model overrides (train --model): the shipped recipe with and without the field."""
GAIN = 0.015
"""Doubling the length must gain at least this much val 5deg2cm (1.5 points) to be worth it."""
MAX_LENGTH = 20000
"""The longest length the study plans: the choice when every doubling still gains."""
VAL_KEYS = ("5deg2cm", "10deg5cm", "IoU75", "VUS@5deg2cm", "rot_deg_mean", "trans_cm_mean")
FRONTS = ("camera", "laptop", "mug (handle visible)")
"""The categories whose 5deg2cm is reported on its own: the ones with a front (and the mug whose handle shows)."""
FIELD_ONLY = ("render_objects", "render_views")
"""RECIPE_KEYS that a model without a field never reads (not compared for a no_field run)."""
RECIPE_KEYS = ("config", "batch_size", "lr", "weight_decay", "warmup", "min_lr_ratio", "grad_clip",
               "clip_per_branch", "seed", "render_objects", "render_views")  # fmt: skip
"""The training settings every run of the study must share, with every loss weight both runs record (the steps
differ by design; threads, validation and checkpoint cadence do not change the trajectory)."""


def find_runs(runs: Path) -> dict[str, dict[int, Path]]:
    """{arm: {N: folder}} for every folder RUNS/ARM_N; anything else in RUNS is left alone."""
    found: dict[str, dict[int, Path]] = {arm: {} for arm in ARMS}
    for f in sorted(Path(runs).iterdir()):
        m = re.fullmatch(r"(full|no_field)_(\d+)", f.name)
        if m and f.is_dir():
            found[m.group(1)][int(m.group(2))] = f
    return found


def run_checkpoint(folder: Path) -> Path:
    """The run's checkpoint: checkpoint.txt's path (an adopted run) or last.pt."""
    named = folder / "checkpoint.txt"
    path = Path(named.read_text().strip()) if named.exists() else folder / "last.pt"
    if not path.exists():
        raise BadInput(f"{folder}: no checkpoint ({path} is missing); train it with `train --out {folder}` or name "
                       "one in checkpoint.txt")  # fmt: skip
    return path


def read_run(folder: Path, arm: str, n: int) -> dict:
    """One run's val metrics, its training-time val curve, its wall time and recipe, after checking that its
    checkpoint ran N steps of the arm's model."""
    from .checkpoints import ADDED_SWITCHES, read_checkpoint
    from .model import FIELD_CONFIG
    from .runs import val_records

    ckpt = run_checkpoint(folder)
    blob = read_checkpoint(ckpt)
    tc = blob.get("train_config") or {}
    if blob["step"] != n or tc.get("steps") != n:
        raise BadInput(f"{folder}: its checkpoint {ckpt} stopped at step {blob['step']} of a {tc.get('steps')}-step "
                       f"schedule, not {n}; finish it with `train --resume --out {folder}`")  # fmt: skip
    model = {**ADDED_SWITCHES, **blob["model_config"]}  # the model it trained (a switch added later: off then)
    if model["use_field"] != ARMS[arm].get("use_field", True):
        raise BadInput(f"{folder}: its model has use_field={model['use_field']}, not the arm {arm}'s "
                       f"{json.dumps(ARMS[arm])}")  # fmt: skip
    ev = folder / "eval_val.json"
    if not ev.exists():
        raise BadInput(f"{folder}: no eval_val.json; write it with `python -m legau_min eval --checkpoint {ckpt} "
                       f"--data DATA --split val --json {ev}`")  # fmt: skip
    res = json.loads(ev.read_text())
    step = (res.get("meta") or {}).get("step")
    if step != n or "val" not in (res.get("meta") or {}).get("data", ""):
        raise BadInput(f"{ev}: scores step {step} on {res.get('meta', {}).get('data')}, not this run's step {n} on "
                       "a val split")  # fmt: skip
    val = {k: res["overall"][k] for k in VAL_KEYS}
    val.update({f"5deg2cm {c}": res["per_category"][c]["5deg2cm"] for c in FRONTS if c in res["per_category"]})
    val["n"] = res["overall"]["n"]
    curve = [[e["step"], e["metrics"]["5deg2cm"]] for e in val_records(folder, blob)]  # an adopted file: its train_log
    recipe = {k: tc.get(k) for k in RECIPE_KEYS}
    weights = {**ADDED_WEIGHTS, **(tc.get("weights") or {})}  # a file older than a weight trained with its old value
    if arm == "no_field":  # what only the field reads cannot change a no-field run
        weights = {k: v for k, v in weights.items() if k not in FIELD_WEIGHTS}
        recipe.update(dict.fromkeys(FIELD_ONLY))
    recipe.update({f"weights.{k}": v for k, v in weights.items()})
    skip = ("mean_sizes", "use_field", *(FIELD_CONFIG if arm == "no_field" else ()))  # the arm; the data's sizes
    recipe.update({f"model.{k}": v for k, v in model.items() if k not in skip})
    return {"val": val, "curve": curve, "elapsed_s": blob.get("elapsed_s"), "checkpoint": str(ckpt),
            "recipe": recipe}  # fmt: skip


def choose(scores: dict[int, float]) -> int | None:
    """The shortest length N whose doubling 2N gains less than GAIN; MAX_LENGTH when every doubling up to it gains;
    None while the answer needs a length that is missing. scores: {N: val 5deg2cm}."""
    for n in sorted(scores):
        if 2 * n not in scores:
            return MAX_LENGTH if n >= MAX_LENGTH else None
        if scores[2 * n] - scores[n] < GAIN:
            return n
    return None


def combine(per_arm: dict[str, int | None]) -> int | None:
    """The study's length from the arms' choices (`choose`'s): the larger, since both checkpoints ship at one
    length. MAX_LENGTH as soon as one arm chose it, whatever the other's pending runs give (nothing is larger);
    otherwise None while an arm's choice is pending."""
    if MAX_LENGTH in per_arm.values():
        return MAX_LENGTH
    return None if None in per_arm.values() or not per_arm else max(per_arm.values())


def summarize(runs: Path) -> dict:
    """Read every run of RUNS and choose the length (see the module docstring)."""
    found = find_runs(runs)
    if not any(found.values()):
        raise BadInput(f"{runs}: no run folders named full_N or no_field_N")
    table = {arm: {n: read_run(f, arm, n) for n, f in sorted(by_n.items())} for arm, by_n in found.items()}
    recipes = {(arm, n): r["recipe"] for arm, by_n in table.items() for n, r in by_n.items()}
    firsts = [next(iter(recipes.items()))]  # the first run, and the first of each arm (for what only the field reads)
    firsts += [next((k, r) for k, r in recipes.items() if k[0] == arm) for arm in table if table[arm]]
    for key, rec in recipes.items():
        for first in firsts:
            # a key one run lacks (what only the field reads, in a no-field run) is not compared
            diff = [k for k in rec if rec[k] is not None and first[1].get(k) is not None and rec[k] != first[1][k]]
            if diff:
                raise BadInput(f"{key[0]}_{key[1]} and {first[0][0]}_{first[0][1]} differ in {', '.join(diff)}: "
                               "one recipe per study")  # fmt: skip
    per_arm = {arm: choose({n: r["val"]["5deg2cm"] for n, r in by_n.items()}) for arm, by_n in table.items() if by_n}
    chosen = combine(per_arm)
    return {
        "runs": {arm: {str(n): r["val"] for n, r in by_n.items()} for arm, by_n in table.items()},
        "chosen": chosen,
        "chosen_per_arm": per_arm,
        "rule": f"the shortest length at which doubling gains less than {100 * GAIN:.1f} points of val 5deg2cm, "
        f"or {MAX_LENGTH} if none does; the larger of the two arms' choices",
        "curves": {arm: {str(n): r["curve"] for n, r in by_n.items()} for arm, by_n in table.items()},
        "elapsed_s": {arm: {str(n): r["elapsed_s"] for n, r in by_n.items()} for arm, by_n in table.items()},
        "checkpoints": {arm: {str(n): r["checkpoint"] for n, r in by_n.items()} for arm, by_n in table.items()},
    }


PAGE_HEAD = """# How long to train: the length study

*Written by `python -m legau_min schedule-length --runs {runs}` (legau_min/schedule_study.py, whose docstring has
the commands of every run). Do not edit: run it again.*

The shipped recipe, with the field (`full`) and without it (`no_field`), trained at several lengths, each with its
own schedule (100 warm-up steps, cosine decay to 5 % of the peak rate at the last step), one seed (0), identical
batches at equal steps, one thread per run. Scored by `eval` on the whole val split (576 samples of 48 held-out
shapes; percentages); the training time is the run's own (`elapsed_s`, the steps alone), which depends on what
ran beside it: compare lengths by their steps, not by it. The figure (`schedule_length.png`) draws the runs' own
validations during training (240 of the val samples every 500 steps).

One seed per length: two seeds of one recipe differ by about 2 points of 5deg2cm, so a gain near the 1.5-point bar
is not a measurement of the plateau, only of this seed.

"""


def format_page(s: dict) -> str:
    """The markdown table of the summary: one row per arm and length, the gain of each doubling."""
    lines = ["| arm | steps | 5deg2cm | gain of doubling | 10deg5cm | IoU75 | VUS@5deg2cm | camera | laptop | "
             "mug (handle visible) | rotation (deg) | translation (cm) | training time |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    pc = lambda x: "-" if x is None else f"{100 * x:.1f}"  # noqa: E731
    for arm, by_n in s["runs"].items():
        for n, v in by_n.items():
            nxt = by_n.get(str(2 * int(n)))
            gain = "-" if nxt is None else f"{100 * (nxt['5deg2cm'] - v['5deg2cm']):+.1f}"
            t = s["elapsed_s"][arm][n]
            fr = [pc(v.get(f"5deg2cm {c}")) for c in FRONTS]
            lines.append(f"| {arm} | {int(n):,} | {pc(v['5deg2cm'])} | {gain} | {pc(v['10deg5cm'])} | "
                         f"{pc(v['IoU75'])} | {pc(v['VUS@5deg2cm'])} | {' | '.join(fr)} | {v['rot_deg_mean']:.2f} | "
                         f"{v['trans_cm_mean']:.2f} | {'-' if t is None else f'{t / 60:.0f} min'} |")  # fmt: skip
    choice = ", ".join(f"{arm}: {'pending' if c is None else f'{c:,}'}" for arm, c in s["chosen_per_arm"].items())
    chosen = "pending (a length it needs is not trained yet)" if s["chosen"] is None else f"{s['chosen']:,} steps"
    if s["chosen"] is not None and None in s["chosen_per_arm"].values():
        chosen += " (the longest planned: the other arm's pending runs cannot make it longer)"
    page = "\n".join(lines) + f"\n\nRule: {s['rule']}. Per arm: {choice}. **Chosen: {chosen}.**\n"
    pairs = [(n, v, s["runs"].get("no_field", {}).get(str(2 * int(n)))) for n, v in s["runs"].get("full", {}).items()]
    pairs = [(n, v, w) for n, v, w in pairs if w is not None]
    if pairs:  # about equal training compute: a field step costs 2.1-2.6 no-field steps (step_cost.md)
        page += ("\nAt about equal training compute (a field step costs 2.1 to 2.6 no-field steps: step_cost.md, "
                 "`bench-train --compare`, so no_field at twice the steps costs less compute than full; the time "
                 "column above does not show it, since it depends on what ran beside each run), val "
                 "5deg2cm:\n\n| full, steps | full | no_field, twice the steps | no_field | no_field - full |\n"
                 "|---|---|---|---|---|\n")  # fmt: skip
        for n, v, w in pairs:
            page += (f"| {int(n):,} | {pc(v['5deg2cm'])} | {2 * int(n):,} | {pc(w['5deg2cm'])} | "
                     f"{100 * (w['5deg2cm'] - v['5deg2cm']):+.1f} |\n")  # fmt: skip
    return page


def plot(s: dict, path: Path) -> None:
    """Every run's val 5deg2cm during training (240 val samples every 500 steps), on one figure."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure  # a bare Figure: no pyplot, no backend switch

    fig = Figure(figsize=(6.4, 3.6), dpi=100)
    ax = fig.subplots()
    lengths = sorted({int(n) for by_n in s["curves"].values() for n in by_n})
    colours = {n: colormaps["viridis"](i / max(1, len(lengths) - 1)) for i, n in enumerate(lengths)}
    for arm, style in (("full", "-"), ("no_field", "--")):
        for n, curve in s["curves"].get(arm, {}).items():
            if curve:
                x, y = zip(*curve)
                mark = "o" if len(x) == 1 else None  # a run validated only at its end: one point
                label = f"{arm}, {int(n):,} steps"
                ax.plot(x, [100 * v for v in y], style, marker=mark, color=colours[int(n)], label=label)
    ax.set_xlabel("step")
    ax.set_ylabel("val 5deg2cm (%), 240 samples")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    with atomic_write(path) as f:
        fig.savefig(f, format="png")


def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m legau_min schedule-length", description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", required=True, help="the study's folder of runs RUNS/ARM_N (module docstring)")
    ap.add_argument("--out", default="data_samples/results", help="where NAME.json, .md, .png go")
    ap.add_argument("--name", default="schedule_length", help="file name stem (default %(default)s)")
    a = ap.parse_args(argv)
    if not Path(a.runs).is_dir():
        raise BadInput(f"--runs {a.runs}: no such folder")
    s = summarize(Path(a.runs))
    out = Path(a.out)
    with atomic_write(out / f"{a.name}.json", "w") as f:
        json.dump(s, f, indent=1)
    page = format_page(s)
    with atomic_write(out / f"{a.name}.md", "w") as f:
        f.write(PAGE_HEAD.format(runs=a.runs) + page)
    plot(s, out / f"{a.name}.png")
    print(page)
    return 0
