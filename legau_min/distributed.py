"""Data-parallel training on several processes: PyTorch's DistributedDataParallel, launched by torchrun.

    torchrun --nproc_per_node 2 -m legau_min train --config tiny --batch-size 16 ...

Nothing here schedules or communicates by itself: torchrun starts the processes and sets RANK, WORLD_SIZE,
LOCAL_RANK and the rendezvous address; torch.distributed (gloo on a CPU, NCCL on GPUs) moves the numbers; DDP
averages the gradients during backward. This file holds the few decisions that make N processes equal one:

- `Ranks` and `session`: who am I (rank, world size, backend, device); the process group is set up from
  torchrun's environment, or taken as the caller made it (the tests spawn processes with a file:// init).
- `shard_step`: each step's seeded choice of samples and views (train.step_choices, from np.random.default_rng
  ([seed, step])) is the same on every rank; rank r keeps its contiguous 1/N of the rendered samples and of the
  others. The global batch never depends on N, so a run stopped at any N resumes at any other N.
- `mean_denominator` (called by losses._masked_mean): a mean over masked pixels divides by the count summed over
  ranks, so the N per-rank losses, averaged by DDP, are the one-process loss. Plain means need nothing: every
  rank holds the same number of samples, views and pixels (which is why the batch and render_objects must
  divide by N).
- `combine`: the logged terms are the mean of the ranks' terms (the masked ones included, see above), so the
  log shows the one-process numbers.
- `StopSignals` and `Ranks.any`: a time budget, SIGTERM or Ctrl-C stops every rank at the same step (an
  all_reduce'd flag), so no rank waits forever in the next collective.
- `Ranks.rank0_first`: caches are built by rank 0, then read by the others, behind a barrier.
- `strip_module_prefix` and `unwrap`: only the bare module's state dict is saved; a file saved from a DDP
  wrapper (keys "module.xxx") loads in one process too.

Only rank 0 writes (checkpoints, log, curves, progress bar); train.py asks `Ranks.main`.
"""

from __future__ import annotations

import inspect
import os
import signal
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta

import numpy as np
import torch
import torch.distributed as dist

from .errors import BadInput

TIMEOUT = timedelta(minutes=30)  # a collective waits this long for a slow rank (rank 0 validating, say)


@dataclass
class Ranks:
    """This process's place in the job: rank, world size, backend, and whether it set the process group up."""

    rank: int = 0
    world: int = 1
    backend: str | None = None  # "gloo" | "nccl"; None in one process
    owns_group: bool = False  # session() called init_process_group, so it destroys the group at the end

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        """Rank 0: the one process that writes files and prints."""
        return self.rank == 0

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def rank0_first(self, make):
        """make() on rank 0, then on the others: a cache make() writes is then read, not built N times."""
        if self.main:
            result = make()
            self.barrier()
        else:
            self.barrier()
            result = make()
        return result

    def any(self, *flags: bool) -> tuple[bool, ...]:
        """Each flag OR-ed over the ranks (one all_reduce with MAX): a decision every rank then takes together."""
        if not self.enabled:
            return tuple(bool(f) for f in flags)
        t = torch.tensor([float(f) for f in flags], device=_collective_device())
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return tuple(bool(v) for v in t.tolist())


