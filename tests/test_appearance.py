"""Appearance descriptors from the detector's masks: shape, normalisation, distances."""

from __future__ import annotations

import numpy as np
import pytest

from dchm.appearance import MISSING, descriptor, descriptors_for, distance, distance_matrix
from dchm.pipeline import Detection


def _person(top: tuple[int, int, int], legs: tuple[int, int, int], h: int = 60,
            w: int = 80) -> tuple[np.ndarray, np.ndarray]:
    """An image with one person (a 40-row box, upper half ``top`` RGB, lower ``legs``) and
    its mask (label 3)."""
    img = np.full((h, w, 3), 128, np.uint8)
    lab = np.zeros((h, w), np.int32)
    img[10:30, 20:40] = top
    img[30:50, 20:40] = legs
    lab[10:50, 20:40] = 3
    return img, lab


def test_descriptor_shape_and_each_band_sums_to_one():
    img, lab = _person((200, 30, 30), (30, 30, 200))
    d = descriptor(img, lab == 3, bands=3, bins=8)
    assert d.shape == (3 * 8 * 8,) and d.dtype == np.float32
    assert np.allclose(d.reshape(3, -1).sum(axis=1), 1.0)
    assert (d >= 0).all()
    assert descriptor(img, lab == 9).sum() == 0  # empty mask: zeros
    assert descriptor(img, lab == 3, bands=2, bins=4).shape == (32,)
    with pytest.raises(ValueError):
        descriptor(img, lab == 3, bands=0)


def test_descriptor_samples_an_image_at_another_resolution():
    img, lab = _person((200, 30, 30), (30, 30, 200))
    big = np.repeat(np.repeat(img, 2, axis=0), 2, axis=1)
    assert np.allclose(descriptor(big, lab == 3), descriptor(img, lab == 3))


def test_distance_is_small_for_the_same_colours_large_for_others():
    a_img, lab = _person((200, 30, 30), (30, 30, 200))
    b_img, _ = _person((30, 200, 30), (200, 200, 30))
    a, b = descriptor(a_img, lab == 3), descriptor(b_img, lab == 3)
    # brighter light on the same clothes: hue and saturation hold
    a2 = descriptor(np.clip(a_img.astype(int) * 1.2, 0, 255).astype(np.uint8), lab == 3)
    assert distance(a, a) == pytest.approx(0.0, abs=1e-6)
    assert distance(a, a2) < 0.3 < 0.9 < distance(a, b) <= 1.0
    assert distance(a, np.zeros_like(a)) == MISSING
    m = distance_matrix(np.stack([a, b]), np.stack([a, b, a2]))
    assert m.shape == (2, 3) and m[0, 0] < m[0, 1] and m[1, 1] < m[1, 0]


def test_descriptors_for_combines_the_views_of_each_detection():
    a_img, lab = _person((200, 30, 30), (30, 30, 200))
    b_img, _ = _person((30, 200, 30), (200, 200, 30))
    images = {"C1": a_img, "C2": a_img, "C3": b_img}
    masks = {"C1": lab, "C2": lab, "C3": lab}
    dets = [Detection(0.0, 0.0, 1.0, ["C1", "C2"], {"C1": 3, "C2": 3}),
            Detection(1.0, 0.0, 1.0, ["C3"], {"C3": 3}),
            Detection(2.0, 0.0, 1.0, ["C1"])]  # no mask known
    d = descriptors_for(dets, masks, images)
    assert d.shape == (3, 192) and d.dtype == np.float32
    assert np.allclose(d[0], descriptor(a_img, lab == 3))
    assert np.allclose(d[1], descriptor(b_img, lab == 3))
    assert not d[2].any()
    # the new field does not change what a detection is, nor its JSON
    assert dets[0] == Detection(0.0, 0.0, 1.0, ["C1", "C2"])
    assert "masks" not in dets[0].to_dict()


def test_label_histograms_equal_each_mask_s_own_descriptor():
    from dchm.appearance import label_histograms

    a_img, lab = _person((200, 30, 30), (30, 30, 200), w=120)
    a_img[5:55, 70:90] = (30, 200, 30)
    lab[5:55, 70:90] = 7  # a second, taller person
    big = np.repeat(np.repeat(a_img, 3, axis=0), 3, axis=1)  # a full-resolution image
    got = label_histograms(big, lab)
    assert sorted(got) == [3, 7]
    for k in (3, 7):
        assert np.allclose(got[k].reshape(-1), descriptor(a_img, lab == k))


def test_descriptors_for_per_camera_keeps_each_view_in_its_own_block():
    a_img, lab = _person((200, 30, 30), (30, 30, 200))
    b_img, _ = _person((30, 200, 30), (200, 200, 30))
    images = {"C1": a_img, "C2": b_img}
    masks = {"C1": lab, "C2": lab}
    dets = [Detection(0.0, 0.0, 1.0, ["C1", "C2"], {"C1": 3, "C2": 3}),
            Detection(1.0, 0.0, 1.0, ["C2"], {"C2": 3})]
    d = descriptors_for(dets, masks, images, cameras=["C1", "C2", "C3"])
    assert d.shape == (2, 3 * 192)
    blocks = d.reshape(2, 3, 192)
    assert np.allclose(blocks[0, 0], descriptor(a_img, lab == 3))
    assert np.allclose(blocks[0, 1], descriptor(b_img, lab == 3))
    assert not blocks[0, 2].any() and not blocks[1, 0].any()  # cameras that do not see it
    # compared block by block: the second detection shares only C2 with the first, where
    # they look the same; the views combined they would not
    m = distance_matrix(d[:1], d[1:], bands=9)
    assert m[0, 0] == pytest.approx(0.0, abs=1e-6)
    combined = descriptors_for(dets, masks, images)
    assert distance(combined[0], combined[1]) > 0.3
