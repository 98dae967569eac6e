"""Fixtures shared by several test files."""

import pytest
import torch

from legau_min.encoder import load_image_encoder
from legau_min.model import LEGAU, Config


@pytest.fixture(autouse=True)
def one_thread():
    """Every test starts on one torch thread: train, eval and predict take the machine's cores when --threads is
    not given (devices.default_threads), and a command run in-process would otherwise change it for the tests
    after it, whose exact comparisons were written at one thread."""
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def model():
    """An untrained `tiny` LEGAU (seed 0) with the shipped frozen encoder, in eval mode: enough to exercise the
    prediction paths, whose tests compare paths with each other, not with the truth."""
    torch.manual_seed(0)
    return LEGAU(Config.tiny(feature_dim=16), image_encoder=load_image_encoder()).eval()


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    """An untrained `tiny` LEGAU (seed 0) saved as a checkpoint file: for the commands that read one."""
    from legau_min.checkpoints import save_checkpoint

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ck") / "tiny.pt"
    save_checkpoint(path, LEGAU(Config.tiny(feature_dim=16), image_encoder=load_image_encoder()), step=0)
    return path
