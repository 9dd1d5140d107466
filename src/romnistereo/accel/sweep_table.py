"""The spherical sweep as a precomputed bilinear gather on channels-last "fisheye tables" (CPU).

The grids are fixed per calibration, so everything ``grid_sample`` recomputes on every call (unnormalising,
flooring, bounds checks) is computed once (:class:`SweepTable`). Each camera's features become a table of rows (one
per pixel, channels last, with a one-pixel zero border), and each sphere point is a weighted sum of its four corner
rows: ``F.embedding_bag`` (mode 'sum' with per-sample weights), which yields channels-last volume pieces directly.
Points none of whose corners is in the image (outside the camera's FoV) are empty bags: they read zero without work.

Because bilinear sampling is linear, a per-pixel linear map of the features commutes with it: the volume
generator's first MLP layer can be applied to the fisheye pixels instead of the (many more) sphere points, and its
result gathered along with the features (see :mod:`romnistereo.accel.volumes`). The grid embedding is an affine
function of the sampling position, so it too can be a table column: each row carries its own normalised pixel
coordinate (the border rows extrapolated), whose bilinear interpolation at a point is exactly that point's grid
value. Points whose corners are all outside but whose grid value is not the OUTSIDE sentinel (-2, -2) get a
private row holding their grid value (none for the real rigs; random test grids have them).
"""

from __future__ import annotations

import warnings

import torch
import torch.nn.functional as F
from torch import Tensor

from romnistereo.model.sweep import NUM_CAMERAS

_CORNERS = 4
#: Points per piece when building a table (bounds the temporaries).
_BUILD_CHUNK = 1 << 18
#: The grid value of points outside a camera's FoV (see ``romnistereo.geometry.sweep.OUTSIDE_FOV``).
OUTSIDE = -2.0


