"""`python -m legau_min bench-model`: parameters, step times, memory and a per-component profile of the model.

For each preset (tiny at batch 2, small at batch 16 by default) on a synthetic batch of the real shapes:
- parameters: trainable, and frozen (the image encoder);
- forward (inference, no_grad) and forward+backward (a training step without the optimiser) time per
  step: the median of `--steps` timed steps after two warm-up steps, as wall-clock time and as CPU time
  (process time summed over threads; on a shared machine wall time grows with other jobs, CPU time less);
- memory: the bytes the forward pass saves for backward (every distinct tensor storage handed to autograd,
  counted once: the activation memory of a training step), the parameter bytes, and the process's peak
  resident memory after the preset's runs (it includes the Python interpreter and torch: 222 MiB after `import torch, legau_min.model` alone);
- a profile: the median forward wall time of each component (module hooks), and the operators that take
  the most CPU time in one forward+backward step (torch.profiler).
The thread count is set with --threads (torch.set_num_threads) and printed with every figure.
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import time
from types import SimpleNamespace

import torch

from .devices import (
    add_device_arg,
    batch_to,
    default_threads,
    describe,
    peak_memory_bytes,
    reset_peak_memory,
    resolve_device,
    synchronize,
)
from .errors import ArgumentParser, check_int
from .files import atomic_write
from .model import LEGAU, Config
from .variants import build_model

DEFAULT_BATCH = {"tiny": 2, "small": 16, "paper": 1}


def synthetic_batch(cfg: Config, batch_size: int, image_size: int = 64, n_prompts: int = 4, seed: int = 0):
    """A batch with the real shapes (rgb, points about 0.6 m away and their pixels, ids, prompt embeddings)."""
    g = torch.Generator().manual_seed(seed)
    B, N, H = batch_size, cfg.n_points, image_size
    pts = torch.randn(B, N, 3, generator=g) * torch.tensor([0.05, 0.04, 0.02]) + torch.tensor([0.0, 0.0, 0.6])
    uv = (100.0 * pts[..., :2] / pts[..., 2:] + H / 2).clamp(0.5, H - 0.5)
    return SimpleNamespace(
        rgb=torch.rand(B, 3, H, H, generator=g),
        points=pts,
        uv=uv,
        category_id=torch.arange(B) % cfg.n_categories,
        text_emb=torch.nn.functional.normalize(torch.randn(B, n_prompts, cfg.text_dim, generator=g), dim=-1),
    )


def step_loss(out) -> torch.Tensor:
    """A scalar touching every output, so backward runs through every branch (its value means nothing)."""
    loss = out.nocs.square().mean() + out.rot6d.square().mean() + out.translation.sum() + out.size.sum()
    for name in ("means", "quats", "scales", "opacities", "colors", "features"):
        v = getattr(out, name)
        if v is not None:
            loss = loss + v.square().mean()
    return loss


def saved_bytes(model: LEGAU, batch) -> int:
    """Bytes of the distinct tensor storages the forward pass saves for backward."""
    seen: dict[int, int] = {}

    def pack(t):
        s = t.untyped_storage()
        seen[s.data_ptr()] = s.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = model(batch)
    step_loss(out).backward()
    model.zero_grad(set_to_none=True)
    return sum(seen.values())


def time_steps(fn, steps: int) -> tuple[float, float]:
    """Median wall and CPU seconds of fn() over `steps` calls, after two warm-up calls."""
    for _ in range(2):
        fn()
    wall, cpu = [], []
    for _ in range(steps):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def component_times(model: LEGAU, batch, steps: int) -> dict[str, float]:
    """Median forward wall seconds of each top-level component (and of the blocks together)."""
    parts = {"image encoder": model.image_encoder, "local embedding": model.local, "text embedding": model.text}
    parts.update({"triplane tokens": model.field, "Gaussian decoder": model.gaussians})
    parts.update({"NOCS head": model.nocs_head, "pose head": model.pose_head})
    parts.update({f"block {i}": b for i, b in enumerate(model.blocks)})
    times: dict[str, list[float]] = {k: [] for k, v in parts.items() if v is not None}
    handles = []
    for name, mod in parts.items():
        if mod is None:
            continue
        start = {}
        handles.append(mod.register_forward_pre_hook(lambda m, i, s=start: s.__setitem__("t", time.perf_counter())))
        handles.append(
            mod.register_forward_hook(lambda m, i, o, s=start, n=name: times[n].append(time.perf_counter() - s["t"]))
        )
    if model.field is not None:  # TriplaneField is used through .tokens(), not forward(): time that call
        orig = model.field.tokens

        def timed(B, orig=orig):
            t0 = time.perf_counter()
            r = orig(B)
            times["triplane tokens"].append(time.perf_counter() - t0)
            return r

        model.field.tokens = timed
    try:
        with torch.no_grad():
            for _ in range(steps + 1):
                model(batch)
    finally:
        for h in handles:
            h.remove()
        if model.field is not None:
            del model.field.tokens
    return {k: statistics.median(v[1:]) for k, v in times.items() if len(v) > 1}


def op_profile(model: LEGAU, batch, top: int = 10) -> list[tuple[str, float]]:
    """The `top` operators by self CPU time in one forward+backward step: (name, milliseconds)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        step_loss(model(batch)).backward()
    model.zero_grad(set_to_none=True)
    rows = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)[:top]
    return [(e.key, e.self_cpu_time_total / 1000) for e in rows]


