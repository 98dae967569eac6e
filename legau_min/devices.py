"""Which device a command runs on: `--device auto|cpu|cuda`, and the few helpers that care about it.

Everything else in legau_min follows its tensors: the model is moved with `.to(device)`, the trainer moves each
batch to the model's device, and the losses and the splatter create their tensors where their inputs are.
Checkpoints are always read to the CPU first (files.read_tagged loads with map_location="cpu") and then moved,
so a model trained on a GPU evaluates on a CPU and the reverse, and the file never names a device.

Under torchrun each process has its own GPU: `cuda` means `cuda:LOCAL_RANK` (distributed.py sets it).
"""

from __future__ import annotations

import os
import time

import torch

from .errors import BadInput

DEVICES = ("auto", "cpu", "cuda")
THREAD_CAP = 4
"""The most torch threads a command takes by default. Measured on 2 cores (data_samples/results/step_cost.md): a
training step is 1.2-1.5 times faster on 2 threads than on 1. Beyond 2 it is not measured; the model's matrices
are small (4,096 x 64 at batch 16), so 4 is a cautious cap, not a measured optimum."""


def default_threads() -> int:
    """The torch threads train, eval and predict use when --threads is not given: the cores this process may run on
    (os.sched_getaffinity, which a container or `taskset` limits; os.cpu_count where that is missing), at most
    THREAD_CAP. Studies that run several trainings side by side pass --threads 1 (ablate does): two processes
    with two threads each on two cores oversubscribe them (each thread pool waits on the other's). Under torchrun the cores are shared
    by the processes of this machine (LOCAL_WORLD_SIZE)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        cores = os.cpu_count() or 1
    return max(1, min(cores // max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1"))), THREAD_CAP))


def use_threads(n: int | None) -> int:
    """torch.set_num_threads(n), or default_threads() when n is None (the --threads option not given); returns it.
    A count below 1 is a BadInput naming --threads."""
    n = default_threads() if n is None else n
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise BadInput(f"--threads must be an integer >= 1, got {n!r}")
    torch.set_num_threads(n)
    return n


def add_threads_arg(ap) -> None:
    """The `--threads` option of train, eval and predict: default_threads() when not given."""
    ap.add_argument("--threads", type=int, default=None,
                    help=f"torch threads (default: this machine's cores, at most {THREAD_CAP}: {default_threads()} "
                         "here; use 1 for runs side by side)")  # fmt: skip


def cuda_available() -> bool:
    """torch.cuda.is_available(), as one function the tests can replace."""
    return torch.cuda.is_available()


def resolve_device(name: str = "auto") -> torch.device:
    """`auto` | `cpu` | `cuda` (or `cuda:N`) -> a torch.device; `auto` is CUDA when available.

    Under torchrun a plain `cuda` is this process's GPU, cuda:LOCAL_RANK. A clear error (BadInput) when CUDA is
    asked for and there is none: a CPU-only torch build (`+cpu` in its version) or no visible GPU.
    """
    name = str(name).strip().lower()
    base = name.split(":")[0]
    if base not in DEVICES or (base != "cuda" and ":" in name):
        raise BadInput(f"--device must be one of {', '.join(DEVICES)} (or cuda:N), got {name!r}")
    if base == "auto":
        base = "cuda" if cuda_available() else "cpu"
    if base == "cpu":
        return torch.device("cpu")
    if not cuda_available():
        why = (
            f"this torch ({torch.__version__}) is a CPU-only build; install a CUDA build (README, "
            "'Installing torch'; data_samples/results/paper_scale.md)"
            if torch.version.cuda is None
            else "no GPU is visible (check nvidia-smi and CUDA_VISIBLE_DEVICES)"
        )
        raise BadInput(f"--device {name}: CUDA is not available: {why}; or use --device cpu")
    if ":" in name:
        index = int(name.split(":")[1]) if name.split(":")[1].isdigit() else -1
    else:
        index = int(os.environ.get("LOCAL_RANK", "0"))
    if not 0 <= index < torch.cuda.device_count():
        raise BadInput(f"--device {name}: no GPU {index}; this machine has {torch.cuda.device_count()}")
    return torch.device("cuda", index)


def add_device_arg(ap, default: str = "auto") -> None:
    """The `--device` option, the same on every command that runs the model."""
    ap.add_argument(
        "--device",
        default=default,
        help="auto (CUDA when available), cpu or cuda (under torchrun: this process's GPU); default %(default)s",
    )


def describe(device: torch.device) -> str:
    """`cpu` or `cuda:0 (NVIDIA H100 80GB HBM3)`: what the first log line says."""
    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    return str(device)


def synchronize(device: torch.device) -> None:
    """Wait for the device's queued work (CUDA runs asynchronously: a timer must not stop before the kernels)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timer(device: torch.device) -> float:
    """time.perf_counter() after the device's queued work is done."""
    synchronize(device)
    return time.perf_counter()


def reset_peak_memory(device: torch.device) -> None:
    """Start counting the peak GPU memory anew (nothing on a CPU)."""
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def peak_memory_bytes(device: torch.device) -> int | None:
    """The most GPU memory torch's allocator held since the last reset, in bytes (None on a CPU)."""
    if device.type == "cuda":
        return int(torch.cuda.max_memory_allocated(device))
    return None


def module_device(module) -> torch.device:
    """The device of a module's first parameter (or buffer); CPU for a module without either, or for a
    stand-in that is not an nn.Module (the tests' oracles)."""
    if isinstance(module, torch.nn.Module):
        for t in module.parameters():
            return t.device
        for t in module.buffers():
            return t.device
    return torch.device("cpu")


def batch_to(batch, device: torch.device):
    """A batch (data.Batch, or any object whose attributes are tensors, e.g. a SimpleNamespace) on `device`.

    Returns the batch itself when it is there already (the CPU path copies nothing).
    """
    tensors = [v for v in vars(batch).values() if isinstance(v, torch.Tensor)]
    if all(t.device == device for t in tensors):
        return batch
    if hasattr(batch, "to"):
        return batch.to(device)
    moved = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in vars(batch).items()}
    return type(batch)(**moved)


def outputs_to_cpu(out):
    """A model output (model.LEGAUOutput, or any object whose attributes are tensors) with every tensor on the CPU,
    for numpy. An output that is there already is returned as it is."""
    import dataclasses

    items = vars(out)
    if all(v.device.type == "cpu" for v in items.values() if isinstance(v, torch.Tensor)):
        return out
    moved = {k: (v.detach().cpu() if isinstance(v, torch.Tensor) else v) for k, v in items.items()}
    return dataclasses.replace(out, **moved) if dataclasses.is_dataclass(out) else type(out)(**moved)
