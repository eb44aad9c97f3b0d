"""Benchmark aggregation: per-image rows against the NumPy oracle, hand cases, averaging, reports."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from acfnet.evaluation.benchmarks import (
    BENCHMARKS,
    MetricAccumulator,
    format_table,
    get_protocol,
    write_json,
)
from acfnet.evaluation.pixel_stats import absolute_error, bad_pixel_mask, d1_outlier_mask, region_statistics
from acfnet.functional import metrics as torch_metrics
from acfnet.reference import metrics as oracle
from tests.evaluation.reference_metrics import reference_region_metrics


def _random_pair(rng: np.random.Generator, shape: tuple[int, ...], max_disp: int) -> tuple[np.ndarray, np.ndarray]:
    gt = rng.uniform(0, max_disp * 1.2, size=shape)
    gt[rng.random(shape) < 0.15] = np.nan
    pred = gt + rng.normal(0, 4.0, size=shape) * (rng.random(shape) < 0.5)
    pred = np.where(np.isfinite(pred), pred, rng.uniform(0, max_disp, size=shape))
    return pred, gt


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), benchmark=st.sampled_from(BENCHMARKS))
def test_rows_match_the_numpy_oracle(seed: int, benchmark: str) -> None:
    rng = np.random.default_rng(seed)
    max_disp = 32
    pred, gt = _random_pair(rng, (3, 6, 7), max_disp)
    noc = rng.random(gt.shape) < 0.8
    accumulator = MetricAccumulator(benchmark, max_disp)
    accumulator.update(pred, gt, noc_mask=noc, name=["a", "b", "c"])
    protocol = get_protocol(benchmark)
    rows = accumulator.per_sample()
    for index, name in enumerate(["a", "b", "c"]):
        finite = np.isfinite(gt[index])
        g = np.where(finite, gt[index], -1.0)
        upper = {"below_max_disp": g < max_disp, "within_max_disp": g <= max_disp - 1, "all_known": True}
        scored = finite & (g >= 0) & upper[protocol.gt_range]
        for prefix, mask in [("", scored), ("noc/", scored & noc[index]), ("occ/", scored & ~noc[index])]:
            if not mask.any():
                assert f"{prefix}epe" not in rows[name]
                continue
            row = rows[name]
            assert row[f"{prefix}epe"] == pytest.approx(oracle.epe(pred[index], gt[index], mask), rel=1e-12)
            assert row[f"{prefix}d1"] == pytest.approx(oracle.d1_rate(pred[index], gt[index], mask), rel=1e-12)
            for tau in protocol.thresholds:
                expected = oracle.bad_pixel_rate(pred[index], gt[index], mask, tau)
                assert row[f"{prefix}bad{tau:g}"] == pytest.approx(expected, rel=1e-12)
        assert rows[name]["density"] == pytest.approx(scored.mean())


def test_d1_five_percent_rule_and_strict_thresholds() -> None:
    gt = np.array([[100.0, 100.0, 10.0, 10.0, 50.0]])
    pred = np.array([[104.0, 106.0, 13.0, 13.5, 51.0]])
    accumulator = MetricAccumulator("kitti2015", 192)
    accumulator.update(pred, gt)
    result = accumulator.compute()
    # errors 4, 6, 3, 3.5, 1 → bad3 counts 4, 6, 3.5 (3.0 is not > 3); D1 needs > 5 % too: 6 and 3.5 only
    assert result["bad3"] == pytest.approx(3 / 5)
    assert result["d1"] == pytest.approx(2 / 5)
    assert result["d1_all"] == result["d1"]
    assert result["bad1"] == pytest.approx(4 / 5)  # 1.0 is not > 1
    assert result["bad4"] == pytest.approx(1 / 5)  # 4.0 is not > 4: only the 6 counts
    assert result["epe"] == pytest.approx((4 + 6 + 3 + 3.5 + 1) / 5)


def _two_image_case(benchmark: str) -> dict[str, float]:
    """Image A: one scored pixel with error 10. Image B: three scored pixels with error 0."""
    accumulator = MetricAccumulator(benchmark, 192)
    gt_a = np.array([[20.0, np.nan], [np.nan, np.nan]])
    accumulator.update(gt_a + 10.0, gt_a, name="A")
    gt_b = np.array([[20.0, 30.0], [40.0, np.nan]])
    accumulator.update(gt_b, gt_b, name="B")
    return accumulator.compute()


def test_per_image_and_pixel_pooled_give_the_documented_numbers() -> None:
    result = _two_image_case("kitti2015")
    assert result["epe/per_image"] == pytest.approx(5.0)  # (10 + 0) / 2 images
    assert result["epe/pixel_pooled"] == pytest.approx(2.5)  # 10 / 4 pixels
    assert result["bad3/per_image"] == pytest.approx(0.5)
    assert result["bad3/pixel_pooled"] == pytest.approx(0.25)
    assert result["density/per_image"] == pytest.approx((0.25 + 0.75) / 2)
    assert result["density/pixel_pooled"] == pytest.approx(4 / 8)
    # the official (plain) key follows each benchmark's protocol
    assert result["epe"] == pytest.approx(2.5) and result["d1_all"] == pytest.approx(0.25)
    for per_image_benchmark in ("kitti2012", "sceneflow", "middlebury", "synthetic"):
        other = _two_image_case(per_image_benchmark)
        assert other["epe"] == pytest.approx(5.0) and other["bad3"] == pytest.approx(0.5)
    assert _two_image_case("kitti2012")["out_all"] == pytest.approx(0.5)


def test_scored_ground_truth_range_per_benchmark() -> None:
    gt = np.array([[3.5, 4.0, 250.0, -1.0, 0.0, 3.0]])  # 3.0 = D - 1 exactly: inside both bounded ranges
    pred = np.zeros_like(gt)
    counts = {}
    for benchmark in ("sceneflow", "synthetic", "kitti2015"):
        accumulator = MetricAccumulator(benchmark, 4)
        accumulator.update(pred, gt)
        counts[benchmark] = accumulator.compute()["num_pixels"]
    assert counts == {"sceneflow": 3.0, "synthetic": 2.0, "kitti2015": 5.0}  # d < D | d ≤ D−1 | all ≥ 0


def test_occlusion_regions_and_aliases() -> None:
    gt = np.array([[10.0, 20.0, 30.0, 40.0]])
    pred = gt + np.array([[0.0, 5.0, 0.0, 5.0]])
    occ = np.array([[False, True, False, False]])
    noc = np.array([[True, False, False, True]])  # column 2: occlusion unknown → in neither region
    accumulator = MetricAccumulator("sceneflow", 192)
    accumulator.update(pred, gt, occ_mask=occ, noc_mask=noc)
    result = accumulator.compute()
    assert result["num_pixels"] == 4 and result["noc/num_pixels"] == 2 and result["occ/num_pixels"] == 1
    assert result["occ/share"] == pytest.approx(1 / 3)
    assert result["epe"] == pytest.approx(2.5)
    assert result["noc/epe"] == pytest.approx(2.5) and result["occ/epe"] == pytest.approx(5.0)
    assert result["3pe"] == result["bad3"] == pytest.approx(0.5)
    assert result["occ/3pe"] == pytest.approx(1.0) and result["noc/3pe"] == pytest.approx(0.5)

    kitti = MetricAccumulator("kitti2012", 192)
    kitti.update(pred, gt, noc_mask=noc)  # only noc given: occ is its complement
    result = kitti.compute()
    assert result["occ/num_pixels"] == 2
    assert result["out_noc"] == result["out_noc/3px"] == result["noc/bad3"] == pytest.approx(0.5)
    assert result["out_all/2px"] == pytest.approx(0.5) and result["d1_noc"] == result["noc/d1"]


def test_batches_tensors_and_single_images_agree() -> None:
    rng = np.random.default_rng(7)
    pred, gt = _random_pair(rng, (4, 5, 6), 40)
    sigma = rng.random(gt.shape)
    batched = MetricAccumulator("sceneflow", 40)
    batched.update(torch.from_numpy(pred).float(), torch.from_numpy(gt).float(), sigma=torch.from_numpy(sigma))
    single = MetricAccumulator("sceneflow", 40)
    for index in range(4):
        single.update(pred[index].astype(np.float32), gt[index].astype(np.float32), sigma=sigma[index])
    a, b = batched.compute(), single.compute()
    assert a.keys() == b.keys()
    for key in a:
        assert a[key] == pytest.approx(b[key], rel=1e-9, nan_ok=True), key
    assert "sparsification/ause" in a and list(batched.per_sample()) == ["000000", "000001", "000002", "000003"]


def test_sparsification_pools_scored_pixels_only() -> None:
    gt = np.array([[1.0, 2.0, np.nan, 500.0]])
    pred = np.array([[1.5, 4.0, 3.0, 0.0]])
    accumulator = MetricAccumulator("sceneflow", 192)
    accumulator.update(pred, gt, sigma=np.array([[1.0, 2.0, 3.0, 4.0]]))
    result = accumulator.sparsification()
    assert result.num_pixels == 2 and result.full_epe == pytest.approx((0.5 + 2.0) / 2)
    assert result.ause == pytest.approx(0.0, abs=1e-12)  # σ ranks these two errors correctly


def test_bad_input_is_named() -> None:
    accumulator = MetricAccumulator("kitti2015", 192)
    with pytest.raises(ValueError, match="padding"):
        accumulator.update(np.zeros((4, 5)), np.zeros((4, 6)))
    with pytest.raises(ValueError, match="noc_mask"):
        accumulator.update(np.zeros((4, 5)), np.zeros((4, 5)), noc_mask=np.zeros((4, 6), bool))
    accumulator.update(np.zeros((2, 2)), np.ones((2, 2)), name="x")
    with pytest.raises(ValueError, match="'x' was scored twice"):
        accumulator.update(np.zeros((2, 2)), np.ones((2, 2)), name="x")
    with pytest.raises(ValueError, match="sceneflow"):
        MetricAccumulator("kitti", 192)
    with pytest.raises(ValueError, match="no sigma"):
        accumulator.sparsification()


def test_empty_split_gives_nan_not_an_error() -> None:
    result = MetricAccumulator("sceneflow", 192).compute()
    assert result["num_images"] == 0 and math.isnan(result["epe"])


def test_format_table_and_json(tmp_path) -> None:
    rng = np.random.default_rng(8)
    pred, gt = _random_pair(rng, (2, 4, 5), 40)
    accumulator = MetricAccumulator("kitti2015", 40)
    accumulator.update(pred, gt, noc_mask=rng.random(gt.shape) < 0.7, sigma=rng.random(gt.shape), name=["p", "q"])
    report = accumulator.to_json_dict()
    table = format_table(report, title="KITTI test")
    assert "## KITTI test" in table and "official averaging: **pixel-pooled**" in table
    assert "| D1-all (Noc) [%] |" in table and "| metric | official | per-image | pixel-pooled |" in table
    d1 = report["metrics"]["d1_noc"]
    assert f"{100 * d1:.2f} %" in table
    report["metrics"]["not_a_number"] = float("nan")
    path = write_json(report, tmp_path / "out" / "metrics.json")
    loaded = json.loads(path.read_text())  # strict JSON: NaN written as null
    assert loaded["metrics"]["not_a_number"] is None
    assert loaded["official_averaging"] == "pixel_pooled" and set(loaded["per_sample"]) == {"p", "q"}
    assert loaded["metrics"]["epe"] == pytest.approx(report["metrics"]["epe"])
    assert len(loaded["sparsification"]["sigma_curve"]) == 100
    assert sorted(p.name for p in path.parent.iterdir()) == ["metrics.json"]  # no temporary left behind


def test_sparsification_result_is_refreshed_after_more_updates() -> None:
    accumulator = MetricAccumulator("synthetic", 64)
    gt = np.linspace(1, 50, 20).reshape(4, 5)
    accumulator.update(gt + 1.0, gt, sigma=np.ones_like(gt))
    first = accumulator.compute()["sparsification/num_pixels"]
    assert accumulator.sparsification() is accumulator.sparsification()  # cached between updates
    accumulator.update(gt + 2.0, gt, sigma=np.ones_like(gt))
    assert first == 20 and accumulator.compute()["sparsification/num_pixels"] == 40


# ---------------------------------------------------------------------- one-pass statistics (pixel_stats)


class _ReferenceAccumulator(MetricAccumulator):
    """The accumulator with the direct per-(region, metric) path: the numbers before the one-pass rewrite."""

    def _region_metrics(self, pred, gt, regions, error):  # type: ignore[override]
        return reference_region_metrics(pred, gt, regions, self.thresholds)


# Offsets that land exactly on the thresholds (1…5, 0.5) and on the D1 5 % boundary (gt 60 → 3, gt 80 → 4).
_BOUNDARY_OFFSETS = np.array([0.0, 0.5, -0.5, 1.0, -1.0, 2.0, 3.0, -3.0, 3.5, 4.0, -4.0, 5.0, 6.0, 100.0])
_BOUNDARY_GT = np.array([0.0, 1.0, 20.0, 60.0, 70.0, 80.0, 100.0, 120.0, 191.0, 191.5, 192.0, 250.0])


def _adversarial_image(
    rng: np.random.Generator, shape: tuple[int, ...], max_disp: int, dtype: type
) -> tuple[np.ndarray, np.ndarray]:
    """gt with NaN / negative / out-of-range pixels; errors on the threshold and D1 boundaries; a few
    non-finite predictions (their semantics must be kept too)."""
    gt = np.where(rng.random(shape) < 0.5, rng.choice(_BOUNDARY_GT, shape), rng.uniform(-2, max_disp * 1.3, shape))
    gt[rng.random(shape) < 0.1] = np.nan
    offsets = np.where(rng.random(shape) < 0.6, rng.choice(_BOUNDARY_OFFSETS, shape), rng.normal(0, 4, shape))
    pred = np.where(np.isfinite(gt), gt, 10.0) + offsets
    special = rng.random(shape)
    pred[special < 0.01] = np.nan
    pred[(special >= 0.01) & (special < 0.015)] = np.inf
    return pred.astype(dtype), gt.astype(dtype)


def _assert_same_results(new: dict[str, float], reference: dict[str, float]) -> None:
    """Same keys in the same order; EPE-based keys within 1e-12 (summation order), everything else exact."""
    assert list(new) == list(reference)
    for key, expected in reference.items():
        value = new[key]
        if math.isnan(expected):
            assert math.isnan(value), key
        elif "epe" in key.split("/"):  # epe, noc/epe/per_image, …
            assert math.isclose(value, expected, rel_tol=1e-12, abs_tol=1e-12), (key, value, expected)
        else:
            assert value == expected, (key, value, expected)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    benchmark=st.sampled_from(BENCHMARKS),
    masks=st.sampled_from(["none", "noc", "occ", "both"]),
    dtype=st.sampled_from([np.float32, np.float64]),
    with_sigma=st.booleans(),
)
def test_one_pass_statistics_give_the_reference_numbers(
    seed: int, benchmark: str, masks: str, dtype: type, with_sigma: bool
) -> None:
    """Every key of compute() and every per-image row equals the direct per-metric path (the oracle-tested
    functions of acfnet.functional.metrics applied per image and region)."""
    rng = np.random.default_rng(seed)
    max_disp = 192
    shape = (3, int(rng.integers(1, 9)), int(rng.integers(1, 11)))
    pred, gt = _adversarial_image(rng, shape, max_disp, dtype)
    occ = rng.random(shape) < 0.3
    noc = rng.random(shape) < 0.7  # "both": overlapping and uncovered pixels on purpose
    kwargs = {
        "none": {},
        "noc": {"noc_mask": noc},
        "occ": {"occ_mask": occ},
        "both": {"noc_mask": noc, "occ_mask": occ},
    }[masks]
    if with_sigma:
        kwargs["sigma"] = rng.random(shape).astype(dtype)
    fast = MetricAccumulator(benchmark, max_disp, thresholds=(3.0, 0.5, 1.0, 3.0) if seed % 3 == 0 else None)
    reference = _ReferenceAccumulator(benchmark, max_disp, thresholds=fast.thresholds)
    for accumulator in (fast, reference):
        accumulator.update(pred[:2], gt[:2], **{k: v[:2] for k, v in kwargs.items()})
        accumulator.update(pred[2], gt[2], **{k: v[2] for k, v in kwargs.items()})
    assert fast.per_sample().keys() == reference.per_sample().keys()
    for name, row in reference.per_sample().items():
        _assert_same_results(fast.per_sample()[name], row)
    _assert_same_results(fast.compute(), reference.compute())
    if with_sigma:  # the sparsification reservoir saw bit-identical (error, σ) pairs in the same order
        for a, b in zip(fast._sparsification.pairs(), reference._sparsification.pairs()):
            np.testing.assert_array_equal(a, b)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), dtype=st.sampled_from([np.float32, np.float64]))
def test_region_statistics_against_the_numpy_oracle(seed: int, dtype: type) -> None:
    """Counts and sums reproduce acfnet.reference.metrics per region, for overlapping and empty regions and
    unsorted / duplicate thresholds."""
    rng = np.random.default_rng(seed)
    shape = (1, int(rng.integers(1, 12)), int(rng.integers(1, 12)))
    pred, gt = _adversarial_image(rng, shape, 192, dtype)
    finite = np.isfinite(gt)
    regions = {
        "all": finite,
        "left": finite & (rng.random(shape) < 0.5),
        "right": finite & (rng.random(shape) < 0.5),
        "empty": np.zeros(shape, bool),
    }
    thresholds = (3.0, 0.5, 5.0, 1.0, 3.0, 2.0)
    stats = region_statistics(
        torch.from_numpy(pred), torch.from_numpy(gt), {k: torch.from_numpy(v) for k, v in regions.items()}, thresholds
    )
    assert list(stats) == list(regions)
    for name, mask in regions.items():
        assert stats[name].num_pixels == int(mask.sum())
        row = stats[name].metrics(thresholds)
        expected = {"epe": oracle.epe(pred, gt, mask)}
        expected.update({f"bad{tau:g}": oracle.bad_pixel_rate(pred, gt, mask, tau) for tau in thresholds})
        expected["d1"] = oracle.d1_rate(pred, gt, mask)
        assert list(row) == list(expected)
        for key, value in expected.items():
            if math.isnan(value):
                assert math.isnan(row[key]), (name, key)
            elif key == "epe":
                assert math.isclose(row[key], value, rel_tol=1e-12, abs_tol=1e-12), (name, key)
            else:
                assert row[key] == value, (name, key, row[key], value)


def test_predicates_are_those_of_the_metric_functions() -> None:
    """bad-τ and D1 predicates give bit-identical rates to acfnet.functional.metrics and the NumPy oracle on
    values exactly at the thresholds and at the 5 % boundary (float32 and float64 inputs)."""
    gt_values = np.repeat(_BOUNDARY_GT, _BOUNDARY_OFFSETS.size)
    pred_values = gt_values + np.tile(_BOUNDARY_OFFSETS, _BOUNDARY_GT.size)
    for dtype in (np.float32, np.float64):
        pred, gt = pred_values.astype(dtype), gt_values.astype(dtype)
        pred_t, gt_t = torch.from_numpy(pred), torch.from_numpy(gt)
        everything = torch.ones_like(gt_t, dtype=torch.bool)
        error = absolute_error(pred_t, gt_t)
        for tau in (0.5, 1.0, 2.0, 3.0, 4.0, 5.0):
            for subset in (slice(None), slice(0, 40), slice(40, None)):
                rate = bad_pixel_mask(error[subset], tau).double().mean().item()
                assert rate == torch_metrics.bad_pixel_rate(pred_t[subset], gt_t[subset], everything[subset], tau)
                assert rate == oracle.bad_pixel_rate(pred[subset], gt[subset], np.ones(gt[subset].shape, bool), tau)
        outlier = d1_outlier_mask(error, gt_t)
        assert outlier.double().mean().item() == torch_metrics.d1_rate(pred_t, gt_t, everything).item()
        assert outlier.double().mean().item() == oracle.d1_rate(pred, gt, np.ones(gt.shape, bool))
        # the 5 % rule decides these: |e| = 4 > 3 but 4 ≤ 0.05 · 80; |e| = 4 > 0.05 · 70 = 3.5
        assert not outlier[(gt_t == 80) & (pred_t == 84)].any() and outlier[(gt_t == 70) & (pred_t == 74)].all()


def test_region_statistics_many_thresholds_and_bad_masks() -> None:
    """More thresholds than a uint8 code holds (the int32 path) and masks that are not bool name the region."""
    gt = torch.linspace(0, 100, 60, dtype=torch.float64).reshape(1, 6, 10)
    pred = gt + torch.linspace(-12, 12, 60, dtype=torch.float64).reshape(1, 6, 10)
    thresholds = tuple(0.5 * k for k in range(40))
    regions = {"a": torch.ones_like(gt, dtype=torch.bool), "b": gt > 50, "c": gt < 20}
    stats = region_statistics(pred, gt, regions, thresholds)
    error = (pred - gt).abs()
    for name, mask in regions.items():
        assert stats[name].num_bad == tuple(int(((error > tau) & mask).sum()) for tau in thresholds)
        assert stats[name].num_d1 == int((d1_outlier_mask(error, gt) & mask).sum())
        assert stats[name].abs_error_sum == pytest.approx(float(error[mask].sum()), rel=1e-12)
    with pytest.raises(ValueError, match="region 'b' must be a bool mask"):
        region_statistics(pred, gt, {"a": regions["a"], "b": regions["b"].double()}, thresholds)
    with pytest.raises(ValueError, match="thresholds"):
        stats["a"].metrics((1.0, 2.0))