def bench_preset(preset: str, batch_size: int, steps: int, image_encoder, profile_ops: bool,
                 device: torch.device | None = None) -> dict:  # fmt: skip
    """The figures of one preset. On CUDA the timed calls end with a synchronize (kernels run asynchronously),
    the peak GPU memory is reported, and the per-component and operator profiles (host-side timers) are skipped."""
    device = device or torch.device("cpu")
    cfg = getattr(Config, preset)(image_encoder=image_encoder, mean_sizes=[[0.1, 0.1, 0.1]] * 6)
    torch.manual_seed(0)
    model = build_model(cfg).to(device)
    batch = batch_to(synthetic_batch(cfg, batch_size), device)
    r = dict(preset=preset, batch=batch_size, threads=torch.get_num_threads(), device=str(device))
    if device.type == "cuda":
        return _bench_cuda(r, model, batch, steps, device)
    r.update(params=model.num_params(), frozen_params=model.num_params(trainable=False))
    r["param_bytes"] = sum(p.numel() * p.element_size() for p in model.parameters())
    model.eval()
    with torch.no_grad():
        r["fwd_wall_s"], r["fwd_cpu_s"] = time_steps(lambda: model(batch), steps)
    model.train()

    def train_step():
        step_loss(model(batch)).backward()
        model.zero_grad(set_to_none=True)

    r["fwd_bwd_wall_s"], r["fwd_bwd_cpu_s"] = time_steps(train_step, steps)
    r["saved_for_backward_bytes"] = saved_bytes(model, batch)
    model.eval()
    r["components_fwd_s"] = component_times(model, batch, steps)
    if profile_ops:
        model.train()
        r["top_ops_fwd_bwd_ms"] = op_profile(model, batch)
    r["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux reports KiB
    return r


def _bench_cuda(r: dict, model: LEGAU, batch, steps: int, device: torch.device) -> dict:
    """bench_preset on a GPU: parameters, synchronised forward and forward+backward times, peak GPU memory."""
    r.update(params=model.num_params(), frozen_params=model.num_params(trainable=False))
    r["param_bytes"] = sum(p.numel() * p.element_size() for p in model.parameters())

    def synced(fn):
        return lambda: (fn(), synchronize(device))

    model.eval()
    with torch.no_grad():
        r["fwd_wall_s"], r["fwd_cpu_s"] = time_steps(synced(lambda: model(batch)), steps)
    model.train()

    def train_step():
        step_loss(model(batch)).backward()
        model.zero_grad(set_to_none=True)

    reset_peak_memory(device)
    r["fwd_bwd_wall_s"], r["fwd_bwd_cpu_s"] = time_steps(synced(train_step), steps)
    r["peak_gpu_bytes"] = peak_memory_bytes(device)
    return r


def print_report(r: dict) -> None:
    mb = lambda b: f"{b / 2**20:.1f} MB"
    print(f"\n== {r['preset']}: batch {r['batch']}, {r['threads']} torch thread(s) ==")
    print(f"parameters: {r['params']:,} trainable, {r['frozen_params']:,} frozen (image encoder)")
    print(f"forward (no_grad):   {1000 * r['fwd_wall_s']:8.1f} ms wall  {1000 * r['fwd_cpu_s']:8.1f} ms CPU")
    print(f"forward + backward:  {1000 * r['fwd_bwd_wall_s']:8.1f} ms wall  {1000 * r['fwd_bwd_cpu_s']:8.1f} ms CPU")
    if "peak_gpu_bytes" in r:  # a CUDA run: no host-side profiles
        print(f"memory: peak GPU {mb(r['peak_gpu_bytes'])} (forward + backward), parameters {mb(r['param_bytes'])}")
        return
    print(
        f"memory: saved for backward {mb(r['saved_for_backward_bytes'])}, parameters {mb(r['param_bytes'])}, ", end=""
    )
    print(f"process peak RSS {mb(r['peak_rss_bytes'])}")
    comps = r["components_fwd_s"]
    total = sum(comps.values())
    print("forward by component (median wall ms, share of the components' sum):")
    for k, v in comps.items():
        print(f"  {k:<18} {1000 * v:7.2f} ms  {100 * v / total:5.1f}%")
    if "top_ops_fwd_bwd_ms" in r:
        print("top operators in one forward+backward step (self CPU ms):")
        for name, ms in r["top_ops_fwd_bwd_ms"]:
            print(f"  {name[:52]:<52} {ms:7.1f}")


def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m legau_min bench-model", description=__doc__.split("\n")[0])
    ap.add_argument("--presets", default="tiny,small", help="comma-separated presets (tiny, small, paper)")
    ap.add_argument("--batch", type=int, default=None, help="batch size for every preset (default: tiny 2, small 16)")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch.set_num_threads (default: the machine's usable cores, at most 4, as train uses)")  # fmt: skip
    ap.add_argument("--steps", type=int, default=5, help="timed steps per measurement (median reported)")
    ap.add_argument("--image-encoder", default=None, help="encoder weights (default: the shipped file, else random)")
    ap.add_argument("--no-ops", action="store_true", help="skip the torch.profiler operator table")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    add_device_arg(ap)
    args = ap.parse_args(argv)
    device = resolve_device(args.device)
    if args.threads is None:
        args.threads = default_threads()
    check_int(args.threads, "--threads", 1)
    torch.set_num_threads(args.threads)
    enc = args.image_encoder
    if enc is None:
        from .encoder import ENCODER_PATH

        if not ENCODER_PATH.exists():
            print(f"note: {ENCODER_PATH} not found; timing a randomly initialised encoder (same architecture)")
            enc = "random"
    load = os.getloadavg()[0]
    print(f"torch {torch.__version__}, {args.threads} thread(s), load average (1 min) {load:.2f} before the runs; "
          f"device {describe(device)}")  # fmt: skip
    results = []
    for preset in args.presets.split(","):
        if preset not in DEFAULT_BATCH:
            ap.error(f"unknown preset {preset!r}; choose from {', '.join(DEFAULT_BATCH)}")
        bs = args.batch or DEFAULT_BATCH[preset]
        r = bench_preset(preset, bs, args.steps, enc, not args.no_ops, device)
        print_report(r)
        results.append(r)
    print(f"\nload average (1 min) {os.getloadavg()[0]:.2f} after the runs")
    if args.json:
        with atomic_write(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


def _crop_bench(prog: str, doc: str, argv, extra=None):
    """The shared start of bench-refine and bench-pose: parse --checkpoint, --crops, --threads (and `extra(ap)`'s
    options), load the model and the shipped val split -> (args, model, dataset, the crops' indices)."""
    import numpy as np

    from .checkpoints import SHIPPED_CHECKPOINT, load_checkpoint
    from .data import SAMPLES_DIR, LegauDataset
    from .errors import ArgumentParser, check_int

    ap = ArgumentParser(prog=f"python -m legau_min {prog}", description=doc)
    ap.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT), help="default: data_samples/legau_small.pt")
    if extra is not None:
        extra(ap)
    ap.add_argument("--crops", type=int, default=20, help="held-out crops timed one by one (default %(default)s)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default %(default)s)")
    a = ap.parse_args(argv)
    check_int(a.crops, "--crops", 1)
    check_int(a.threads, "--threads", 1)
    torch.set_num_threads(a.threads)
    model, _ = load_checkpoint(a.checkpoint)
    ds = LegauDataset(SAMPLES_DIR, "val")
    idx = np.linspace(0, len(ds) - 1, a.crops).round().astype(np.int64)
    print(f"{a.checkpoint}, {a.threads} thread(s); medians over {a.crops} held-out crops, after one warm-up each")
    return a, model, ds, idx


def _median_per_crop(ds, idx, run) -> float:
    """The median seconds of run(batch of one crop) over the crops idx, each after one warm-up call (the
    allocator, first-call paths)."""
    times = []
    for i in idx:
        b = ds.batch([int(i)])
        run(b)
        t0 = time.perf_counter()
        run(b)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_refine_main(argv=None) -> int:
    """`python -m legau_min bench-refine`: the time refinement adds per crop, batch 1 and batched, 1 thread."""
    import numpy as np

    from .evaluate import predict_batch

    def steps(ap):
        ap.add_argument("--steps", default="0,10,30", help="refinement steps to time (default %(default)s)")

    a, model, ds, idx = _crop_bench("bench-refine", bench_refine_main.__doc__, argv, steps)
    batch32 = ds.batch(idx[:32] if len(idx) >= 32 else np.arange(min(32, len(ds))))
    base = None
    for n in (int(x) for x in a.steps.split(",")):
        med = _median_per_crop(ds, idx, lambda b, n=n: predict_batch(model, b, refine=n))
        base = med if base is None and n == 0 else base
        t0 = time.perf_counter()
        predict_batch(model, batch32, refine=n)
        per = (time.perf_counter() - t0) / len(batch32)
        extra = f", {1000 * (med - base):.0f} ms more than N = 0" if base is not None and n else ""
        print(f"N = {n:2d}: {1000 * med:6.0f} ms per crop alone{extra}; {1000 * per:.0f} ms per crop in a batch of "
              f"{len(batch32)}")  # fmt: skip
    return 0


def bench_pose_main(argv=None) -> int:
    """`python -m legau_min bench-pose`: the time per crop of each estimator (a batch of one, the model's forward
    included, medians over held-out crops after a warm-up each)."""
    from .estimators import NEEDS_CONFIDENCE, POSE_FROM
    from .evaluate import predict_batch

    a, model, ds, idx = _crop_bench("bench-pose", bench_pose_main.__doc__, argv)
    for name in [n for n in POSE_FROM if model.cfg.nocs_confidence or n not in NEEDS_CONFIDENCE]:
        med = _median_per_crop(ds, idx, lambda b, name=name: predict_batch(model, b, name))
        print(f"pose from {name:<13} {1000 * med:6.1f} ms per crop")
    return 0
