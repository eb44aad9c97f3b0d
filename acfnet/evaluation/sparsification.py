"""Sparsification curves and AUSE (Ilg et al., ECCV 2018), as used in the paper's Fig. 8.

For scored pixels with end-point error ``e_p = |d̂_p − d_gt,p|`` and uncertainty ``σ_p``, each curve removes
the share ``f`` of the pixels in some order and gives the EPE of the rest divided by the EPE of all: the **σ
curve** removes the largest σ first, the **oracle curve** the largest errors (the lower bound), the **random
curve** a seeded random order. **AUSE** is the trapezoid-rule area of ``σ curve − oracle curve`` over
``f = 0, 0.01, …, 0.99``. Removal is fractional and tie-aware: the kept error sum is the cumulative sum in
removal order interpolated across whole groups of equal keys, so a constant σ gives exactly 1 everywhere and
nothing depends on sort stability. :class:`SparsificationAccumulator` pools the pairs of a split in a
bottom-k reservoir, a uniform sample of at most ``max_pixels`` pairs (exact below that).
Definitions, the halving share and the sampling error: docs/evaluation.md, "Sparsification and AUSE".
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np
import torch

DEFAULT_FRACTIONS = np.arange(100, dtype=np.float64) / 100.0
"""Removed shares 0.00, 0.01, …, 0.99."""

DEFAULT_MAX_PIXELS = 2_000_000


@dataclass(frozen=True)
class SparsificationCurve:
    """``values[i]`` = EPE of the pixels left after removing the share ``fractions[i]`` / EPE of all."""

    fractions: np.ndarray
    values: np.ndarray


@dataclass(frozen=True)
class SparsificationResult:
    """Curves and summary numbers of one sparsification analysis (all normalised by ``full_epe``)."""

    sigma: SparsificationCurve
    oracle: SparsificationCurve
    random: SparsificationCurve
    ause: float
    """Area between the σ curve and the oracle curve (≥ 0 up to sampling; 0 = σ ranks like the error)."""
    random_ause: float
    """Area between the random curve and the oracle curve: the AUSE of an uncertainty that knows nothing
    (σ is informative when ``ause < random_ause``)."""
    fraction_to_halve_epe: float
    """Smallest removed share (by σ) with normalised EPE ≤ 0.5; NaN if never reached."""
    oracle_fraction_to_halve_epe: float
    full_epe: float
    num_pixels: int
    """Pixels the curves were computed from (the sample size when a reservoir was used)."""
    num_pixels_seen: int = field(default=0)
    """Pixels offered in total (≥ num_pixels)."""

    def as_metrics(self, prefix: str = "sparsification/") -> dict[str, float]:
        """Flat scalar summary for metric dicts / trackers: ``{prefix}{field}`` for every field but the curves."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        return {f"{prefix}{name}": float(v) for name, v in values.items() if not isinstance(v, SparsificationCurve)}

    def as_dict(self) -> dict[str, object]:
        """JSON-ready dict with the curves as lists."""
        return {
            "fractions": self.sigma.fractions.tolist(),
            "sigma_curve": self.sigma.values.tolist(),
            "oracle_curve": self.oracle.values.tolist(),
            "random_curve": self.random.values.tolist(),
            **self.as_metrics(prefix=""),
        }


