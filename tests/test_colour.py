"""skills.colour's shared colour work: table masks bit for bit hue_mask's, verdicts unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from sim.scenes import TRACK_FLOOR_BGR, SceneMaker
from skills.colour import Band, ColourTable, FrameColours, hue_mask
from skills.stoplight import light_bands, read_light
from skills.stopsign import detect_stop_signs, sign_band


@pytest.fixture(scope="module")
def table() -> ColourTable:
    return ColourTable([*light_bands(), sign_band()])


def test_table_masks_are_hue_masks_on_every_kind_of_pixel(table):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (64, 512, 3), dtype=np.uint8)
    img[0, :256] = np.arange(256)[:, None]  # greys, and each channel's extremes
    img[1, :256, 2], img[1, :256, :2] = np.arange(256), 0
    img[2, :256, 1], img[2, :256, ::2] = np.arange(256), 255
    colours, plain = FrameColours(img, table), FrameColours(img)
    for band in table.bands:
        expected = hue_mask(colours.hsv, band.hue, band.s_min, band.v_min)
        assert np.array_equal(colours.mask(band), expected), band
        assert np.array_equal(plain.mask(band), expected), band
    other = Band((20, 30), 50, 50)  # not in the table: hue_mask on the frame's HSV
    assert table.bit(other) is None
    assert np.array_equal(colours.mask(other), hue_mask(colours.hsv, (20, 30), 50, 50))


def test_shared_colours_give_the_same_verdicts_as_each_detector_alone(tmp_path, table):
    maker = SceneMaker(tmp_path, floor_bgr=TRACK_FLOOR_BGR, seed=3)
    rng = np.random.default_rng(3)
    seen = 0
    for i in range(24):
        kind = ("light_red", "light_green", "stop_sign", None)[i % 4]
        img = maker.scene(rng, kind, rng.uniform(0.5, 8.0), others=("pedestrian",) if i % 3 == 0 else ()).image
        shared = FrameColours(img, table)
        light, signs = read_light(img, colours=shared), detect_stop_signs(img, colours=shared)
        assert light == read_light(img)
        assert signs == detect_stop_signs(img)
        seen += light.state != "none" or bool(signs)
    assert seen >= 12  # the frames did show lights and signs


def test_a_table_takes_one_to_eight_bands():
    with pytest.raises(ValueError, match="1 to 8 bands"):
        ColourTable([])
