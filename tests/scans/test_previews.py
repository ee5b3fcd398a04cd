import numpy as np
import pytest

from nphm_core.scans.previews import label


@pytest.mark.parametrize("text", ["a", "generic_neutral_mesh_of_the_kit 2.09 mm", "x" * 300])
def test_a_label_stays_inside_its_tile(text):
    tile = np.zeros((120, 160, 3), dtype=np.uint8)
    labelled = label(tile, text)
    assert labelled.max() > 0, "the label draws something"
    assert labelled[:, -4:].max() == 0, "no ink in the tile's right margin"
    assert tile.max() == 0, "the input is not drawn on"


def test_a_long_label_keeps_both_ends():
    """A long name is cut in the middle: texts that differ only at the start, or only in
    the figure at the end, still give different labels."""
    tile = np.zeros((60, 400, 3), dtype=np.uint8)
    middle = "x" * 200
    base = label(tile, f"a{middle} 2.09 mm")
    assert not np.array_equal(base, label(tile, f"b{middle} 2.09 mm"))
    assert not np.array_equal(base, label(tile, f"a{middle} 7.51 mm"))
    assert np.array_equal(base, label(tile, f"a{middle}x 2.09 mm")), "the cut is in the middle"
