"""Upsampling of 1/4-resolution cost volumes to full resolution: ``[B, 1, d, h, w] -> [B, 1, D, H, W]``.

AcfNet (paper Table B; docs/conventions.md "Architecture") upsamples every 1/4-resolution cost volume with a learned
``nn.ConvTranspose3d(1, 1, kernel_size=8, stride=4, padding=2, bias=False)``; the PSMNet baseline uses trilinear
interpolation. Both live here behind one call signature so that the model composer treats them alike::

    upsampler(x, size=None, chunk_rows=None) -> [B, 1, D, H, W]          (D = 4d, H = 4h, W = 4w)
    upsampler.upsample_rows(x, start, stop, size=None) -> [B, 1, D, stop - start, W]  (exact output rows)

``x.squeeze(1)`` of the result is the cost volume ``[B, D, H, W]`` of conventions "Layouts": contiguous, or, for a
:class:`FastDeconvUpsample` after ``use_channels_last()`` (``prepare_model`` with ``model.channels_last``), a
``channels_last`` ``[B, D, H, W]`` (D innermost in memory; same values).

``nn.ConvTranspose3d`` on CPU runs through ``slow_conv_transpose3d``, whose column buffer peaks at many times
the output; :class:`FastDeconvUpsample` computes the same function as banded window matmuls (per band of rows,
the copied ``3 × 3 × (E + 2)`` input windows times :func:`window_matrix`, then one interleaving copy). The
derivation and the precision policy: docs/model.md, "The learned upsampling as banded matmuls"; in short, fp64
and fp32 inputs run in their own dtype, bf16/fp16 (and fp32 under ``torch.autocast``) in fp32, rounded once to
the output dtype that ``nn.ConvTranspose3d`` would return. Benchmark: ``python -m acfnet.bench upsample``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "CostUpsampler",
    "FastDeconvUpsample",
    "TrilinearUpsample",
]

_LOW_PRECISION = (torch.bfloat16, torch.float16)


def _check_volume(x: torch.Tensor, who: str) -> None:
    if not isinstance(x, torch.Tensor) or x.dim() != 5 or x.shape[1] != 1:
        got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(
            f"{who}: expected a 1/4-resolution cost volume [B, 1, d, h, w] (one channel; unsqueeze(1) a "
            f"[B, d, h, w] volume), got {got}"
        )
    if min(x.shape[2:]) < 1 or x.shape[0] < 1:
        raise ValueError(f"{who}: every dimension of the input must be >= 1, got {tuple(x.shape)}")


def _check_chunk_rows(chunk_rows: int | None, who: str) -> None:
    if chunk_rows is not None and (isinstance(chunk_rows, bool) or not isinstance(chunk_rows, int)
                                   or chunk_rows < 1):
        raise ValueError(f"{who}: chunk_rows must be a positive int (full-resolution rows) or None, "
                         f"got {chunk_rows!r}")


class CostUpsampler(nn.Module):
    """Common interface of the cost-volume upsamplers: ``[B, 1, d, h, w] -> [B, 1, D, H, W]``.

    Subclasses implement the three methods; :meth:`upsample_rows` gives full-resolution rows ``[start, stop)``
    of the output exactly as :meth:`forward` does, for the model's banded heads.
    """

    def output_size(self, x: torch.Tensor, size: Sequence[int] | None = None) -> tuple[int, int, int]:
        """The full-resolution ``(D, H, W)`` of the output for input ``x`` ``[B, 1, d, h, w]``."""
        raise NotImplementedError

    def upsample_rows(self, x: torch.Tensor, start: int, stop: int,
                      size: Sequence[int] | None = None) -> torch.Tensor:
        """Full-resolution rows ``[start, stop)`` of the output: ``[B, 1, D, stop - start, W]``."""
        raise NotImplementedError

    def forward(self, x: torch.Tensor, size: Sequence[int] | None = None,
                chunk_rows: int | None = None) -> torch.Tensor:
        """Upsample ``x`` ``[B, 1, d, h, w]`` to a contiguous ``[B, 1, D, H, W]``."""
        raise NotImplementedError

    def _checked_rows(self, x: torch.Tensor, start: int, stop: int,
                      size: Sequence[int] | None) -> tuple[int, int, int]:
        """:meth:`output_size`, after checking that ``[start, stop)`` is a non-empty range of its rows."""
        full = self.output_size(x, size)
        if not 0 <= start < stop <= full[1]:
            raise ValueError(f"{type(self).__name__}.upsample_rows: need 0 <= start < stop <= {full[1]}, "
                             f"got [{start}, {stop})")
        return full


# -------------------------------------------------- Learned transposed convolution, banded window matmuls


def axis_taps(stride: int) -> list[list[int]]:
    """Per axis, ``taps[r][t]``: the kernel index ``j`` that joins output phase ``r`` to window offset ``t``.

    With the input zero-padded by one sample each side (``xp[a] = x[a − 1]``), output ``o = s·q + r`` of the
    transposed convolution (stride ``s``, kernel ``2s``, padding ``s/2``) reads ``xp[q + t]`` for ``t ∈ {0, 1, 2}``
    with ``j = s(1 − t) + r + s/2`` when that lies in ``[0, 2s)``, and ``−1`` (no tap) otherwise: for ``s = 4``,
    ``t = 0`` only for ``r < 2`` (``j = r + 6``), ``t = 1`` always (``j = r + 2``), ``t = 2`` only for ``r ≥ 2``
    (``j = r − 2``). Every output sample therefore has two taps per axis, eight in 3D.
    """
    half = stride // 2
    return [[j if 0 <= (j := stride * (1 - t) + r + half) < 2 * stride else -1 for t in range(3)]
            for r in range(stride)]


def _chunk_length(n: int) -> int:
    """Input samples of the innermost output axis per matmul row: the largest divisor of ``n`` up to 4."""
    return max(e for e in (4, 3, 2, 1) if n % e == 0)


def window_matrix_index(stride: int, chunk: int) -> torch.Tensor:
    """``[9·(chunk + 2), s²·chunk·s]`` indices into the flattened kernel ``[k1, k2, k3]`` (``k = 2s``), or ``(2s)³``
    (a zero appended to it) where there is no tap.

    Row ``(t1, t2, u)``: the input window sample at offsets ``t1, t2 ∈ {0, 1, 2}`` on the two outer axes and
    ``u ∈ [0, chunk + 2)`` on the innermost axis. Column ``(r1, r2, e, r3)``: the output at phases ``r1, r2`` of
    the outer axes and at position ``s·e + r3`` of the chunk's ``s·chunk`` innermost outputs. The entry is the
    weight ``w[j1, j2, j3]`` with ``j = taps[r][t]`` (:func:`axis_taps`) and ``t3 = u − e``.
    """
    taps = torch.tensor(axis_taps(stride))                   # [r, t], −1 where there is no tap
    k = 2 * stride

    def axis(size: int, dim: int) -> torch.Tensor:           # arange along one of the 7 index dimensions
        return torch.arange(size).view([size if i == dim else 1 for i in range(7)])

    t1, t2, u = axis(3, 0), axis(3, 1), axis(chunk + 2, 2)
    r1, r2, e, r3 = axis(stride, 3), axis(stride, 4), axis(chunk, 5), axis(stride, 6)
    t3 = u - e
    j1, j2 = taps[r1, t1], taps[r2, t2]
    j3 = torch.where((t3 >= 0) & (t3 <= 2), taps[r3, t3.clamp(0, 2)], -1)
    tap = (j1 >= 0) & (j2 >= 0) & (j3 >= 0)
    index = torch.where(tap, (j1 * k + j2) * k + j3, k**3)
    return index.reshape(9 * (chunk + 2), stride**3 * chunk)


_WINDOW_INDEX: dict[tuple[int, int, str], torch.Tensor] = {}


def window_matrix(weight: torch.Tensor, stride: int, chunk: int, axes: Sequence[int]) -> torch.Tensor:
    """The transposed convolution as one dense matrix from an input window to a block of outputs.

    ``weight``: ``[1, 1, 2s, 2s, 2s]`` (``nn.ConvTranspose3d(1, 1, 2s, stride=s, padding=s/2)`` layout, axes
    D, H, W). ``axes``: the order ``(outer, middle, inner)`` of the spatial axes (0 = D, 1 = H, 2 = W) in the
    memory of the output; the innermost one is the one chunked. Returns ``[9·(chunk + 2), s³·chunk]``, rows and
    columns as in :func:`window_matrix_index`. Differentiable in ``weight`` (an indexing of it).
    """
    key = (stride, chunk, str(weight.device))
    if key not in _WINDOW_INDEX:
        # a normal tensor even when first built under torch.inference_mode (evaluation), so that training
        # can save it for backward later
        with torch.inference_mode(False):
            _WINDOW_INDEX[key] = window_matrix_index(stride, chunk).to(weight.device)
    index = _WINDOW_INDEX[key]
    flat = weight.reshape(weight.shape[-3:]).permute(*axes).reshape(-1)
    return torch.cat([flat, flat.new_zeros(1)])[index]


#: memory orders of the output's spatial axes (D = 0, H = 1, W = 2), outer to inner, by output memory format
_AXES = {"contiguous": (0, 1, 2), "channels_last": (1, 2, 0)}


def _band_pieces(chunk: int) -> list[tuple[int, int]]:
    """Pieces ``[u0, u1)`` of the window's innermost offsets whose scatter targets do not overlap
    (consecutive chunks' windows overlap by two samples)."""
    return [(u, min(u + chunk, chunk + 2)) for u in range(0, chunk + 2, chunk)]


class _WindowMatmulDeconv(torch.autograd.Function):
    """Output rows ``[s·first, s·last)`` (H) of the transposed convolution as banded matmuls.

    ``forward(xt, matrix, stride, chunk, axes, first, last, band, out_dtype)``: ``xt`` is the input zero-padded by
    one sample on every side, in the output's axis order ``axes``, contiguous ``[B, n1 + 2, n2 + 2, n3 + 2]`` in
    the compute dtype; ``matrix`` is :func:`window_matrix`. Matmul rows are ``(b, q1, q2, c)``: one outer position
    and a chunk ``c`` of ``chunk`` inner positions, whose window ``[3, 3, chunk + 2]`` is a strided view of ``xt``
    and whose ``s²·chunk·s`` outputs are the two outer phases times ``s·chunk`` consecutive inner outputs. One
    permute-copy per band interleaves ``[B, q1, q2, c, r1, r2, s·chunk]`` into the output
    ``[B, q1, r1, q2, r2, (c, s·chunk)]``, whose innermost runs are ``s·chunk`` long: the 3D pixel shuffle at
    the speed of a plain copy.

    The output ``[B, 1, D, rows, W]`` is allocated in the memory order ``axes`` (channels_last: D innermost, so
    that ``squeeze(1)`` is a ``channels_last`` ``[B, D, rows, W]``). H is banded (``band`` input rows per matmul)
    whichever axis it is in memory, so the matmul output exists for one band only. Backward mirrors it per band:
    the output gradient gathered into matmul order ``G``, ``grad_window = G·Mᵀ`` scattered back onto ``xt``
    (non-overlapping strided adds, :func:`_band_pieces`) and ``grad_M += windowᵀ·G``. Only ``xt`` and
    ``matrix`` are saved. Not twice differentiable.
    """

    @staticmethod
    def forward(ctx, xt: torch.Tensor, matrix: torch.Tensor, stride: int, chunk: int, axes: tuple[int, ...],
                first: int, last: int, band: int, out_dtype: torch.dtype) -> torch.Tensor:
        s = stride
        out, out_view = _allocate_output(xt, s, axes, first, last, out_dtype)
        buffers = _BandBuffers(xt, matrix, chunk, axes, min(band, last - first))
        with torch.autocast(device_type=xt.device.type, enabled=False):
            for q, q_end in _band_starts(first, last, band):
                view = _window(xt, chunk, axes, q, q_end)
                lead = view.shape[:4]
                phases = buffers.product(lead)
                torch.mm(buffers.window(view), matrix, out=phases)
                target = _target(out_view, s, chunk, axes, q - first, q_end - first)
                target.copy_(phases.view(*lead, s, s, s * chunk).permute(0, 1, 4, 2, 5, 3, 6))
        ctx.save_for_backward(xt, matrix)
        ctx.config = (stride, chunk, axes, first, last, band)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        xt, matrix = ctx.saved_tensors
        s, chunk, axes, first, last, band = ctx.config
        need_x, need_matrix = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_xt = torch.zeros_like(xt) if need_x else None
        grad_matrix = torch.zeros_like(matrix) if need_matrix else None
        grad_view = _order(grad_out.squeeze(1), axes)
        buffers = _BandBuffers(xt, matrix, chunk, axes, min(band, last - first))
        with torch.autocast(device_type=xt.device.type, enabled=False):
            for q, q_end in _band_starts(first, last, band):
                view = _window(xt, chunk, axes, q, q_end)
                lead = view.shape[:4]
                source = _target(grad_view, s, chunk, axes, q - first, q_end - first)
                grad_phases = buffers.product(lead)
                grad_phases.view(*lead, s, s, s * chunk).permute(0, 1, 4, 2, 5, 3, 6).copy_(source)
                if need_matrix:
                    grad_matrix.addmm_(buffers.window(view).t(), grad_phases)
                if need_x:
                    grad_window = torch.mm(grad_phases, matrix.t(), out=buffers.window_grad(lead))
                    grad_window = grad_window.view(*lead, 3, 3, chunk + 2)
                    for t1, t2, (u0, u1) in itertools.product(range(3), range(3), _band_pieces(chunk)):
                        part = _window(grad_xt, chunk, axes, q, q_end, offset=(t1, t2, u0), inner=u1 - u0)
                        part.add_(grad_window[:, :, :, :, t1, t2, u0:u1])
        return grad_xt, grad_matrix, None, None, None, None, None, None, None


class _BandBuffers:
    """The per-band work tensors of :class:`_WindowMatmulDeconv`, allocated once per call and reused by every
    band: the copied windows ``[M, 9(chunk + 2)]``, the matmul product ``[M, s³·chunk]`` and (backward) the
    window gradient. Fresh allocations of this size per band fault their pages in again each time
    (docs/performance.md)."""

    def __init__(self, xt: torch.Tensor, matrix: torch.Tensor, chunk: int, axes: Sequence[int], band: int) -> None:
        rows = math.prod(_window(xt, chunk, axes, 0, band).shape[:4])   # the largest band's matmul rows
        self._window = xt.new_empty((rows, matrix.shape[0]))
        self._product = xt.new_empty((rows, matrix.shape[1]))
        self._window_grad: torch.Tensor | None = None

    def window(self, view: torch.Tensor) -> torch.Tensor:
        """A band's windows (the strided view of :func:`_window`) copied into the buffer: ``[M, K]``."""
        flat = self._window[:math.prod(view.shape[:4])]
        flat.view(view.shape).copy_(view)
        return flat

    def product(self, lead: torch.Size) -> torch.Tensor:
        return self._product[:math.prod(lead)]

    def window_grad(self, lead: torch.Size) -> torch.Tensor:
        if self._window_grad is None:
            self._window_grad = torch.empty_like(self._window)
        return self._window_grad[:math.prod(lead)]


def _order(volume: torch.Tensor, axes: Sequence[int]) -> torch.Tensor:
    """``[B, D, H, W]`` → a view ``[B, n1, n2, n3]`` in the axis order ``axes`` (0 = D, 1 = H, 2 = W)."""
    return volume.permute(0, *(1 + a for a in axes))


def _allocate_output(xt: torch.Tensor, s: int, axes: Sequence[int], first: int, last: int,
                     dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """The output ``[B, 1, D, s·(last − first), W]`` laid out in the memory order ``axes``, and its view in that
    order (contiguous ``[B, n1, n2, n3]``)."""
    batch = xt.shape[0]
    sizes = [s * (n - 2) for n in xt.shape[1:]]           # full-resolution sizes in `axes` order
    sizes[axes.index(1)] = s * (last - first)
    ordered = xt.new_empty((batch, *sizes), dtype=dtype)
    inverse = [axes.index(a) for a in range(3)]
    return ordered.permute(0, *(1 + i for i in inverse)).unsqueeze(1), ordered


def _window(xt: torch.Tensor, chunk: int, axes: Sequence[int], q: int, q_end: int,
            offset: tuple[int, int, int] = (0, 0, 0), inner: int | None = None) -> torch.Tensor:
    """The matmul windows of input rows ``[q, q_end)``: a strided view ``[B, m1, m2, C, 3, 3, chunk + 2]`` of ``xt``
    (``m`` = the band's row count on the H axis, the full size on the other; ``C`` chunks on the inner axis).

    With ``offset`` and ``inner``: the view ``[B, m1, m2, C, inner]`` of the samples at window offsets
    ``(t1, t2, u0 … u0 + inner)`` (the scatter targets of backward)."""
    batch, p1, p2, p3 = xt.shape
    st_b, st_1, st_2, _ = xt.stride()
    rows = [p1 - 2, p2 - 2]
    start = [0, 0]
    h_axis = axes.index(1)
    rows[h_axis], start[h_axis] = q_end - q, q
    base = xt.storage_offset() + start[0] * st_1 + start[1] * st_2
    chunks = (p3 - 2) // chunk
    if inner is None:
        return xt.as_strided((batch, rows[0], rows[1], chunks, 3, 3, chunk + 2),
                             (st_b, st_1, st_2, chunk, st_1, st_2, 1), base)
    t1, t2, u0 = offset
    return xt.as_strided((batch, rows[0], rows[1], chunks, inner), (st_b, st_1, st_2, chunk, 1),
                         base + t1 * st_1 + t2 * st_2 + u0)


def _target(ordered: torch.Tensor, s: int, chunk: int, axes: Sequence[int], lo: int, hi: int) -> torch.Tensor:
    """Output rows ``[s·lo, s·hi)`` (H) of the ordered output view as ``[B, m1, s, m2, s, C, s·chunk]``."""
    h_axis = axes.index(1)
    band = ordered.narrow(1 + h_axis, s * lo, s * (hi - lo))
    return band.unflatten(1, (-1, s)).unflatten(3, (-1, s)).unflatten(5, (-1, s * chunk))


def _band_starts(first: int, last: int, band: int) -> Iterator[tuple[int, int]]:
    for q in range(first, last, band):
        yield q, min(q + band, last)


class FastDeconvUpsample(CostUpsampler):
    """``nn.ConvTranspose3d(1, 1, 8, stride=4, padding=2, bias=False)`` computed as banded window matmuls.

    Same parameter (``weight`` ``[1, 1, 8, 8, 8]``, state-dict key ``weight``), same default initialisation
    (consumes the RNG exactly like ``nn.ConvTranspose3d``, so the same seed gives the same tensor) and the same
    function, forward and backward: ``forward(x) == F.conv_transpose3d(x, weight, stride=4, padding=2)`` to
    float tolerance. State dicts load into each other both ways. The maths, precision policy and memory:
    docs/model.md, "The learned upsampling as banded matmuls".

    Input ``x``: ``[B, 1, d, h, w]`` (any memory format, channels_last_3d included). Output
    ``[B, 1, 4d, 4h, 4w]``: contiguous by default (``out.squeeze(1)`` is the contiguous cost ``[B, D, H, W]``);
    after :meth:`use_channels_last`, ``out.squeeze(1)`` is ``channels_last`` (D innermost). The two layouts give
    the same values to float rounding (the matmuls chunk different axes). ``stride`` (even)
    generalises to ``ConvTranspose3d(1, 1, 2·stride, stride, stride/2)``; AcfNet uses 4.
    """

    def __init__(self, stride: int = 4, device: torch.device | str | None = None,
                 dtype: torch.dtype | None = None) -> None:
        super().__init__()
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 2 or stride % 2:
            raise ValueError(f"FastDeconvUpsample: stride must be an even int >= 2 (AcfNet uses 4), "
                             f"got {stride!r}")
        self.stride = stride
        self.kernel_size = 2 * stride
        self.padding = stride // 2
        self.weight = nn.Parameter(torch.empty((1, 1, *(self.kernel_size,) * 3), device=device, dtype=dtype))
        #: Upper bound of one band's matmul product when ``chunk_rows`` is None (bytes; a plain attribute, not
        #: part of the state dict).
        self.auto_band_bytes = 16 * 2**20
        #: memory layout of the output: ``"contiguous"`` (``[B, 1, D, H, W]``, W innermost) or ``"channels_last"``
        #: (D innermost; :meth:`use_channels_last`). A plain attribute: the function does not depend on it.
        self.memory_format = "contiguous"
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """``nn.ConvTranspose3d.reset_parameters`` (bias-free): kaiming-uniform with ``a = √5`` on the same
        ``[in, out, k, k, k]`` tensor, i.e. U(−1/√512, 1/√512) for k = 8."""
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))

    def extra_repr(self) -> str:
        k, s, p = self.kernel_size, self.stride, self.padding
        return f"1, 1, kernel_size=({k}, {k}, {k}), stride=({s}, {s}, {s}), padding=({p}, {p}, {p}), bias=False"

    # --- shapes and dtypes ---------------------------------------------------------------------------------

    def output_size(self, x: torch.Tensor, size: Sequence[int] | None = None) -> tuple[int, int, int]:
        _check_volume(x, "FastDeconvUpsample")
        s = self.stride
        full = (s * x.shape[2], s * x.shape[3], s * x.shape[4])
        if size is not None and tuple(int(v) for v in size) != full:
            raise ValueError(
                f"FastDeconvUpsample: a stride-{s} transposed convolution of a {tuple(x.shape[2:])} input "
                f"gives {full}; size={tuple(size)} was requested. Pad the 1/4-resolution volume so that "
                f"{s}·(d, h, w) equals the full size, or pass size=None"
            )
        return full

    def _dtypes(self, x: torch.Tensor) -> tuple[torch.dtype, torch.dtype]:
        """(compute dtype, output dtype) for input ``x`` under the current autocast state."""
        if not x.dtype.is_floating_point:
            raise TypeError(f"FastDeconvUpsample: the input must be a floating-point cost volume, got {x.dtype}")
        device_type = x.device.type
        # Autocast casts fp32 and half inputs (not fp64) of conv_transpose3d to its dtype: follow it.
        if torch.is_autocast_enabled(device_type) and x.dtype != torch.float64:
            out_dtype = torch.get_autocast_dtype(device_type)
        else:
            if x.dtype != self.weight.dtype:
                raise TypeError(
                    f"FastDeconvUpsample: input dtype {x.dtype} differs from weight dtype {self.weight.dtype}; "
                    f"convert the module (.to({x.dtype})) or the input, or run under torch.autocast"
                )
            out_dtype = x.dtype
        compute_dtype = torch.float32 if out_dtype in _LOW_PRECISION else out_dtype
        return compute_dtype, out_dtype

    # --- core ---------------------------------------------------------------------------------------------

    def _rows_per_band(self, x: torch.Tensor, chunk_rows: int | None, compute_dtype: torch.dtype) -> int:
        """Input rows per band: ``chunk_rows / 4`` rounded up, or (``None``) the most rows whose matmul output
        fits :attr:`auto_band_bytes` (measured: small bands are faster than one whole-volume product, which
        would be written to fresh pages and read back from DRAM)."""
        s = self.stride
        if chunk_rows is not None:
            return max(1, -(-chunk_rows // s))
        batch, _, d, _, w = x.shape
        per_row = batch * s**3 * d * w * torch.empty((), dtype=compute_dtype).element_size()
        return max(1, self.auto_band_bytes // per_row)

    def _aligned_rows(self, x: torch.Tensor, first: int, last: int, chunk_rows: int | None) -> torch.Tensor:
        """Output rows ``[s·first, s·last)`` (input rows ``[first, last)``) in :attr:`memory_format`,
        differentiable."""
        compute_dtype, out_dtype = self._dtypes(x)
        axes = _AXES[self.memory_format]
        inner = x.shape[2 + axes[2]]
        chunk = _chunk_length(inner)
        matrix = window_matrix(self.weight.to(compute_dtype), self.stride, chunk, axes)
        xt = F.pad(_order(x.squeeze(1).to(compute_dtype), axes), (1, 1, 1, 1, 1, 1)).contiguous()
        band = self._rows_per_band(x, chunk_rows, compute_dtype)
        return _WindowMatmulDeconv.apply(xt, matrix, self.stride, chunk, axes, first, last, band, out_dtype)

    def use_channels_last(self) -> FastDeconvUpsample:
        """Produce the cost in ``torch.channels_last`` (``squeeze(1)`` is ``[B, D, H, W]`` with D innermost), the
        layout the CENet's convolution reads without a copy (``prepare_model`` with ``model.channels_last``)."""
        self.memory_format = "channels_last"
        return self

    def upsample_rows(self, x: torch.Tensor, start: int, stop: int,
                      size: Sequence[int] | None = None) -> torch.Tensor:
        """Output rows ``[start, stop)`` (full resolution) as ``[B, 1, 4d, stop - start, 4w]``."""
        self._checked_rows(x, start, stop, size)
        s = self.stride
        first, last = start // s, -(-stop // s)
        band = self._aligned_rows(x, first, last, None)
        offset = first * s
        return band if (start, stop) == (offset, last * s) else band[:, :, :, start - offset:stop - offset, :]

    def forward(self, x: torch.Tensor, size: Sequence[int] | None = None,
                chunk_rows: int | None = None) -> torch.Tensor:
        """``F.conv_transpose3d(x, self.weight, stride=4, padding=2)``: ``[B, 1, d, h, w] -> [B, 1, 4d, 4h, 4w]``.

        ``size``: optional ``(D, H, W)``, checked against ``4·(d, h, w)`` (the deconv's size is fixed).
        ``chunk_rows``: height of the bands (full-resolution rows, rounded up to a multiple of 4) in which
        the output is computed, forward and backward; the result is the same for every value. ``None`` (the
        default) picks bands whose matmul product is at most :attr:`auto_band_bytes`, which is both the fastest
        choice measured and bounds the peak memory to the output plus one band (with or without autograd).
        To hand bands to a consumer without building the whole volume, use :meth:`upsample_rows`.
        """
        _check_chunk_rows(chunk_rows, "FastDeconvUpsample")
        self.output_size(x, size)
        return self._aligned_rows(x, 0, x.shape[3], chunk_rows)


# -------------------------------------------------------------- Trilinear interpolation (PSMNet baseline)


def _linear_source(out_index: torch.Tensor, in_size: int, out_size: int,
                   align_corners: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """PyTorch's linear-interpolation source indices and weight for output positions ``out_index`` along one
    axis (``area_pixel_compute_source_index`` with sizes, no scale factor): returns ``(i0, i1, lambda1)``."""
    pos = out_index.to(torch.float64)
    if align_corners:
        src = pos * ((in_size - 1) / (out_size - 1)) if out_size > 1 else torch.zeros_like(pos)
    else:
        src = ((pos + 0.5) * (in_size / out_size) - 0.5).clamp_min(0.0)
    i0 = src.floor().long().clamp_max(in_size - 1)
    i1 = (i0 + 1).clamp_max(in_size - 1)
    return i0, i1, src - i0.to(torch.float64)


class TrilinearUpsample(CostUpsampler):
    """Trilinear interpolation ``[B, 1, d, h, w] -> [B, 1, D, H, W]`` (PSMNet's upsampling), no parameters.

    ``forward(x, size=None, chunk_rows=None)`` is ``F.interpolate(x, size or 4·(d, h, w), mode="trilinear",
    align_corners=align_corners)``; PSMNet's released weights need ``align_corners=True``. It has no
    intermediates, so ``chunk_rows`` is accepted for signature uniformity and does not change the work;
    :meth:`upsample_rows` computes each band exactly (linear along H on the small input, then ``F.interpolate``
    along D and W) to float tolerance of the unchunked result. Output dtype follows ``F.interpolate``
    (under CPU autocast, float32).
    """

    def __init__(self, align_corners: bool, scale: int = 4) -> None:
        super().__init__()
        if not isinstance(align_corners, bool):
            raise ValueError(f"TrilinearUpsample: align_corners must be a bool, got {align_corners!r}")
        self.align_corners = align_corners
        self.scale = scale

    def extra_repr(self) -> str:
        return f"scale={self.scale}, align_corners={self.align_corners}"

    def output_size(self, x: torch.Tensor, size: Sequence[int] | None = None) -> tuple[int, int, int]:
        _check_volume(x, "TrilinearUpsample")
        if size is None:
            return (self.scale * x.shape[2], self.scale * x.shape[3], self.scale * x.shape[4])
        full = tuple(int(v) for v in size)
        if len(full) != 3 or min(full) < 1:
            raise ValueError(f"TrilinearUpsample: size must be (D, H, W) of positive ints, got {size!r}")
        return full  # type: ignore[return-value]

    def forward(self, x: torch.Tensor, size: Sequence[int] | None = None,
                chunk_rows: int | None = None) -> torch.Tensor:
        _check_chunk_rows(chunk_rows, "TrilinearUpsample")
        full = self.output_size(x, size)
        return F.interpolate(x, size=full, mode="trilinear", align_corners=self.align_corners).contiguous()

    def upsample_rows(self, x: torch.Tensor, start: int, stop: int,
                      size: Sequence[int] | None = None) -> torch.Tensor:
        """Output rows ``[start, stop)`` as ``[B, 1, D, stop - start, W]``."""
        depth, full_rows, width = self._checked_rows(x, start, stop, size)
        if (start, stop) == (0, full_rows):
            return self.forward(x, size)
        h = x.shape[3]
        i0, i1, lam = _linear_source(torch.arange(start, stop), h, full_rows, self.align_corners)
        lo, hi = int(i0.min()), int(i1.max()) + 1
        # Linear along H on the (small) input rows, in at least fp32 ...
        work_dtype = torch.promote_types(x.dtype, torch.float32)
        rows = x[:, :, :, lo:hi, :].to(work_dtype)
        near, far = rows[:, :, :, (i0 - lo).to(x.device), :], rows[:, :, :, (i1 - lo).to(x.device), :]
        along_h = torch.lerp(near, far, lam.to(device=x.device, dtype=work_dtype).view(1, 1, 1, -1, 1))
        # ... then D and W (identity along H: in == out gives source index = output index, weight 0).
        band = F.interpolate(along_h, size=(depth, stop - start, width), mode="trilinear",
                             align_corners=self.align_corners)
        return band.to(x.dtype)
