"""`--device` and `--splat-backend`: resolution, clear errors, CPU runs of every command that takes them, and the
GPU checks (skipped without CUDA: a GPU-trained model evaluated on the CPU, bench-train's peak memory, and the
gsplat backend against the torch splatter, images and gradients)."""

import pytest
import torch

from legau_min import devices, splat_gsplat
from legau_min.__main__ import main
from legau_min.data import SAMPLES_DIR, LegauDataset
from legau_min.errors import BadInput
from legau_min.splat import bench_scene, rasterize
from legau_min.train import TrainConfig, load_checkpoint, train

torch.set_num_threads(1)
CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="no CUDA device")


def run(capsys, *argv):
    try:
        code = main(list(argv))
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, err, out


@pytest.fixture
def no_cuda(monkeypatch):
    """This machine as one without CUDA, whatever it has."""
    monkeypatch.setattr(devices, "cuda_available", lambda: False)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def test_resolve_device(no_cuda):
    assert devices.resolve_device("cpu") == torch.device("cpu")
    assert devices.resolve_device("auto") == torch.device("cpu")  # auto: CUDA only when there is one
    with pytest.raises(BadInput, match="--device cuda: CUDA is not available"):
        devices.resolve_device("cuda")
    with pytest.raises(BadInput, match="--device must be one of auto, cpu, cuda"):
        devices.resolve_device("tpu")


@pytest.mark.parametrize("command", ["train", "eval", "predict", "bench-train", "bench-model"])
def test_device_cuda_without_cuda_is_one_line_error(capsys, no_cuda, command, tmp_path):
    extra = ["--out", str(tmp_path / "run")] if command == "train" else []
    code, err, _ = run(capsys, command, "--device", "cuda", *extra)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("error: --device cuda: CUDA is not available"), lines[0]


def test_gsplat_backend_without_cuda_is_a_clear_error(capsys, no_cuda, tmp_path):
    with pytest.raises(BadInput, match="needs CUDA"):
        splat_gsplat.check_backend("gsplat")
    with pytest.raises(BadInput, match="--splat-backend must be one of torch, gsplat"):
        splat_gsplat.check_backend("vulkan")
    code, err, _ = run(capsys, "train", "--splat-backend", "gsplat", "--device", "cpu", "--out", str(tmp_path / "r"))
    assert code == 2 and err.startswith("error: --splat-backend gsplat needs CUDA"), err


def test_default_threads_are_the_usable_cores_capped(monkeypatch):
    for cores, want in ((1, 1), (2, 2), (3, 3), (devices.THREAD_CAP + 4, devices.THREAD_CAP)):
        monkeypatch.setattr(devices.os, "sched_getaffinity", lambda pid, n=cores: set(range(n)), raising=False)
        assert devices.default_threads() == want
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")  # torchrun, two processes on this machine: they share the cores
    assert devices.default_threads() == min((devices.THREAD_CAP + 4) // 2, devices.THREAD_CAP)  # the cores / 2
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "16")
    assert devices.default_threads() == 1
    monkeypatch.delenv("LOCAL_WORLD_SIZE")
    monkeypatch.delattr(devices.os, "sched_getaffinity", raising=False)  # macOS and Windows have none
    monkeypatch.setattr(devices.os, "cpu_count", lambda: 2)
    assert devices.default_threads() == 2
    monkeypatch.setattr(devices.os, "cpu_count", lambda: None)  # unknown: one
    assert devices.default_threads() == 1