def env_world_size() -> int:
    """WORLD_SIZE as torchrun sets it (1 when not launched by torchrun)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def _collective_device() -> torch.device:
    """NCCL reduces CUDA tensors only; gloo CPU tensors."""
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


@contextmanager
def session(device_name: str = "auto"):
    """`with session("auto") as (ranks, device):` the job's ranks and this process's device, for one training run.

    - A process group made by the caller (dist.is_initialized()) is used as it is.
    - Launched by torchrun (WORLD_SIZE > 1): init_process_group from the environment, NCCL when the device is
      CUDA (each process on cuda:LOCAL_RANK), gloo on a CPU; destroyed at the end.
    - Otherwise one process, no group.
    """
    from .devices import resolve_device

    device = resolve_device(device_name)
    owns = False
    if not dist.is_initialized() and env_world_size() > 1:
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo", timeout=TIMEOUT)
        owns = True
    if dist.is_initialized():
        ranks = Ranks(dist.get_rank(), dist.get_world_size(), str(dist.get_backend()), owns)
    else:
        ranks = Ranks()
    try:
        yield ranks, device
    finally:
        if owns:
            dist.destroy_process_group()


# --- the model -----------------------------------------------------------------------------------------


def wrap(model: torch.nn.Module, ranks: Ranks, device: torch.device, unused: tuple = ()):
    """The model DDP trains (the model itself in one process).

    The buffers are not synchronised in the forward pass: they are constants (grid centres, mean sizes,
    interpolation weights), identical on every rank; there is no BatchNorm to keep in step.
    unused: names of top-level modules that no loss reaches (train.py: the Gaussian decoder when nothing is
    rendered). Their parameters get no gradient, for which DDP's reducer would wait and fail at the next step;
    find_unused_parameters does not help (it only skips what the forward outputs do not reach, and the Gaussians
    are outputs), and a static graph gave other gradients than one process. So they are frozen here
    (requires_grad False, which DDP skips): exactly what one process does with them, since AdamW skips a
    parameter whose gradient is None.
    """
    if not ranks.enabled:
        return model
    for name, module in model.named_children():
        if name in unused:
            module.requires_grad_(False)
    ddp = torch.nn.parallel.DistributedDataParallel
    ids = [device.index] if device.type == "cuda" else None
    # torch >= 2.13 names the option forward_sync_buffers (broadcast_buffers warns there)
    no_sync = (
        "forward_sync_buffers" if "forward_sync_buffers" in inspect.signature(ddp).parameters else "broadcast_buffers"
    )
    return ddp(model, device_ids=ids, **{no_sync: False})


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The bare module inside a DDP wrapper (the model itself otherwise)."""
    return model.module if isinstance(model, torch.nn.parallel.DistributedDataParallel) else model


def ranks_of_group() -> Ranks:
    """The ranks of the current process group (one process when there is none)."""
    if dist.is_initialized():
        return Ranks(dist.get_rank(), dist.get_world_size(), str(dist.get_backend()))
    return Ranks()


def ranks_of(model: torch.nn.Module) -> Ranks:
    """The job a model trains in: the process group's ranks if it is DDP-wrapped, else one process."""
    if isinstance(model, torch.nn.parallel.DistributedDataParallel):
        return ranks_of_group()
    return Ranks()


def strip_module_prefix(state_dict: dict) -> dict:
    """A state dict saved from a DDP wrapper (every key "module.xxx") -> the bare module's keys ("xxx").

    A dict without the prefix is returned as it is; one with the prefix on only some keys too (it is not
    DDP's, and load_state_dict will then name the keys that do not fit).
    """
    if state_dict and all(k.startswith("module.") for k in state_dict):
        return {k[len("module.") :]: v for k, v in state_dict.items()}
    return state_dict


# --- the batch -----------------------------------------------------------------------------------------


