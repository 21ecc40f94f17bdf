"""skills.colour's shared colour work: table masks bit for bit hue_mask's, verdicts unchanged."""

from __future__ import annotations

import cv2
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


def test_the_pass_computes_the_tables_bits_and_bounds_each_band(table):
    assert table.arithmetic  # OpenCV's HSV arithmetic checked on all 2^24 colours (else the table is looked up)
    looked_up = ColourTable(table.bands, arithmetic=False)
    assert not looked_up.arithmetic
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (40, 300, 3), dtype=np.uint8)
    img[:, 150:] = 128  # grey: no band
    img[5, 200] = (0, 0, 255)  # one red pixel there
    rows, cols, bits, spans = table.scan(img)
    assert all(np.array_equal(a, b) for a, b in zip((rows, cols, bits, spans), looked_up.scan(img), strict=True))
    colours = FrameColours(img, table)
    for band in table.bands:
        bit = table.bit(band)
        ys, xs = np.nonzero(bits & bit)
        assert np.array_equal(rows, np.bitwise_or.reduce(bits, axis=1))
        assert colours.extent(band) == (ys.min(), ys.max() + 1, xs.min(), xs.max() + 1)
        y0, y1, _, _ = colours.extent(band, 10, 20)
        sel = ys[(ys >= 10) & (ys < 20)]
        assert (y0, y1) == (sel.min() - 10, sel.max() + 1 - 10)
    grey = np.full((32, 32, 3), 128, np.uint8)
    assert all(FrameColours(grey, table).extent(b) is None for b in table.bands)
    assert all(FrameColours(grey).extent(b) is None for b in table.bands)
    assert not FrameColours(grey, table).mask(table.bands[0]).any()


def test_hsv_rows_converts_the_rows_asked_for_as_the_whole_frame_does():
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (50, 70, 3), dtype=np.uint8)
    whole = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    colours = FrameColours(img)
    assert np.array_equal(colours.hsv_rows(-5, 7)[:7], whole[:7])
    assert np.array_equal(colours.hsv_rows(20, 30)[20:30], whole[20:30])
    assert np.array_equal(colours.hsv_rows(5, 25)[:30], whole[:30])  # (the rows between filled too)
    assert np.array_equal(colours.hsv_rows(45, 99)[45:], whole[45:])
    assert np.array_equal(colours.hsv, whole)


def test_contours_traced_in_the_masks_extent_are_the_frames():
    rng = np.random.default_rng(4)
    for _ in range(30):
        mask = np.zeros((60, 80), np.uint8)
        for _ in range(int(rng.integers(1, 6))):
            x, y = int(rng.integers(0, 75)), int(rng.integers(0, 55))
            mask[y:y + int(rng.integers(1, 12)), x:x + int(rng.integers(1, 12))] = 255
        mask &= (rng.random(mask.shape) < 0.8).astype(np.uint8) * 255  # ragged, with holes
        x, y, w, h = cv2.boundingRect(mask)
        whole, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        crop, _ = cv2.findContours(mask[y:y + h, x:x + w], cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE, offset=(x, y))
        assert len(whole) == len(crop) and all(np.array_equal(a, b) for a, b in zip(whole, crop, strict=True))


def test_box_mask_is_the_masks_box_whether_viewed_or_filled(table):
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (48, 96, 3), dtype=np.uint8)
    img[:, 48:], img[24:] = 128, 128  # grey on the right and below ...
    img[30:40, 60:70] = (0, 200, 230)  # ... but for an amber patch, alone in its rows
    amber = light_bands()[1]
    viewed = filled = 0
    for colours in (FrameColours(img, table), FrameColours(img)):
        for band in table.bands:
            for r0, r1 in ((0, None), (30, 40), (28, 45), (0, 20), (41, 48)):
                boxed, extent = colours.box_mask(band, r0, r1), colours.extent(band, r0, r1)
                if extent is None:
                    assert boxed is None
                    continue
                mask, box = boxed
                y0, y1, x0, x1 = box
                assert box == extent
                whole = colours.mask(band)[max(r0, 0):r1]
                assert np.array_equal(mask > 0, whole[y0:y1, x0:x1] > 0), (band, r0, r1)
                assert np.count_nonzero(whole) == np.count_nonzero(mask)  # the box holds them all
                is_view = mask.base is not None and colours._bits is not None and np.shares_memory(mask, colours._bits)
                viewed += is_view
                filled += not is_view
    assert FrameColours(img, table).box_mask(amber, 30, 40)[0].base is not None  # alone in its rows: a view
    assert viewed and filled