def test_train_eval_and_predict_take_the_default_threads_unless_told(capsys, tmp_path, tiny_ckpt, monkeypatch):
    from legau_min.errors import ArgumentParser
    from legau_min.train import _add_train_args, _tc_from_args

    monkeypatch.setattr(devices.os, "sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
    ap = ArgumentParser()
    _add_train_args(ap, TrainConfig())
    assert _tc_from_args(ap.parse_args([]), out=str(tmp_path / "r")).threads == 3
    assert _tc_from_args(ap.parse_args(["--threads", "1"]), out=str(tmp_path / "r")).threads == 1
    assert TrainConfig().threads == 3
    code, err, _ = run(capsys, "predict", "--checkpoint", str(tiny_ckpt), "--out", str(tmp_path / "p"))
    assert code == 0 and torch.get_num_threads() == 3, err
    torch.set_num_threads(1)
    code, err, _ = run(capsys, "eval", "--checkpoint", str(tiny_ckpt), "--max-samples", "2", "--no-field-metrics")
    assert code == 0 and torch.get_num_threads() == 3, err
    code, err, _ = run(capsys, "eval", "--checkpoint", str(tiny_ckpt), "--max-samples", "2", "--threads", "0")
    assert code == 2 and "--threads" in err, err


def test_torch_backend_on_cpu_is_splat_rasterize():
    scene = bench_scene(64, 24, 20, 3)
    a, b = splat_gsplat.rasterizer("torch")(*scene, 24, 20), rasterize(*scene, 24, 20)
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=0, atol=0)


def test_cpu_device_on_the_commands(capsys, tmp_path, tiny_ckpt):
    code, err, out = run(capsys, "predict", "--checkpoint", str(tiny_ckpt), "--device", "cpu", "--out",
                         str(tmp_path / "p"))  # fmt: skip
    assert code == 0, err
    code, err, out = run(capsys, "bench-model", "--device", "cpu", "--presets", "tiny", "--steps", "1", "--no-ops",
                         "--threads", "1")  # fmt: skip
    assert code == 0 and "device cpu" in out, err


def test_batch_and_outputs_move(tiny_ckpt):
    model, _ = load_checkpoint(tiny_ckpt)
    b = LegauDataset(SAMPLES_DIR, "val").batch([0, 1])
    assert devices.batch_to(b, torch.device("cpu")) is b  # nothing is copied where it already is
    out = devices.outputs_to_cpu(model(b))
    assert out.nocs.device.type == "cpu" and out.nocs.shape == (2, model.cfg.n_points, 3)


# --- on a GPU ---------------------------------------------------------------------------------------------


@needs_cuda
def test_gpu_trained_model_evaluates_on_cpu(tmp_path):
    tc = TrainConfig(config="tiny", out=str(tmp_path / "gpu"), steps=5, batch_size=4, warmup=1, render_objects=2,
                     val_samples=0, val_every=0, log_every=1, progress=False, cache=False, device="cuda")  # fmt: skip
    r = train(tc, log=lambda *a, **k: None)
    assert next(r["model"].parameters()).device.type == "cuda"
    cpu_model, _ = load_checkpoint(tmp_path / "gpu" / "last.pt")  # read to the CPU
    assert next(cpu_model.parameters()).device.type == "cpu"
    b = LegauDataset(SAMPLES_DIR, "val").batch([0, 1, 2])
    with torch.no_grad():
        want = r["model"].eval()(b.to("cuda")).nocs.cpu()
        got = cpu_model(b).nocs
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


@needs_cuda
def test_bench_train_reports_peak_gpu_memory(capsys):
    code, err, out = run(capsys, "bench-train", "--config", "tiny", "--device", "cuda", "--repeats", "1",
                         "--batch-size", "4", "--render-objects", "2")  # fmt: skip
    assert code == 0, err
    assert "whole step: median" in out and "peak GPU memory" in out


@pytest.mark.skipif(splat_gsplat.gsplat_status() is not None, reason="needs CUDA and the gsplat package")
def test_gsplat_backend_agrees_with_the_torch_splatter():
    """The same scene through both backends: images, alpha, depth and the gradients of a loss on all three."""
    dev = torch.device("cuda")
    scene = [x.to(dev) for x in bench_scene(512, 48, 40, 3)]
    grads, images = [], []
    for backend in ("torch", "gsplat"):
        leaves = [x.clone().requires_grad_(True) for x in scene[:5]]
        r = splat_gsplat.rasterizer(backend)(*leaves, *scene[5:], 48, 40)
        loss = r.color.square().sum() + r.alpha.sum() + r.depth.sum()
        loss.backward()
        images.append([r.color.detach(), r.alpha.detach(), r.depth.detach()])
        grads.append([x.grad for x in leaves])
    for a, b in zip(*images):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-3)
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-2, atol=1e-3)