def _nearest_multiples(n: int, world: int) -> str:
    lower, upper = (n // world) * world, (n // world + 1) * world
    return f"{lower} or {upper}" if lower > 0 else f"{upper}"


def check_divisible(batch_size: int, render_objects: int, world: int) -> None:
    """A clear error unless the batch and the rendered samples split evenly over `world` ranks.

    Every rank must hold the same number of samples and of rendered views: DDP averages the ranks' gradients
    with equal weights, which equals the big batch's gradient only for equal shares.
    """
    if world <= 1:
        return
    if batch_size % world:
        raise BadInput(
            f"--batch-size {batch_size} does not divide by the world size {world} (each process takes an equal "
            f"share of every step's batch): use --batch-size {_nearest_multiples(batch_size, world)}"
        )
    if render_objects % world:
        raise BadInput(
            f"--render-objects {render_objects} does not divide by the world size {world} (each process renders "
            f"an equal share): use --render-objects {_nearest_multiples(render_objects, world)}"
        )


def shard_step(
    idx: np.ndarray, views: np.ndarray, ranks: Ranks, n_field: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """This rank's share of one step's choice: idx (B,) samples, the first S of them rendered from views (S, Vr),
    the first n_field of them (S <= n_field <= B; None: S) with their Gaussians decoded.

    Rank r takes the r-th contiguous 1/N of the S rendered samples (with their views), then the r-th 1/N of the
    n_field - S other decoded ones, then the r-th 1/N of the rest: its own rendered and decoded samples stay
    first, as train.loss_terms expects. The union over the ranks of each of the three parts is that part of the
    whole batch, each sample once. Returns (idx (B/N,), views (S/N, Vr)).
    """
    if not ranks.enabled:
        return idx, views
    B, S, N, r = len(idx), len(views), ranks.world, ranks.rank
    F = S if n_field is None else n_field
    check_divisible(B, S, N)
    if (F - S) % N:
        raise BadInput(f"the {F - S} decoded samples beyond the rendered ones (--field-samples minus --render-objects) "
                       f"do not divide by the world size {N}: choose --field-samples so that they do")  # fmt: skip
    parts = [idx[:S], idx[S:F], idx[F:]]
    own = [p[r * (len(p) // N) : (r + 1) * (len(p) // N)] for p in parts]
    s = S // N
    return np.concatenate(own), views[r * s : (r + 1) * s]


# --- the losses ----------------------------------------------------------------------------------------

_SHARDED: Ranks | None = None  # set by `sharded_means` while a DDP step computes its losses


@contextmanager
def sharded_means(ranks: Ranks):
    """Within the block, masked means (losses._masked_mean) are normalised by the counts of all ranks."""
    global _SHARDED
    old, _SHARDED = _SHARDED, (ranks if ranks.enabled else None)
    try:
        yield
    finally:
        _SHARDED = old


def mean_denominator(count: torch.Tensor) -> torch.Tensor:
    """The denominator of a masked mean whose numerator is this rank's sum over its `count` masked entries.

    One process: max(count, 1). Inside `sharded_means` of N ranks: max(sum of the ranks' counts, 1) / N. Then
    rank r's loss is N sum_r / count_all, and DDP's average over the ranks, (1/N) sum_r N sum_r / count_all,
    is the mean over the whole batch's masked entries: exactly the one-process loss. (Dividing by the local
    count instead would weigh a pixel of a rank with few masked pixels more.) The count carries no gradient.
    """
    if _SHARDED is None:
        return count.clamp_min(1.0)
    total = count.detach().clone()
    dist.all_reduce(total)
    return total.clamp_min(1.0) / _SHARDED.world


def combine(res: dict, ranks: Ranks, minimum: tuple = ("opaque_min",)) -> dict:
    """The logged numbers of one step over all ranks: the mean of each (the one-process value, see
    `mean_denominator`), the minimum of those in `minimum`. One all_reduce per kind."""
    if not ranks.enabled:
        return res
    t = torch.tensor([float(v) for v in res.values()], dtype=torch.float64, device=_collective_device())
    total, least = t.clone(), t.clone()
    dist.all_reduce(total)
    dist.all_reduce(least, op=dist.ReduceOp.MIN)
    out = {}
    for i, (k, v) in enumerate(res.items()):
        x = float(least[i]) if k in minimum else float(total[i]) / ranks.world
        out[k] = int(x) if isinstance(v, int) else x
    return out


# --- stopping together ---------------------------------------------------------------------------------


class StopSignals:
    """`with StopSignals() as s:` SIGTERM and Ctrl-C (SIGINT) set s.requested instead of stopping the process.

    Under DDP a rank that left mid-step would leave the others waiting in the next collective; with the flag,
    every rank finishes its step, the flags are OR-ed (`Ranks.any`), and all stop at the same step. Later signals
    only keep the flag: Ctrl-C reaches torchrun and its workers together, and torchrun then sends the workers
    SIGTERM (and SIGKILL after its grace period, so a stuck run still ends).
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __enter__(self):
        self.requested, self.old = False, {}
        for s in self.SIGNALS:
            try:
                self.old[s] = signal.signal(s, self._handle)
            except ValueError:  # not the main thread: signals stay as they are
                pass
        return self

    def _handle(self, signum, frame):
        self.requested = True

    def __exit__(self, *exc):
        for s, old in self.old.items():
            signal.signal(s, old)
        return False
