"""The notebooks' stored figures are readable: every image/png output is at least 700 px wide (issue 11).

Reads the PNG header of each stored output (the width is bytes 16-20, big-endian, of the IHDR chunk); it does not
execute the notebooks (nbval does that)."""

import base64
import json
import struct
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))
MIN_WIDTH = 700


def png_sizes(path: Path) -> list[tuple[int, int, int]]:
    """(cell index, width, height) of every stored image/png output of the notebook at path."""
    sizes = []
    for i, cell in enumerate(json.loads(path.read_text())["cells"]):
        for out in cell.get("outputs", []):
            data = out.get("data", {}).get("image/png")
            if data is None:
                continue
            head = base64.b64decode("".join(data)[:44])  # 44 base64 characters = the first 33 bytes
            assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR", f"{path.name} cell {i}: not a PNG"
            sizes.append((i, *struct.unpack(">II", head[16:24])))
    return sizes


def test_the_notebooks_are_found():
    assert len(NOTEBOOKS) >= 9 and NOTEBOOKS[0].name == "00_overview.ipynb"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_every_stored_figure_is_at_least_700_px_wide(path):
    sizes = png_sizes(path)
    assert sizes, f"{path.name} stores no figure: execute it with its outputs (see the README)"
    narrow = [(i, w, h) for i, w, h in sizes if w < MIN_WIDTH]
    assert not narrow, f"{path.name}: figures narrower than {MIN_WIDTH} px (cell, width, height): {narrow}"
