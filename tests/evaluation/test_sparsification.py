"""Sparsification curves, AUSE and the pooled reservoir (Ilg et al. 2018; the paper's Fig. 8)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from acfnet.evaluation.sparsification import (
    SparsificationAccumulator,
    SparsificationCurve,
    area_between,
    fraction_to_halve_epe,
    oracle_curve,
    random_curve,
    sparsification,
    sparsification_curve,
)


def test_hand_computed_curve() -> None:
    errors = np.array([1.0, 2.0, 3.0, 4.0])  # full EPE 2.5
    sigma = np.array([4.0, 3.0, 2.0, 1.0])  # the most uncertain pixel has the smallest error
    fractions = np.array([0.0, 0.25, 0.5, 0.75])
    curve = sparsification_curve(errors, sigma, fractions)
    # removing σ = 4 (err 1), then σ = 3 (err 2), then σ = 2 (err 3)
    np.testing.assert_allclose(curve.values, [1.0, 3.0 / 2.5, 3.5 / 2.5, 4.0 / 2.5])
    oracle = oracle_curve(errors, fractions)
    np.testing.assert_allclose(oracle.values, [1.0, 2.0 / 2.5, 1.5 / 2.5, 1.0 / 2.5])
    # fractional removal: 12.5 % of 4 pixels = half of the σ = 4 pixel
    half = sparsification_curve(errors, sigma, np.array([0.0, 0.125]))
    assert half.values[1] == pytest.approx(((10.0 - 0.5) / 3.5) / 2.5)


def test_ties_in_sigma_give_the_expectation() -> None:
    rng = np.random.default_rng(0)
    errors = rng.exponential(size=1000)
    constant = sparsification_curve(errors, np.ones_like(errors))
    np.testing.assert_allclose(constant.values, 1.0, atol=1e-12)
    # two tie groups: the removed half-group contributes its mean
    errors = np.array([1.0, 3.0, 10.0, 20.0])
    sigma = np.array([1.0, 1.0, 2.0, 2.0])
    curve = sparsification_curve(errors, sigma, np.array([0.0, 0.25, 0.5]))
    np.testing.assert_allclose(curve.values, [1.0, ((34.0 - 15.0) / 3.0) / 8.5, 2.0 / 8.5])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 400))
def test_oracle_is_a_lower_bound_and_ause_nonnegative(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    errors = rng.exponential(size=n)
    sigma = errors * rng.uniform(0.2, 5.0, size=n) + rng.normal(0.0, 0.5, size=n)
    result = sparsification(errors, sigma, seed=seed)
    assert np.all(result.oracle.values <= result.sigma.values + 1e-9)
    assert np.all(result.oracle.values <= result.random.values + 1e-9)
    assert result.ause >= -1e-12
    assert result.sigma.values[0] == pytest.approx(1.0)
    # the oracle curve never increases
    assert np.all(np.diff(result.oracle.values) <= 1e-9)


def test_perfect_sigma_has_zero_ause() -> None:
    rng = np.random.default_rng(1)
    errors = rng.exponential(size=5000)
    assert sparsification(errors, errors).ause == pytest.approx(0.0, abs=1e-12)
    # any strictly increasing function of the error ranks the same
    assert sparsification(errors, np.log1p(errors) * 3 + 1).ause == pytest.approx(0.0, abs=1e-12)
    # an anti-correlated σ is much worse than random
    anti = sparsification(errors, -errors)
    assert anti.ause > sparsification(errors, rng.random(errors.size)).ause > 0.1


def test_random_curve_is_near_one_and_seeded() -> None:
    errors = np.random.default_rng(2).exponential(size=200_000)
    curve = random_curve(errors, seed=3)
    assert np.max(np.abs(curve.values[:90] - 1.0)) < 0.05
    np.testing.assert_array_equal(curve.values, random_curve(errors, seed=3).values)


def test_fraction_to_halve_epe_interpolates() -> None:
    curve = SparsificationCurve(np.array([0.0, 0.1, 0.2, 0.3]), np.array([1.0, 0.6, 0.4, 0.2]))
    assert fraction_to_halve_epe(curve) == pytest.approx(0.15)
    exact = SparsificationCurve(np.array([0.0, 0.1, 0.2]), np.array([1.0, 0.5, 0.3]))
    assert fraction_to_halve_epe(exact) == pytest.approx(0.1)
    never = SparsificationCurve(np.array([0.0, 0.5]), np.array([1.0, 0.8]))
    assert np.isnan(fraction_to_halve_epe(never))
    assert fraction_to_halve_epe(curve, level=0.3) == pytest.approx(0.25)


def test_fraction_to_halve_on_a_crafted_error_distribution() -> None:
    # 10 % of the pixels carry 90 % of the error and are exactly the most uncertain ones: removing
    # 10 % leaves EPE 0.1 · total / 0.9 N → normalised 0.111; the crossing of 0.5 lies in [0.05, 0.06]
    errors = np.concatenate([np.full(900, 1.0), np.full(100, 81.0)])  # full EPE = 9
    sigma = errors.copy()
    result = sparsification(errors, sigma)
    share = result.fraction_to_halve_epe
    # analytic: removing a share f ≤ 0.1 of big pixels → (9000 − 81·1000 f) / ((1 − f)·1000) / 9 = 0.5
    analytic = (9000.0 - 4500.0) / (81000.0 - 4500.0)
    assert share == pytest.approx(analytic, abs=2e-3)
    assert result.oracle_fraction_to_halve_epe == pytest.approx(share)


def test_ause_rejects_different_fraction_grids() -> None:
    a = SparsificationCurve(np.array([0.0, 0.5]), np.array([1.0, 1.0]))
    b = SparsificationCurve(np.array([0.0, 0.4]), np.array([1.0, 1.0]))
    with pytest.raises(ValueError, match="different removed fractions"):
        area_between(a, b)


def test_invalid_fractions_are_refused() -> None:
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        sparsification_curve(np.ones(3), np.ones(3), np.array([0.0, 1.0]))


@pytest.mark.parametrize(
    ("where", "call"),
    [
        ("sparsification", lambda e, s: sparsification_curve(e, s)),
        ("sparsification", lambda e, s: sparsification(e, s)),
        ("SparsificationAccumulator.update", lambda e, s: SparsificationAccumulator().update(e, s)),
    ],
)
def test_pairs_of_different_sizes_are_refused(where, call) -> None:
    with pytest.raises(ValueError, match=rf"^{where}: 3 errors but 2 σ values; pass the same pixels"):
        call(np.ones(3), np.ones(2))


def test_non_finite_pairs_are_dropped_everywhere() -> None:
    errors = np.array([1.0, np.nan, 3.0, 2.0, 5.0])
    sigma = np.array([3.0, 1.0, np.inf, 2.0, 1.0])
    accumulator = SparsificationAccumulator()
    accumulator.update(errors, sigma)
    assert accumulator.num_pixels_seen == 3
    np.testing.assert_array_equal(accumulator.pairs()[0], np.array([1.0, 2.0, 5.0], dtype=np.float32))
    direct = sparsification(errors, sigma)
    assert direct.num_pixels == 3 and direct.full_epe == pytest.approx(8.0 / 3.0)
    np.testing.assert_allclose(sparsification_curve(errors, sigma).values, direct.sigma.values)


def test_reservoir_matches_the_full_computation() -> None:
    rng = np.random.default_rng(4)
    exact = SparsificationAccumulator(max_pixels=None)
    sampled = SparsificationAccumulator(max_pixels=40_000, seed=5)
    for _ in range(20):  # 20 "images" of 10,000 pixels with image-dependent difficulty
        scale = rng.uniform(0.2, 3.0)
        errors = rng.exponential(scale, size=10_000)
        sigma = errors + rng.exponential(1.0, size=errors.size)
        exact.update(errors, sigma)
        sampled.update(torch.from_numpy(errors), torch.from_numpy(sigma))
    assert sampled.num_pixels == 40_000 and sampled.num_pixels_seen == 200_000
    full, approx = exact.compute(), sampled.compute()
    assert full.num_pixels == 200_000
    assert approx.ause == pytest.approx(full.ause, abs=0.01)
    assert approx.fraction_to_halve_epe == pytest.approx(full.fraction_to_halve_epe, abs=0.01)
    assert np.max(np.abs(approx.sigma.values - full.sigma.values)[:95]) < 0.03
    assert approx.full_epe == pytest.approx(full.full_epe, rel=0.02)


def test_reservoir_is_exact_while_not_full() -> None:
    rng = np.random.default_rng(6)
    errors, sigma = rng.exponential(size=3000), rng.random(3000)
    accumulator = SparsificationAccumulator(max_pixels=5000)
    accumulator.update(errors[:1000], sigma[:1000])
    accumulator.update(errors[1000:], sigma[1000:])
    direct = sparsification(errors.astype(np.float32), sigma.astype(np.float32))
    np.testing.assert_allclose(accumulator.compute().sigma.values, direct.sigma.values, rtol=1e-12)
    # non-finite pairs are dropped, not propagated
    accumulator.update(np.array([np.nan, 1.0]), np.array([1.0, np.inf]))
    assert accumulator.num_pixels == 3000


def test_random_ause_is_the_uninformed_reference() -> None:
    # Errors 1 … 1000: an uncertainty equal to the error ranks like the oracle (AUSE 0), a constant one
    # like chance (the random curve); the random AUSE is the same area computed from the random curve.
    errors = np.arange(1.0, 1001.0)
    informed = sparsification(errors, errors)
    uninformed = sparsification(errors, np.ones_like(errors))
    assert informed.ause == pytest.approx(0.0, abs=1e-12)
    expected = float(np.sum(0.5 * np.diff(informed.random.fractions)
                            * ((informed.random.values - informed.oracle.values)[1:]
                               + (informed.random.values - informed.oracle.values)[:-1])))
    assert informed.random_ause == pytest.approx(expected)
    assert informed.random_ause > 0.2  # a wide error spread: chance is far from the oracle
    assert uninformed.ause == pytest.approx(uninformed.random_ause, rel=0.1)
    assert informed.as_metrics()["sparsification/random_ause"] == informed.random_ause


def test_package_exports_are_the_functions_not_their_modules() -> None:
    """acfnet.evaluation exports lazily; ``sparsification`` shares its module's name and must stay the function
    once that module is imported (benchmarks imports it)."""
    import types

    import acfnet.evaluation
    import acfnet.evaluation.benchmarks  # imports acfnet.evaluation.sparsification

    assert acfnet.evaluation.sparsification is sparsification
    for name in acfnet.evaluation.__all__:
        value = getattr(acfnet.evaluation, name)
        assert not isinstance(value, types.ModuleType), name
        assert getattr(value, "__module__", "acfnet.evaluation").startswith("acfnet.evaluation"), name


def test_a_sampled_accumulator_keeps_pairs_that_arrive_one_pixel_at_a_time():
    """Below its capacity the bottom-k reservoir holds every pair, however small the updates (a batch whose
    validity mask leaves one pixel is still scored)."""
    accumulator = SparsificationAccumulator(max_pixels=10, seed=0)
    for value in (0.5, 1.5, 2.5):
        accumulator.update(np.array([value]), np.array([value + 1.0]))
    errors, sigma = accumulator.pairs()
    assert sorted(errors.tolist()) == [0.5, 1.5, 2.5]
    assert sorted(sigma.tolist()) == [1.5, 2.5, 3.5]
    assert accumulator.num_pixels_seen == 3