def _as_flat_float64(values: np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(values, torch.Tensor):
        values = values.detach().to(torch.float64).cpu().numpy()
    return np.asarray(values, dtype=np.float64).reshape(-1)


def _finite_pairs(
    errors: np.ndarray | torch.Tensor, sigma: np.ndarray | torch.Tensor, where: str
) -> tuple[np.ndarray, np.ndarray]:
    """Flat float64 ``(errors, σ)`` without the pairs where either is non-finite (ValueError if sizes differ)."""
    err, unc = _as_flat_float64(errors), _as_flat_float64(sigma)
    if err.shape != unc.shape:
        raise ValueError(f"{where}: {err.size} errors but {unc.size} σ values; pass the same pixels of both maps")
    keep = np.isfinite(err) & np.isfinite(unc)
    return err[keep], unc[keep]


def _check_fractions(fractions: np.ndarray) -> np.ndarray:
    fractions = np.asarray(fractions, dtype=np.float64)
    if fractions.ndim != 1 or fractions.size < 2:
        raise ValueError("sparsification fractions: need a 1-D array of at least two removed shares")
    if np.any(np.diff(fractions) <= 0) or fractions[0] < 0 or fractions[-1] >= 1:
        raise ValueError(
            "sparsification fractions: removed shares must increase strictly within [0, 1) "
            f"(got {fractions[:3]} … {fractions[-3:]}); f = 1 would leave no pixel"
        )
    return fractions


def _curve_from_order_keys(errors: np.ndarray, removal_keys: np.ndarray, fractions: np.ndarray) -> SparsificationCurve:
    """Remove the pixels with the largest ``removal_keys`` first (fractional and tie-aware: module docstring)."""
    count = errors.size
    order = np.argsort(removal_keys, kind="stable")  # ascending: kept first, removed last
    sorted_keys = removal_keys[order]
    cumulative = np.concatenate([[0.0], np.cumsum(errors[order])])  # cumulative[k] = sum of first k kept
    # Positions where a tie group ends (k such that keys[k-1] != keys[k]) plus 0 and N: interpolate across
    # whole tie groups only.
    group_ends = np.concatenate([[0], np.flatnonzero(np.diff(sorted_keys) != 0) + 1, [count]])
    kept = (1.0 - fractions) * count
    kept_sum = np.interp(kept, group_ends.astype(np.float64), cumulative[group_ends])
    total = cumulative[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        values = (kept_sum / kept) / (total / count)
    return SparsificationCurve(fractions=fractions.copy(), values=values)


def sparsification_curve(
    errors: np.ndarray | torch.Tensor,
    uncertainty: np.ndarray | torch.Tensor,
    fractions: np.ndarray = DEFAULT_FRACTIONS,
) -> SparsificationCurve:
    """σ curve: remove the most uncertain pixels first. ``errors`` and ``uncertainty`` are per-pixel, same
    number of elements (any shape; flattened). Non-finite entries in either are dropped."""
    err, unc = _finite_pairs(errors, uncertainty, "sparsification")
    return _curve_from_order_keys(err, unc, _check_fractions(fractions))


def oracle_curve(errors: np.ndarray | torch.Tensor, fractions: np.ndarray = DEFAULT_FRACTIONS) -> SparsificationCurve:
    """Oracle curve: remove the pixels with the largest true error first (the best any σ can do)."""
    err = _as_flat_float64(errors)
    err = err[np.isfinite(err)]
    return _curve_from_order_keys(err, err, _check_fractions(fractions))


def random_curve(
    errors: np.ndarray | torch.Tensor, fractions: np.ndarray = DEFAULT_FRACTIONS, *, seed: int = 0
) -> SparsificationCurve:
    """Random curve: remove pixels in a seeded random order (expectation 1 at every fraction)."""
    err = _as_flat_float64(errors)
    err = err[np.isfinite(err)]
    keys = np.random.default_rng(seed).permutation(err.size).astype(np.float64)
    return _curve_from_order_keys(err, keys, _check_fractions(fractions))


def area_between(curve: SparsificationCurve, reference: SparsificationCurve) -> float:
    """Trapezoid-rule area of ``curve − reference`` over the removed fractions (AUSE: σ curve − oracle curve)."""
    if not np.array_equal(curve.fractions, reference.fractions):
        raise ValueError("sparsification: the two curves were computed at different removed fractions")
    difference = curve.values - reference.values
    widths = np.diff(curve.fractions)
    return float(np.sum(0.5 * (difference[1:] + difference[:-1]) * widths))


def fraction_to_halve_epe(curve: SparsificationCurve, level: float = 0.5) -> float:
    """Smallest removed share at which the normalised EPE is ≤ ``level`` (default 0.5: EPE halved).

    Between the last step above ``level`` and the first step at or below it, the curve is taken as linear
    and the crossing interpolated. Returns ``fractions[0]`` if the curve starts at or below ``level``, and
    NaN if it never gets there (or is undefined, e.g. zero full EPE).
    """
    values = np.asarray(curve.values, dtype=np.float64)
    fractions = np.asarray(curve.fractions, dtype=np.float64)
    below = np.flatnonzero(np.isfinite(values) & (values <= level))
    if below.size == 0:
        return float("nan")
    first = int(below[0])
    if first == 0:
        return float(fractions[0])
    f0, f1 = fractions[first - 1], fractions[first]
    v0, v1 = values[first - 1], values[first]
    if not np.isfinite(v0) or v0 == v1:
        return float(f1)
    return float(f0 + (v0 - level) * (f1 - f0) / (v0 - v1))


def sparsification(
    errors: np.ndarray | torch.Tensor,
    uncertainty: np.ndarray | torch.Tensor,
    *,
    fractions: np.ndarray = DEFAULT_FRACTIONS,
    seed: int = 0,
    num_pixels_seen: int | None = None,
) -> SparsificationResult:
    """The full analysis (σ, oracle and random curves, AUSE, halving fractions) of per-pixel pairs."""
    err, unc = _finite_pairs(errors, uncertainty, "sparsification")
    fractions = _check_fractions(fractions)
    sigma = _curve_from_order_keys(err, unc, fractions)
    oracle = _curve_from_order_keys(err, err, fractions)
    rand = random_curve(err, fractions, seed=seed)
    return SparsificationResult(
        sigma=sigma,
        oracle=oracle,
        random=rand,
        ause=area_between(sigma, oracle),
        random_ause=area_between(rand, oracle),
        fraction_to_halve_epe=fraction_to_halve_epe(sigma),
        oracle_fraction_to_halve_epe=fraction_to_halve_epe(oracle),
        full_epe=float(err.mean()) if err.size else float("nan"),
        num_pixels=int(err.size),
        num_pixels_seen=int(err.size if num_pixels_seen is None else num_pixels_seen),
    )


class SparsificationAccumulator:
    """Pool per-pixel ``(σ, error)`` pairs over a split with a bounded-memory uniform sample.

    ``update(errors, sigma)`` takes the scored pixels of one image or batch (any matching shapes; non-finite
    pairs dropped). Memory is ``O(max_pixels)``: a bottom-k reservoir (module docstring), deterministic for a
    given ``seed`` and update order. ``max_pixels=None`` keeps every pair (exact; memory grows with the split).
    """

    def __init__(self, max_pixels: int | None = DEFAULT_MAX_PIXELS, *, seed: int = 0) -> None:
        if max_pixels is not None and max_pixels < 2:
            raise ValueError(f"SparsificationAccumulator(max_pixels={max_pixels}): need at least 2 pixels")
        self.max_pixels = max_pixels
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self._keys = np.empty(0, dtype=np.float64)
        self._errors = np.empty(0, dtype=np.float32)
        self._sigma = np.empty(0, dtype=np.float32)
        self._chunks: list[tuple[np.ndarray, np.ndarray]] = []  # every pair, when max_pixels is None
        self.num_pixels_seen = 0

    def update(self, errors: np.ndarray | torch.Tensor, sigma: np.ndarray | torch.Tensor) -> None:
        """Add the pairs of one image / batch (errors ``|d̂ − d_gt|`` and σ of the scored pixels)."""
        err, unc = _finite_pairs(errors, sigma, "SparsificationAccumulator.update")
        err, unc = err.astype(np.float32), unc.astype(np.float32)
        self.num_pixels_seen += int(err.size)
        if self.max_pixels is None:
            self._chunks.append((err, unc))
            return
        keys = self._rng.random(err.size)
        if self._keys.size >= self.max_pixels:  # full: only keys below the largest held one can enter
            candidate = keys < self._keys.max()
            keys, err, unc = keys[candidate], err[candidate], unc[candidate]
        if keys.size == 0:
            return
        held = (self._keys, self._errors, self._sigma)
        merged = [np.concatenate(pair) for pair in zip(held, (keys, err, unc))]
        if merged[0].size > self.max_pixels:
            chosen = np.argpartition(merged[0], self.max_pixels - 1)[: self.max_pixels]
            merged = [array[chosen] for array in merged]
        self._keys, self._errors, self._sigma = merged

    @property
    def num_pixels(self) -> int:
        """Pairs currently held."""
        return int(self._errors.size) + sum(err.size for err, _ in self._chunks)

    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """The held ``(errors, sigma)`` as float32 1-D arrays (a uniform sample of all pairs seen); new arrays."""
        errors, sigma = zip((self._errors, self._sigma), *self._chunks)
        return np.concatenate(errors), np.concatenate(sigma)

    def compute(self, fractions: np.ndarray = DEFAULT_FRACTIONS) -> SparsificationResult:
        """Curves and AUSE of the pooled (sampled) pairs."""
        errors, sigma = self.pairs()
        return sparsification(errors, sigma, fractions=fractions, seed=self.seed, num_pixels_seen=self.num_pixels_seen)
