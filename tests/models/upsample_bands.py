"""Test helper: the upsampled cost volume in horizontal bands, built on ``CostUpsampler.upsample_rows``.

Production code (``StereoModel``'s banded heads) calls ``upsample_rows`` directly; this iterator is how the
tests check that bands tile the volume, carry a halo and stay differentiable.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import NamedTuple

import torch

from acfnet.models.upsample import CostUpsampler, _check_chunk_rows, _check_volume


class UpsampledBand(NamedTuple):
    """One horizontal band of an upsampled cost volume, as yielded by :func:`iter_bands`.

    ``rows``: the full-resolution rows this band is responsible for (``slice(start, stop)`` over H; the bands
    of one call tile ``[0, H)`` without overlap). ``output``: ``[B, 1, D, rows + halo, W]``, the upsampled rows
    ``[start - halo, stop + halo)`` clipped to ``[0, H)``; identical (to float tolerance) to the same rows of the
    unchunked ``forward``. It may be a non-contiguous view along H. ``core``: the slice of ``output``'s H axis
    that holds ``rows`` (drop the halo of a result with ``result[..., band.core, :]``).
    """

    rows: slice
    output: torch.Tensor
    core: slice


def iter_bands(upsampler: CostUpsampler, x: torch.Tensor, chunk_rows: int, halo: int = 0,
               size: Sequence[int] | None = None) -> Iterator[UpsampledBand]:
    """Yield ``upsampler(x, size)`` in horizontal bands of ``chunk_rows`` full-resolution rows.

    ``halo`` extra rows above and below each band (clipped at the image border) are included in
    ``band.output``: a 3×3 spatial kernel such as CENet's needs ``halo=1``; a per-pixel op such as the soft
    argmin (Eq. 1) needs ``halo=0``. Bands are differentiable.
    """
    who = type(upsampler).__name__
    _check_volume(x, who)
    _check_chunk_rows(chunk_rows, f"{who}.iter_bands")
    if chunk_rows is None:
        raise ValueError(f"{who}.iter_bands: chunk_rows is required (got None)")
    if isinstance(halo, bool) or not isinstance(halo, int) or halo < 0:
        raise ValueError(f"{who}.iter_bands: halo must be an int >= 0, got {halo!r}")
    full_rows = upsampler.output_size(x, size)[1]
    for start in range(0, full_rows, chunk_rows):
        stop = min(start + chunk_rows, full_rows)
        lo, hi = max(start - halo, 0), min(stop + halo, full_rows)
        yield UpsampledBand(rows=slice(start, stop), output=upsampler.upsample_rows(x, lo, hi, size),
                            core=slice(start - lo, stop - lo))
