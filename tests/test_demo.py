"""The demo: with the shipped checkpoint it writes the figure and prints the field's per-view scores; without a
checkpoint it falls back to the data pipeline; a missing split is named with the splits there are."""

import re

import numpy as np
import pytest
import torch

from legau_min.demo import main

torch.set_num_threads(1)


def test_demo_with_the_shipped_checkpoint_scores_the_field(tmp_path, capsys):
    from legau_min.train import SHIPPED_CHECKPOINT

    if not SHIPPED_CHECKPOINT.exists():
        pytest.skip("no shipped checkpoint")
    assert main(["--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert (tmp_path / "demo.png").stat().st_size > 10_000
    rows = re.findall(r"supervision view (\d): silhouette IoU ([\d.]+), depth error ([\d.]+) \(canonical units\), "
                      r"masked PSNR ([\d.]+) dB \(flat-colour oracle ([\d.]+) dB\)", out)  # fmt: skip
    assert [r[0] for r in rows] == ["0", "1"]
    iou, depth, psnr, flat = (np.array([float(r[k]) for r in rows]) for k in (1, 2, 3, 4))
    # plausible ranges for a trained field (the shipped one: IoU about 0.9, depth error 0.07-0.14 of the diagonal
    # in these two views, PSNR 17-20 dB)
    assert np.all((iou > 0.5) & (iou <= 1)) and np.all((psnr > 10) & (psnr < 40)) and np.all(flat > 10)
    assert np.all((depth >= 0) & (depth < 0.5))


def test_demo_without_a_checkpoint_shows_the_pipeline(tmp_path, capsys):
    assert main(["--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "showing the data pipeline only" in out and (tmp_path / "demo.png").exists()


def test_demo_names_the_splits_present(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--split", "test", "--out", str(tmp_path)])
    assert "the splits present are train, val" in capsys.readouterr().err