class SweepTable:
    """The bilinear sampling of one calibration's sweep grids, precomputed (see the notes above).

    Per camera: for every sphere point (in the grids' (h, w, n) order) whether it has a bag of 4 corner entries or
    none (``listed``, bool; bag starts are a cumulative sum of it), and for every listed point (inside or
    private-row points) the table row of its top-left corner (``base``, int32): about 3 bytes per point and camera.
    The bilinear weights are recomputed from the grids for each piece that is sampled (exactly as the build
    computes them) rather than stored, which would more than double the table and add to the inference's peak
    memory. The table therefore keeps a reference to ``grids``; their owner must not change them in place
    (:meth:`romnistereo.accel.volumes.FusedCostVolume.sweep_table` builds a new table when they change).

    Table rows of camera ``cam``: ``(Hf+2) * (Wf+2)`` bordered pixels (row ``(y+1)*(Wf+2) + x+1`` for pixel
    (x, y)), then ``num_private[cam]`` private rows, then ``Wf+3`` zero rows (so a private row's unused
    corner entries stay in range).

    Args:
        grids: [4, h, w, n, 2] sweep grids (see :func:`romnistereo.model.sweep.spherical_sweep`).
        feature_size: (Hf, Wf) of the feature maps that will be sampled (both >= 2).
    """

    def __init__(self, grids: Tensor, feature_size: tuple[int, int]) -> None:
        if grids.dim() != 5 or grids.shape[0] != NUM_CAMERAS or grids.shape[-1] != 2:
            raise ValueError(f"grids must be [4, h, w, n, 2], got {tuple(grids.shape)}")
        hf, wf = int(feature_size[0]), int(feature_size[1])
        if hf < 2 or wf < 2:
            raise ValueError(f"feature maps must be at least 2x2 pixels, got {hf}x{wf}")
        _, self.h, self.w, self.n, _ = grids.shape
        self.feature_size = (hf, wf)
        self.padded_width = wf + 2
        self.image_rows = (hf + 2) * (wf + 2)
        self.points = self.h * self.w * self.n
        self.device = grids.device
        self.base: list[Tensor] = []
        self.listed: list[Tensor] = []
        # [points, 2] per camera: the grid values the weights are computed from (views of ``grids`` when possible).
        self.grid: list[Tensor] = []
        self.entries: list[int] = []
        self.private_coords: list[Tensor] = []
        corner_offsets = torch.tensor([0, 1, self.padded_width, self.padded_width + 1], dtype=torch.int32)
        self.corner_offsets = corner_offsets.to(self.device)
        for cam in range(NUM_CAMERAS):
            self.grid.append(grids[cam].detach().reshape(-1, 2).to(torch.float32))
            self._build_camera(self.grid[-1], hf, wf)
        self._transposed: list[Tensor | None] = [None] * NUM_CAMERAS
        self._coords: Tensor | None = None
        self._bounds: dict[int, list[list[int]]] = {}

    def _build_camera(self, grid: Tensor, hf: int, wf: int) -> None:
        # In pieces, so the float temporaries stay small (they would otherwise dominate the peak memory).
        bases, counts, privates = [], [], []
        num_private = 0
        for start in range(0, grid.shape[0], _BUILD_CHUNK):
            g = grid[start : start + _BUILD_CHUNK]
            x, y = self._unnormalise(g)
            x0, y0 = x.floor(), y.floor()
            inside = (x0 >= -1) & (x0 <= wf - 1) & (y0 >= -1) & (y0 <= hf - 1)
            private = ~inside & ~((g[:, 0] == OUTSIDE) & (g[:, 1] == OUTSIDE))
            listed = inside | private
            keep = listed.nonzero()[:, 0]
            base = (y0 + 1) * self.padded_width + (x0 + 1)
            k = int(private.sum())
            if k:
                base[private] = torch.arange(k, device=g.device, dtype=base.dtype) + (self.image_rows + num_private)
                privates.append(g[private].clone())
                num_private += k
            bases.append(base[keep].to(torch.int32))
            counts.append(listed)
        self.base.append(torch.cat(bases))
        self.listed.append(torch.cat(counts))
        self.entries.append(_CORNERS * self.base[-1].numel())
        self.private_coords.append(torch.cat(privates) if privates else grid.new_zeros(0, 2))

    def _unnormalise(self, g: Tensor) -> tuple[Tensor, Tensor]:
        """Grid values [k, 2] -> pixel coordinates (x, y), each [k]: exactly grid_sample's (align_corners=True)
        unnormalisation, in float32."""
        hf, wf = self.feature_size
        return (g[:, 0] + 1) * ((wf - 1) / 2), (g[:, 1] + 1) * ((hf - 1) / 2)

    def rows(self, cam: int) -> int:
        """Rows of camera ``cam``'s table."""
        return self.image_rows + self.private_coords[cam].shape[0] + self.padded_width + 1

    @property
    def nbytes(self) -> int:
        tensors = [*self.base, *self.private_coords, *self.listed]
        size = sum(t.numel() * t.element_size() for t in tensors)
        for st in self._transposed:
            if st is not None:
                size += sum(t.numel() * t.element_size() for t in (st.crow_indices(), st.col_indices(), st.values()))
        return size

    # -- tables ------------------------------------------------------------------------------------------------

    def coords(self, cam: int) -> Tensor:
        """[rows, 2] float32: each table row's grid value (x, y): a pixel's own normalised coordinate (border rows
        extrapolated), a private row's grid value, OUTSIDE for the trailing zero rows."""
        if self._coords is None:
            hf, wf = self.feature_size
            u = torch.arange(-1, wf + 1, device=self.device, dtype=torch.float32) * (2 / (wf - 1)) - 1
            v = torch.arange(-1, hf + 1, device=self.device, dtype=torch.float32) * (2 / (hf - 1)) - 1
            self._coords = torch.stack(torch.meshgrid(u, v, indexing="xy"), dim=-1).reshape(-1, 2)
        tail = torch.full((self.padded_width + 1, 2), OUTSIDE, device=self.device)
        return torch.cat([self._coords, self.private_coords[cam], tail])

    def feature_table(self, features: Tensor, cam: int) -> Tensor:
        """One camera's feature map [C, Hf, Wf] -> its table [rows, C] (channels last, zero border and zero
        private rows). Differentiable."""
        c, hf, wf = features.shape
        if (hf, wf) != self.feature_size:
            raise ValueError(f"features are {hf}x{wf}, the table was built for {self.feature_size}")
        extra = self.rows(cam) - self.image_rows
        if torch.is_grad_enabled() and features.requires_grad:
            padded = F.pad(features, (1, 1, 1, 1)).permute(1, 2, 0).reshape(self.image_rows, c)
            return torch.cat([padded, features.new_zeros(extra, c)])
        table = features.new_zeros(self.rows(cam), c)
        table[: self.image_rows].view(hf + 2, wf + 2, c)[1:-1, 1:-1].copy_(features.permute(1, 2, 0))
        return table

    # -- sampling ----------------------------------------------------------------------------------------------

    def chunk_bounds(self, points_per_chunk: int) -> list[list[int]]:
        """For chunks of ``points_per_chunk`` points: per chunk [start, stop, entry_start_cam0, entry_stop_cam0,
        ...] (host integers, computed once)."""
        if points_per_chunk not in self._bounds:
            starts = list(range(0, self.points, points_per_chunk))
            stops = [min(s + points_per_chunk, self.points) for s in starts]
            per_cam, ends = [], []
            full = self.points // points_per_chunk * points_per_chunk
            for listed in self.listed:
                # Listed points per chunk, then their running sum (no cumulative sum over all points).
                counts = torch.zeros(len(starts) + 1, dtype=torch.int64, device=listed.device)
                counts[1 : full // points_per_chunk + 1] = listed[:full].view(-1, points_per_chunk).sum(1)
                if full < self.points:
                    counts[-1] = listed[full:].sum()
                cum = (counts.cumsum(0) * _CORNERS).tolist()
                per_cam.append(cum[:-1])
                ends.append(cum[1:])
            self._bounds[points_per_chunk] = [
                [s, e, *[v for cam in range(NUM_CAMERAS) for v in (per_cam[cam][i], ends[cam][i])]]
                for i, (s, e) in enumerate(zip(starts, stops))
            ]
        return self._bounds[points_per_chunk]

    @staticmethod
    def chunk_entries(bound: list[int], cam: int) -> tuple[int, int]:
        """Camera ``cam``'s entry range in a :meth:`chunk_bounds` row (for the ``entries`` of :meth:`gather`)."""
        return bound[2 + 2 * cam], bound[3 + 2 * cam]

    def _entries(self, cam: int, first: int, last: int, start: int, stop: int) -> tuple[Tensor, Tensor]:
        """Corner rows and weights of entries ``first:last`` (multiples of 4) of camera ``cam``, those of its listed
        points among points ``start:stop``: flat int32/float32."""
        k0, k1 = first // _CORNERS, last // _CORNERS
        base = self.base[cam][k0:k1]
        idx = (base[:, None] + self.corner_offsets).view(-1)
        # The fractional offsets of the listed points, as the build computed them (zero for private rows).
        keep = self.listed[cam][start:stop].nonzero()[:, 0]
        if keep.numel() != k1 - k0:
            raise ValueError(f"entries {first}:{last} are not those of points {start}:{stop} of camera {cam}")
        x, y = self._unnormalise(self.grid[cam][start:stop].index_select(0, keep))
        inside = base < self.image_rows
        zero = torch.zeros((), dtype=x.dtype, device=x.device)
        fx = torch.where(inside, x - x.floor(), zero)
        fy = torch.where(inside, y - y.floor(), zero)
        gx, gy = 1 - fx, 1 - fy
        weights = torch.empty(k1 - k0, _CORNERS, dtype=fx.dtype, device=fx.device)
        torch.mul(gx, gy, out=weights[:, 0])
        torch.mul(fx, gy, out=weights[:, 1])
        torch.mul(gx, fy, out=weights[:, 2])
        torch.mul(fx, fy, out=weights[:, 3])
        return idx, weights.view(-1)

    def gather(self, table: Tensor, cam: int, start: int = 0, stop: int | None = None,
               entries: tuple[int, int] | None = None) -> Tensor:
        """Sample camera ``cam``'s table [rows, K] at points ``start:stop`` -> [stop - start, K]."""
        stop = self.points if stop is None else stop
        return self.gather_many([table], cam, start, stop, entries)[0]

    def gather_many(self, tables: list[Tensor], cam: int, start: int, stop: int,
                    entries: tuple[int, int] | None = None) -> list[Tensor]:
        """:meth:`gather` of several tables of camera ``cam`` at the same points (corners computed once)."""
        if entries is None:
            listed = self.listed[cam]
            entries = (_CORNERS * int(listed[:start].sum()), _CORNERS * int(listed[:stop].sum()))
        idx, weights = self._entries(cam, *entries, start, stop)
        bags = self.listed[cam][start:stop].to(torch.int32)
        offsets = (torch.cumsum(bags, 0, dtype=torch.int32) - bags) * _CORNERS  # each bag's first entry
        return [F.embedding_bag(idx, t, offsets, per_sample_weights=weights.to(t.dtype), mode="sum") for t in tables]

    def transposed(self, cam: int) -> Tensor:
        """The sampling of camera ``cam`` as a sparse CSR matrix transposed, [rows, points] (for gradients)."""
        st = self._transposed[cam]
        if st is None:
            idx, weights = self._entries(cam, 0, self.entries[cam], 0, self.points)
            counts = self.listed[cam].to(torch.int64) * _CORNERS
            cols = torch.repeat_interleave(torch.arange(self.points, device=self.device), counts)
            keep = weights != 0
            rows, cols, vals = idx.long()[keep], cols[keep], weights[keep]
            order = torch.argsort(rows, stable=True)
            crow = torch.zeros(self.rows(cam) + 1, dtype=torch.int64, device=self.device)
            crow[1:] = torch.bincount(rows, minlength=self.rows(cam)).cumsum(0)
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*[Ss]parse.*")
                st = torch.sparse_csr_tensor(crow.to(torch.int32), cols[order].to(torch.int32), vals[order],
                                             (self.rows(cam), self.points), check_invariants=False)
            self._transposed[cam] = st
        return st

    def build_transposed(self) -> None:
        """Build every camera's :meth:`transposed` matrix now (training calls it before its first backward pass:
        the build's temporaries, a few hundred MB per camera at paper size, then come and go while little else is held,
        instead of inside the first backward pass, where they added to its peak)."""
        for cam in range(NUM_CAMERAS):
            self.transposed(cam)

    def gather_transposed(self, values: Tensor, cam: int) -> Tensor:
        """The adjoint of :meth:`gather` over all points: [points, K] -> [rows, K] (the gradient of camera ``cam``'s
        table; a sparse product)."""
        st = self.transposed(cam)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*[Ss]parse.*")
            return torch.sparse.mm(st, values.contiguous().to(st.dtype)).to(values.dtype)


class _SweepGather(torch.autograd.Function):
    """out = S @ table (S: the sampling matrix of one camera); backward: S^T @ grad (a sparse CSR product)."""

    @staticmethod
    def forward(ctx, table: Tensor, sweep: SweepTable, cam: int) -> Tensor:  # noqa: ANN001
        ctx.sweep, ctx.cam = sweep, cam
        return sweep.gather(table, cam)

    @staticmethod
    def backward(ctx, grad: Tensor):  # noqa: ANN001, ANN205
        return ctx.sweep.gather_transposed(grad, ctx.cam), None, None


def sweep_gather(table: Tensor, sweep: SweepTable, cam: int) -> Tensor:
    """Differentiable :meth:`SweepTable.gather` of all points: [rows, K] -> [points, K]."""
    if torch.is_grad_enabled() and table.requires_grad:
        return _SweepGather.apply(table, sweep, cam)
    return sweep.gather(table, cam)
