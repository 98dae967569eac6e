"""Fixtures shared by several test files."""

import pytest
import torch

from legau_min.encoder import load_image_encoder
from legau_min.model import LEGAU, Config


@pytest.fixture(scope="module")
def model():
    """An untrained `tiny` LEGAU (seed 0) with the shipped frozen encoder, in eval mode: enough to exercise the
    prediction paths, whose tests compare paths with each other, not with the truth."""
    torch.manual_seed(0)
    return LEGAU(Config.tiny(feature_dim=16), image_encoder=load_image_encoder()).eval()
