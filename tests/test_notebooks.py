"""The notebooks' stored figures are readable: every image/png output is at least 700 px wide and stored at
100 dpi or more.

Reads the PNG chunks of each stored output (the width is bytes 16-20, big-endian, of the IHDR chunk; the
resolution is the pHYs chunk's pixels per metre, which matplotlib writes from the figure's dpi); it does not
execute the notebooks (nbval does that)."""

import base64
import json
import struct
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))
MIN_WIDTH = 700
MIN_DPI = 100


def stored_pngs(path: Path):
    """(cell index, the PNG's bytes) of every stored image/png output of the notebook at path."""
    for i, cell in enumerate(json.loads(path.read_text())["cells"]):
        for out in cell.get("outputs", []):
            data = out.get("data", {}).get("image/png")
            if data is not None:
                yield i, base64.b64decode("".join(data))


def png_sizes(path: Path) -> list[tuple[int, int, int]]:
    """(cell index, width, height) of every stored image/png output of the notebook at path."""
    sizes = []
    for i, png in stored_pngs(path):
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and png[12:16] == b"IHDR", f"{path.name} cell {i}: not a PNG"
        sizes.append((i, *struct.unpack(">II", png[16:24])))
    return sizes


def test_the_notebooks_are_found():
    assert len(NOTEBOOKS) >= 9 and NOTEBOOKS[0].name == "00_overview.ipynb"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_every_stored_figure_is_at_least_700_px_wide(path):
    sizes = png_sizes(path)
    assert sizes, f"{path.name} stores no figure: execute it with its outputs (see the README)"
    narrow = [(i, w, h) for i, w, h in sizes if w < MIN_WIDTH]
    assert not narrow, f"{path.name}: figures narrower than {MIN_WIDTH} px (cell, width, height): {narrow}"


def png_dpis(path: Path) -> list[tuple[int, float]]:
    """(cell index, dots per inch from the pHYs chunk, or 0 when there is none) of every stored image/png output."""
    out = []
    for i, png in stored_pngs(path):
        pos, dpi = 8, 0.0
        while pos + 8 <= len(png):  # chunks: length, type, data, CRC; pHYs comes before the image data
            length, kind = struct.unpack(">I4s", png[pos : pos + 8])
            if kind == b"pHYs":
                ppu_x, _, unit = struct.unpack(">IIB", png[pos + 8 : pos + 17])
                dpi = ppu_x * 0.0254 if unit == 1 else 0.0  # unit 1: pixels per metre
                break
            if kind == b"IDAT":
                break
            pos += 12 + length
        out.append((i, dpi))
    return out


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_every_stored_figure_is_stored_at_100_dpi_or_more(path):
    low = [(i, round(d)) for i, d in png_dpis(path) if d < MIN_DPI - 0.5]
    assert not low, f"{path.name}: figures below {MIN_DPI} dpi (cell, dpi): {low}; set the figure's dpi and re-execute"
