"""The machinery around a training run, so that `train.py`'s loop reads as data, model, optimiser, loop,
validation, save (nanoGPT's order). Everything here is bookkeeping; nothing here changes what is learned.

- the run folder: `hold_folder` claims it (a folder holding a run is refused unless resuming or overwriting),
  locks it (files.folder_lock) and opens the DDP session (distributed.py) for the whole call;
- `Run`: one call of `train` on that folder: resuming from last.pt exactly, the JSON-lines log, the progress bar,
  the warning when a field empties, the time budget (`--max-minutes`), Ctrl-C and SIGTERM (a checkpoint is
  saved), the DDP wrapping, last.pt and best.pt, the curves PNG;
- `export_model`: the shipped checkpoint, without the optimiser state, with its training log inside.

Files a run writes (RUN_FILES): last.pt (every `ckpt_every` steps and at the end), best.pt (the best validation so
far; kept for inspection, never shipped: picking it would select on the held-out split), log.jsonl (one record
per logged step, validation and warning), curves.png.
"""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from . import distributed
from .checkpoints import load_checkpoint, read_checkpoint, save_checkpoint
from .errors import BadFile, BadInput, MissingFile, UserError
from .files import atomic_write, folder_lock

RUN_FILES = ("last.pt", "best.pt", "log.jsonl", "curves.png")
"""What a run writes into its folder: a folder holding any of them holds a run."""
NOT_SHOWN = ("lr", "grad_norm", "grad_norm_field")  # log fields the progress bar leaves out


# --- the run folder ---------------------------------------------------------------------------------------


def claim_run_folder(out: Path, resume: bool, overwrite: bool) -> None:
    """Make `out` ready for a new run: refuse (UserError) if it holds one, unless resuming or overwriting.

    overwrite removes the old run's files first, so no stale best.pt or log survives beside the new run.
    """
    if resume:
        return
    present = [name for name in RUN_FILES if (out / name).exists()]
    if present and not overwrite:
        raise UserError(f"{out} already holds a run ({', '.join(present)}): continue it with --resume, replace it "
                        "with --overwrite, or choose another --out")  # fmt: skip
    for name in present:
        (out / name).unlink()


@contextlib.contextmanager
def hold_folder(out: Path, device: str, resume: bool, overwrite: bool, batch_size: int, render_objects: int):
    """`with hold_folder(...) as (ranks, device):` the DDP session (one process outside torchrun), the folder's
    lock (rank 0) and its claim, for the whole block. The other ranks read the folder only once rank 0 holds and
    has cleaned it; every rank leaves once rank 0 has written its files."""
    with distributed.session(device) as (ranks, dev):
        distributed.check_divisible(batch_size, render_objects, ranks.world)
        with folder_lock(out) if ranks.main else contextlib.nullcontext():
            if ranks.main:
                claim_run_folder(out, resume, overwrite)
            ranks.barrier()
            yield ranks, dev
            ranks.barrier()


class _Interrupt:
    """Turns SIGTERM into KeyboardInterrupt while training, so `kill PID` saves a checkpoint like Ctrl-C."""

    def __enter__(self):
        self.old = signal.getsignal(signal.SIGTERM)
        try:
            signal.signal(signal.SIGTERM, self._raise)
        except ValueError:  # not the main thread
            self.old = None
        return self

    @staticmethod
    def _raise(signum, frame):
        raise KeyboardInterrupt

    def __exit__(self, *exc):
        if self.old is not None:
            signal.signal(signal.SIGTERM, self.old)
        return False


def silent(*args, **kw) -> None:
    """The `log` of ranks other than 0."""


# --- the log ----------------------------------------------------------------------------------------------


def append_jsonl(path: Path, rec: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(rec) + "\n")


def read_log(path) -> list[dict]:
    """The records of a run's log.jsonl (a half-written last line, from a kill, is skipped)."""
    out = []
    p = Path(path)
    if p.exists():
        for line in p.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                pass
    return out


