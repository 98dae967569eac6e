"""`python -m legau_min bench-splat`: the Gaussian splatter's forward/backward timings, pair counts and memory.

The scene is splat.bench_scene (shaped like LEGAU's decoded field); the timed call is splat.rasterize, the
fast path. Measured numbers belong in this command's output and the README, not in docstrings.
"""

from __future__ import annotations

import numpy as np
import torch

from .splat import _pair_counts, bench_scene, rasterize


def _time(fn, repeats: int) -> tuple[float, float]:
    """(median, min) wall-clock seconds of fn() over `repeats` runs, after one warm-up run."""
    import time

    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), float(min(times))


def _bench_case(n, res, channels, batch, repeats):
    """Forward (no grad) and forward+backward timings of one configuration, plus its pair counts."""
    scenes = [bench_scene(n, res, res, channels, seed=s) for s in range(batch)]
    args = [torch.stack(x) for x in zip(*scenes)] if batch > 1 else list(scenes[0])
    params = [x.clone().requires_grad_() for x in args[:5]]

    def forward():
        with torch.no_grad():
            rasterize(*params, args[5], args[6], res, res)

    def forward_backward():
        out = rasterize(*params, args[5], args[6], res, res)
        (out.color.sum() + out.depth.sum()).backward()

    fwd = _time(forward, repeats)
    fwd_bwd = _time(forward_backward, repeats)
    return fwd, fwd_bwd, _pair_counts(args, res)


def _rss_kib(field: str) -> int:
    """A memory field of /proc/self/status (VmRSS: resident now, VmHWM: the resident peak), in KiB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"no {field} in /proc/self/status")


def _memory_child(n, res, channels, batch):
    """Run in a subprocess: peak resident-memory growth (bytes) of one forward+backward over the state before.

    The kernel's resident peak (VmHWM) is reset first (writing 5 to /proc/self/clear_refs, Linux >= 4.0), so
    the peak of torch's import or of building the scene does not hide the render's.
    """
    torch.set_num_threads(1)
    scenes = [bench_scene(n, res, res, channels, seed=s) for s in range(batch)]
    args = [torch.stack(x) for x in zip(*scenes)] if batch > 1 else list(scenes[0])
    params = [x.clone().requires_grad_() for x in args[:5]]
    small = bench_scene(64, 16, 16, channels)  # touch every code path once, so lazy set-up is not counted
    out = rasterize(*[x.clone().requires_grad_() for x in small[:5]], small[5], small[6], 16, 16)
    out.color.sum().backward()
    del out
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    before = _rss_kib("VmRSS")
    out = rasterize(*params, args[5], args[6], res, res)
    (out.color.sum() + out.depth.sum()).backward()
    print((_rss_kib("VmHWM") - before) * 1024)


def _peak_memory(n, res, channels, batch) -> float:
    """Peak resident-memory growth (MiB) of one forward+backward, measured in a fresh subprocess."""
    import subprocess
    import sys

    code = f"from legau_min.splat_bench import _memory_child; _memory_child({n}, {res}, {channels}, {batch})"
    res_ = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return int(res_.stdout.strip().splitlines()[-1]) / 2**20


def bench_main(argv=None) -> int:
    """`python -m legau_min bench-splat [--quick] [--threads 1 2] [--repeats 5] [--no-memory]`."""
    import os as _os

    from .errors import ArgumentParser

    p = ArgumentParser(prog="python -m legau_min bench-splat", description=bench_main.__doc__)
    p.add_argument("--sizes", type=int, nargs="+", default=[1024, 4096, 16384], help="numbers of Gaussians")
    p.add_argument("--res", type=int, nargs="+", default=[64, 128], help="square image sides in pixels")
    p.add_argument("--channels", type=int, nargs="+", default=[3, 19], help="C: 3 = RGB, 19 = RGB + 16 features")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to time")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per measurement (the median is reported)")
    p.add_argument("--batch", type=int, default=32, help="renders per call in the batched (training) table")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1024, 2048, 4096], help="Gaussians per render")
    p.add_argument("--batch-res", type=int, default=32, help="image side of the batched renders")
    p.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    p.add_argument("--no-batched", action="store_true", help="skip the batched table")
    p.add_argument("--quick", action="store_true", help="a small smoke run (1k and 4k at 64 px, 3 repeats)")
    a = p.parse_args(argv)
    if a.quick:
        a.sizes, a.res, a.repeats, a.batch, a.batch_sizes = [1024, 4096], [64], 3, 4, [1024]
    load = _os.getloadavg()[0] if hasattr(_os, "getloadavg") else float("nan")
    print(f"bench-splat: torch {torch.__version__}, {_os.cpu_count()} CPUs, load average {load:.2f} at start")
    print(f"scene: legau_min.splat.bench_scene (see its docstring); medians of {a.repeats} runs (min in brackets)")
    print("fwd = rasterize under no_grad; fwd+bwd = rasterize + backward of color.sum() + depth.sum()")
    print("pairs: (Gaussian, pixel) pairs expanded (after the depth-slab culling) / composited (after the")
    print("alpha skip and the transmittance stop); mem: peak resident-memory growth of one fwd+bwd (1 thread)\n")
    header = f"{'N':>6} {'px':>4} {'C':>3} {'thr':>3} {'fwd ms':>15} {'fwd+bwd ms':>15} {'pairs':>17} {'mem MiB':>8}"
    print(header)
    print("-" * len(header))
    for res in a.res:
        for n in a.sizes:
            for channels in a.channels:
                mem = float("nan") if a.no_memory else _peak_memory(n, res, channels, 1)
                for threads in a.threads:
                    torch.set_num_threads(threads)
                    (fm, fmin), (bm, bmin), (_, listed, kept) = _bench_case(n, res, channels, 1, a.repeats)
                    print(f"{n:>6} {res:>4} {channels:>3} {threads:>3} {fm * 1e3:>7.1f} [{fmin * 1e3:>5.1f}]"
                          f" {bm * 1e3:>7.1f} [{bmin * 1e3:>5.1f}] {listed:>8}/{kept:<8} {mem:>8.1f}", flush=True)  # fmt: skip
    if not a.no_batched:
        print(f"\nbatched (training): B = {a.batch} renders per call, {a.batch_res} x {a.batch_res}, C = 19")
        print(header)
        print("-" * len(header))
        for n in a.batch_sizes:
            mem = float("nan") if a.no_memory else _peak_memory(n, a.batch_res, 19, a.batch)
            for threads in a.threads:
                torch.set_num_threads(threads)
                (fm, fmin), (bm, bmin), (_, listed, kept) = _bench_case(n, a.batch_res, 19, a.batch, a.repeats)
                print(f"{n:>6} {a.batch_res:>4} {19:>3} {threads:>3} {fm * 1e3:>7.1f} [{fmin * 1e3:>5.1f}]"
                      f" {bm * 1e3:>7.1f} [{bmin * 1e3:>5.1f}] {listed:>8}/{kept:<8} {mem:>8.1f}", flush=True)  # fmt: skip
    load = _os.getloadavg()[0] if hasattr(_os, "getloadavg") else float("nan")
    print(f"\nload average {load:.2f} at the end (the machine is shared: compare min and median)")
    return 0
