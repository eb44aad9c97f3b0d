"""The left-right occlusion check (docs/conventions.md "Metrics") on constructed scenes with known occlusions."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from acfnet.evaluation.occlusion import (
    occlusion_from_disparities,
    occlusion_from_disparities_np,
    occlusion_from_disparities_torch,
)

HEIGHT, WIDTH = 3, 24
BACKGROUND, FOREGROUND = 2.0, 6.0
FG_COLUMNS = slice(10, 16)  # foreground square in the left view


def _two_layer_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Background plane at d = 2 and a fronto-parallel foreground strip at d = 6 (left columns 10–15).

    In the right view (x_R = x_L − d) the strip covers x_R ∈ [4, 10); background left pixels with
    x_L − 2 ∈ [4, 10), i.e. x_L ∈ [6, 10), are hidden behind it, and x_L ∈ {0, 1} leave the image.
    """
    left = np.full((HEIGHT, WIDTH), BACKGROUND)
    left[:, FG_COLUMNS] = FOREGROUND
    right = np.full((HEIGHT, WIDTH), BACKGROUND)
    right[:, FG_COLUMNS.start - 6 : FG_COLUMNS.stop - 6] = FOREGROUND
    expected = np.zeros((HEIGHT, WIDTH), dtype=bool)
    expected[:, 0:2] = True
    expected[:, 6:10] = True
    return left, right, expected


def test_two_layer_scene_numpy_and_torch() -> None:
    left, right, expected = _two_layer_scene()
    occ, noc = occlusion_from_disparities_np(left, right)
    np.testing.assert_array_equal(occ, expected)
    np.testing.assert_array_equal(noc, ~expected)
    batch_left = torch.from_numpy(np.stack([left, left[:, ::-1].copy()])).float()
    batch_right = torch.from_numpy(np.stack([right, right[:, ::-1].copy()])).float()
    occ_t, noc_t = occlusion_from_disparities_torch(batch_left, batch_right)
    assert occ_t.shape == (2, HEIGHT, WIDTH) and occ_t.dtype == torch.bool
    np.testing.assert_array_equal(occ_t[0].numpy(), expected)
    np.testing.assert_array_equal(noc_t[0].numpy(), ~expected)
    # the mirrored scene has its own occlusions; numpy and torch must agree on it too
    np.testing.assert_array_equal(
        occ_t[1].numpy(), occlusion_from_disparities_np(left[:, ::-1], right[:, ::-1]).occluded
    )


def test_occluded_share_of_scene() -> None:
    left, right, expected = _two_layer_scene()
    occ, _ = occlusion_from_disparities(left, right)
    assert occ.mean() == pytest.approx(6 / WIDTH)  # 2 border + 4 (= 6 − 2) hidden columns
    occ_t, _ = occlusion_from_disparities(torch.from_numpy(left), right)  # a tensor → the torch version
    assert isinstance(occ_t, torch.Tensor) and (occ_t.numpy() == expected).all()


def test_unknown_ground_truth_is_in_neither_mask() -> None:
    left, right, _ = _two_layer_scene()
    left[0, 12] = np.nan  # unknown left gt
    right[1, 20 - 2] = np.nan  # the right pixel that left (1, 20) projects onto
    occ, noc = occlusion_from_disparities_np(left, right)
    for y, x in [(0, 12), (1, 20)]:
        assert not occ[y, x] and not noc[y, x]
    # a pixel that leaves the image is occluded even when nothing is known at its (non-existent) match
    right[2, :] = np.nan
    occ, noc = occlusion_from_disparities_np(left, right)
    assert occ[2, 0] and occ[2, 1] and not occ[2, 5:].any() and not noc[2].any()


def test_threshold_is_strict_and_rounding_applies() -> None:
    # one row: left pixel x = 5, d_L = 2.4 → x − d = 2.6 → round → 3
    left = np.full((1, 8), np.nan)
    left[0, 5] = 2.4
    right = np.full((1, 8), 0.0)
    right[0, 3] = 3.4  # |2.4 − 3.4| = 1 → not occluded (strict >)
    right[0, 2] = 100.0  # a truncating implementation would look here
    occ, noc = occlusion_from_disparities_np(left, right)
    assert not occ[0, 5] and noc[0, 5]
    right[0, 3] = 3.5
    occ, noc = occlusion_from_disparities_np(left, right)
    assert occ[0, 5] and not noc[0, 5]


def test_shape_mismatch_names_both_shapes() -> None:
    with pytest.raises(ValueError, match=r"\(2, 3\).*\(2, 4\)"):
        occlusion_from_disparities_np(np.zeros((2, 3)), np.zeros((2, 4)))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), width=st.integers(2, 12))
def test_numpy_and_torch_agree(seed: int, width: int) -> None:
    rng = np.random.default_rng(seed)
    left = rng.uniform(-1, width + 1, size=(2, 3, width))
    right = left + rng.normal(0, 1.0, size=left.shape)
    left[rng.random(left.shape) < 0.1] = np.nan
    right[rng.random(right.shape) < 0.1] = np.nan
    expected = occlusion_from_disparities_np(left, right)
    got = occlusion_from_disparities_torch(torch.from_numpy(left), torch.from_numpy(right))
    np.testing.assert_array_equal(got.occluded.numpy(), expected.occluded)
    np.testing.assert_array_equal(got.non_occluded.numpy(), expected.non_occluded)
    assert not (expected.occluded & expected.non_occluded).any()
    # every pixel with finite left gt that lands inside the image with finite right gt is decided
    decided = expected.occluded | expected.non_occluded
    assert not decided[~np.isfinite(left)].any()


def test_against_the_synthetic_generators_exact_masks() -> None:
    """The generator computes occlusion analytically; the conventions check (nearest right pixel, 1 px tolerance)
    agrees except at depth / occlusion edges, where rounding ``x − d_L`` can land on the other surface."""
    from acfnet.data.synthetic import generate_stereo_sample

    for index in range(4):
        sample = generate_stereo_sample(index, height=48, width=96, max_disp=24)
        occluded, non_occluded = occlusion_from_disparities_np(sample.disp, sample.disp_right)
        truth = ~sample.noc_mask
        assert (occluded | non_occluded).all()  # dense gt in both views: every pixel is decided
        assert (occluded == truth).mean() >= 0.985
        jump = np.abs(np.diff(sample.disp, axis=1)) > 1.0
        jump |= np.diff(truth.astype(np.int8), axis=1) != 0
        edge = np.zeros_like(truth)
        edge[:, 1:] |= jump
        edge[:, :-1] |= jump
        near_edge = np.zeros_like(truth)
        for shift in range(-2, 3):
            near_edge |= np.roll(edge, shift, axis=1)
        disagree = occluded != truth
        assert (disagree & ~near_edge).sum() <= max(3, 0.05 * disagree.sum())