def val_records(folder: Path | str, blob: dict, origins: Iterable[Path | str] = ()) -> list[dict]:
    """A run's validations during training, [{"kind": "val", "step", "metrics", ...}, ...] by step: the records of
    the first log that exists of FOLDER/log.jsonl and `origins` (the log.jsonl of the folder an adopted run came
    from), else those its checkpoint `blob` carries (an exported file's train_log). A step logged twice (a resume
    after a kill repeats the steps since the last save) counts once, the later record; steps past the
    checkpoint's (validations the kill's lost steps made) are dropped."""
    logs = [Path(folder) / "log.jsonl", *map(Path, origins)]
    log = next((read_log(f) for f in logs if f.exists()), None) or blob.get("train_log") or []
    by_step = {e["step"]: e for e in log if e.get("kind") == "val" and e["step"] <= blob["step"]}
    return [by_step[k] for k in sorted(by_step)]


def plot_training_curves(log: list[dict], path) -> None:
    """Loss terms (log scale) and validation metrics against the step, written atomically to `path` (PNG).

    Drawn on a bare `matplotlib.figure.Figure`: no pyplot, no backend switch, so training inside a notebook leaves
    the notebook's own figures alone.
    """
    from matplotlib.figure import Figure

    train = [r for r in log if r.get("kind") == "train"]
    val = [r for r in log if r.get("kind") == "val"]
    fig = Figure(figsize=(9, 3.2))
    axes = fig.subplots(1, 2)
    if train:
        steps = [r["step"] for r in train]
        for k in ["total", "nocs", "rot", "trans", "size", "rgb_l1", "rgb_ssim", "depth", "feature", "mask"]:
            if k in train[0]:
                axes[0].plot(steps, [r[k] for r in train], label=k, lw=1)
        axes[0].set_yscale("log")
        axes[0].legend(fontsize=6, ncol=2)
    axes[0].set_xlabel("step")
    axes[0].set_title("training losses", fontsize=9)
    if val:
        steps = [r["step"] for r in val]
        for k in ["5deg2cm", "10deg5cm", "IoU75", "IoU50"]:
            axes[1].plot(steps, [r["metrics"][k] for r in val], marker="o", ms=3, label=k)
        axes[1].set_ylim(0, 1)
        axes[1].legend(fontsize=7)
    axes[1].set_xlabel("step")
    axes[1].set_title("held-out validation (head pose)", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    with atomic_write(path) as f:
        fig.savefig(f, format="png", dpi=80)


def val_score(m: dict) -> float:
    """The number best.pt maximises: the mean of 5deg2cm, 10deg5cm and IoU75 (head pose, held-out)."""
    return float(np.mean([m["5deg2cm"], m["10deg5cm"], m["IoU75"]]))


# --- one call of train --------------------------------------------------------------------------------------


class Run:
    """The bookkeeping of one `train` call on a held run folder.

    Reading order for the loop: `start` (a fresh run) or `resume` (last.pt, exactly), `wrap` (DDP), `signals`
    (Ctrl-C, SIGTERM), then per step `after_step` and `should_stop`, `checkpoint`, `validate`; `finish`.
    step: the number of steps done; elapsed: training seconds over every call (validation excluded); session:
    training seconds of this call (what `--max-minutes` limits).
    """

    def __init__(self, tc, ranks, log, val, validate_fn, warmup: int):
        from tqdm.auto import tqdm

        self.tc, self.ranks, self.log, self.val, self.validate_fn, self.warmup = (
            tc,
            ranks,
            log,
            val,
            validate_fn,
            warmup,
        )
        self.out = Path(tc.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.last, self.best, self.log_path = self.out / "last.pt", self.out / "best.pt", self.out / "log.jsonl"
        self.step, self.elapsed, self.session, self.best_score = 0, 0.0, 0.0, -1.0
        self.interrupted = self.budget_stop = self.ever_opaque = False
        self.metrics, self.warned_at, self.model, self.opt, self._signals = None, [], None, None, None
        self._tqdm = tqdm

    def start(self, model, opt) -> None:
        """A new run: a log of a previous one in this folder (overwrite) goes."""
        self.model, self.opt = model, opt
        if self.log_path.exists() and self.ranks.main:
            self.log_path.unlink()

    def resume(self, cfg, device, make_opt) -> tuple:
        """Continue from last.pt exactly: its weights, optimiser state, step, training time and best score, and
        the log cut back to its step. Returns (model, optimiser)."""
        last, out, tc = self.last, self.out, self.tc
        if not last.exists():
            if self.log_path.exists():  # killed before its first checkpoint: nothing to continue from
                raise MissingFile(f"--resume: {out} holds a run that stopped before its first checkpoint (step "
                                  f"{tc.ckpt_every}), so there is nothing to continue; start it again with --overwrite")  # fmt: skip
            raise MissingFile(f"--resume: no {last} to resume from; drop --resume to start a new run")
        model, blob = load_checkpoint(last, expect_config=cfg)
        theirs = (blob.get("train_config") or {}).get("data")
        if theirs is not None and Path(theirs).resolve() != Path(tc.data).resolve():
            raise BadInput(f"--resume: {last} was trained on --data {theirs}, not {tc.data}; resume with its own "
                           "--data, or start a new run in another --out")  # fmt: skip
        model = model.to(device)
        opt = make_opt(model)
        if blob.get("optimizer") is None:
            raise BadFile(f"{last} has no optimiser state (an exported model?): cannot resume exactly")
        opt.load_state_dict(blob["optimizer"])  # the state moves to the parameters' device
        self.step, self.elapsed, self.best_score = (
            blob["step"],
            blob.get("elapsed_s", 0.0),
            blob.get("best_score", -1.0),
        )
        if self.ranks.main:
            kept = [r for r in read_log(self.log_path) if r.get("step", 0) <= self.step]
            with atomic_write(self.log_path, "w") as f:
                f.write("".join(json.dumps(r) + "\n" for r in kept))
        self.log(f"resumed {last} at step {self.step}")
        self.model, self.opt = model, opt
        return model, opt

    def wrap(self, model, device, frozen=()):
        """The network the steps run: the model itself, or under DDP its wrapper. DDP's reducer waits for every
        trainable parameter's gradient; modules that get none (`frozen`: the Gaussian decoder when nothing is
        rendered) are frozen there, as one process leaves them."""
        return distributed.wrap(model, self.ranks, device, unused=frozen)

    @contextlib.contextmanager
    def signals(self):
        """One process: SIGTERM raises KeyboardInterrupt at once. Under DDP a signal only sets a flag that the
        ranks OR together after each step, so that all stop at the same step (distributed.StopSignals)."""
        self.bar = self._tqdm(total=self.tc.steps, initial=self.step, disable=not (self.tc.progress and self.ranks.main),
                              dynamic_ncols=True, file=sys.stdout)  # fmt: skip
        self._t_prev = time.perf_counter()
        with distributed.StopSignals() if self.ranks.enabled else _Interrupt() as s:
            self._signals = s
            try:
                yield self
            except KeyboardInterrupt:
                self.interrupted = True
                self.log(f"\ninterrupted at step {self.step}: saving {self.last}")
        self.bar.close()

    def after_step(self, res: dict) -> None:
        """Count the step and its time; log it, advance the bar, warn when a field has emptied."""
        tc, step = self.tc, self.step + 1
        self.step = step
        now = time.perf_counter()
        self.elapsed += now - self._t_prev
        self.session += now - self._t_prev
        self._t_prev = now
        if (step % tc.log_every == 0 or step == tc.steps) and self.ranks.main:
            append_jsonl(self.log_path, {"kind": "train", "step": step, "elapsed_s": round(self.elapsed, 2), **res})
            self.bar.set_postfix({k: f"{v:.3g}" for k, v in res.items() if k not in NOT_SHOWN}, refresh=False)
        self.bar.update(1)
        self.ever_opaque = self.ever_opaque or res["opaque_min"] > 0
        # the field starts transparent (opacity 0.1): an empty field is a collapse once it had opaque
        # Gaussians, or when none has appeared 50 steps after the warm-up
        collapsed = res["opaque_min"] == 0 and (self.ever_opaque or step >= self.warmup + 50)
        if collapsed and (not self.warned_at or step - self.warned_at[-1] >= 100):
            self.warned_at.append(step)
            msg = (f"warning: step {step}: a sample of the batch has no Gaussian with opacity >= 0.5: the field "
                   "is collapsing (check LossWeights.mask and the learning rate)")  # fmt: skip
            self.log(msg)
            if self.ranks.main:
                append_jsonl(self.log_path, {"kind": "warning", "step": step, "message": msg})

    def should_stop(self) -> bool:
        """True when this call's time budget is spent (save, validate and export as at the end); under DDP every
        rank decides at the same step, and a signal on any rank raises KeyboardInterrupt on all."""
        tc = self.tc
        over_budget = bool(tc.max_minutes and self.session > 60 * tc.max_minutes and self.step < tc.steps)
        if self.ranks.enabled:
            signalled, over_budget = self.ranks.any(self._signals.requested, over_budget)
            if signalled:
                raise KeyboardInterrupt
        self.budget_stop = over_budget
        return over_budget

    def save(self, path) -> None:
        if self.ranks.main:  # the bare model: its keys carry no DDP "module." prefix
            save_checkpoint(path, self.model, self.step, self.tc, optimizer=self.opt, elapsed_s=self.elapsed,
                            best_score=self.best_score)  # fmt: skip

    def checkpoint(self) -> None:
        """last.pt every `ckpt_every` steps."""
        if self.step % self.tc.ckpt_every == 0:
            self.save(self.last)

    def validate(self) -> dict | None:
        """Score the held-out samples (rank 0), log them, keep best.pt; the time it takes is not training time."""
        if self.val is None or self.tc.val_samples <= 0:
            return None
        self.model.eval()
        m = self.validate_fn(self.model, self.val, self.tc.val_samples)
        self.model.train()
        append_jsonl(self.log_path, {"kind": "val", "step": self.step, "metrics": m})
        self.log(
            f"step {self.step}: val 5deg2cm {m['5deg2cm']:.3f} 10deg5cm {m['10deg5cm']:.3f} IoU75 {m['IoU75']:.3f}"
        )
        if val_score(m) > self.best_score:
            self.best_score = val_score(m)
            self.save(self.best)
        self.metrics = m
        self._t_prev = time.perf_counter()
        return m

    def finish(self) -> dict:
        """Save last.pt, validate (unless interrupted), draw the curves; returns train's result."""
        tc, step = self.tc, self.step
        if self.budget_stop:
            self.log(f"\nstopped at the time budget ({tc.max_minutes} min of this call) at step {step} of {tc.steps}; "
                     "--resume continues")  # fmt: skip
        self.save(self.last)
        if not self.interrupted:
            self.validate()
        if self.ranks.main:
            plot_training_curves(read_log(self.log_path), self.out / "curves.png")
        what = "interrupted" if self.interrupted else "stopped at the time budget" if self.budget_stop else "done"
        self.log(f"{what}: step {step}, {self.elapsed:.0f} s of training; wrote {self.last}, {self.out / 'curves.png'}")
        return {"step": step, "elapsed_s": self.elapsed, "last": str(self.last), "interrupted": self.interrupted,
                "budget_stop": self.budget_stop, "val": self.metrics, "model": self.model}  # fmt: skip


# --- the shipped file ----------------------------------------------------------------------------------------


def export_model(src, dst) -> None:
    """Copy a checkpoint without its optimiser state (what ships as data_samples/legau_small.pt).

    The run's training history (the records of log.jsonl beside `src`, up to the checkpoint's step) travels
    with it as the key "train_log", so a shipped model's curves can be redrawn without its run folder.
    """
    blob = read_checkpoint(src)
    blob["optimizer"] = None
    log = [r for r in read_log(Path(src).parent / "log.jsonl") if r.get("step", 0) <= blob["step"]]
    blob["train_log"] = log
    path = Path(dst)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as f:
        torch.save(blob, f)
