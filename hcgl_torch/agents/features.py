"""Feature maps ``phi``: ``[..., obs_dim] -> [..., n_features]`` (vectorised, no learned state).

The maps reproduce the original's ``PolynomialBasis``, ``Tiles`` and ``Features`` (tilings
concatenated, out-of-range -> all zeros for that tiling).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn


class FeatureMap(nn.Module):
    """Base class: a fixed map ``[..., obs_dim] -> [..., n_features]``."""

    n_features: int

    def forward(self, x: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def linear(self, w: Tensor, x: Tensor, runs: Tensor | None = None) -> Tensor:
        """``w phi(x)``: weights ``w [R, A, F]`` or ``[R, E, A, F]`` times ``phi(x) [R, E, F]``
        -> ``[R, E, A]``. With ``runs [n]`` (int64), ``x [n, E', obs_dim]`` are rows of the
        batch and row i uses the weights ``w [R, A, F]`` of run ``runs[i]``."""
        return linear_on_features(w if runs is None else w.index_select(0, runs), self(x))


def linear_on_features(w: Tensor, phi: Tensor) -> Tensor:
    """``w [R, (E,) A, F]`` times precomputed features ``phi [R, E, F]`` -> ``[R, E, A]``."""
    if w.dim() == 3:
        w = w.unsqueeze(1)
    return (w * phi.unsqueeze(-2)).sum(-1)


class Identity(FeatureMap):
    """``phi(x) = x`` (a linear approximator without features).

    :param n_inputs: the observation size (checked at call time).
    """

    def __init__(self, n_inputs: int) -> None:
        super().__init__()
        self.n_features = int(n_inputs)

    def forward(self, x: Tensor) -> Tensor:
        if x.shape[-1] != self.n_features:
            raise ValueError(f"Identity: expected last dim {self.n_features}, got {x.shape[-1]}")
        return x


class PolynomialBasis(FeatureMap):
    """One monomial feature ``prod_k x[dims[k]] ** degrees[k]``.

    ``PolynomialBasis()`` is the constant 1; ``PolynomialBasis([i], [1])`` is ``x_i``.

    :param dims: observation components of the monomial (``None``: constant).
    :param degrees: their exponents (same length as ``dims``).
    """

    def __init__(self, dims: Sequence[int] | None = None, degrees: Sequence[int] | None = None) -> None:
        super().__init__()
        self.dims = [int(d) for d in (dims or [])]
        self.degrees = [int(d) for d in (degrees or [])]
        if len(self.dims) != len(self.degrees):
            raise ValueError("PolynomialBasis: dims and degrees must have the same length")
        self.n_features = 1

    def forward(self, x: Tensor) -> Tensor:
        if not self.dims:
            return torch.ones(*x.shape[:-1], 1, dtype=x.dtype, device=x.device)
        # no leading ones factor, no power of 1: fewer ops per act, the same values exactly
        out = None
        for d, p in zip(self.dims, self.degrees):
            term = x[..., d] if p == 1 else x[..., d] ** p
            out = term if out is None else out * term
        return out.unsqueeze(-1)


class Tiles(FeatureMap):
    """``n_tilings`` grids over a box, one-hot per tiling, concatenated.

    Per dim i: ``shift_i = 1`` if ``uniform`` else ``2 i + 1``;
    ``width = (high - low) / (n_tiles * n_tilings - shift * n_tilings + shift)``; tiling j covers
    ``[low - (n_tilings - 1 - j) * width * shift, high + j * width)`` (half open) and a point's
    tile is ``sum_i floor(N_i (x_i - lo_i) / (hi_i - lo_i)) * prod_{k<i} N_k``. A point outside a
    tiling's box gives all zeros for that tiling. With one tiling this is a plain grid.
    Boundaries are computed in float64 as in the original; the component index is clamped to
    ``N_i - 1`` against rounding at the upper edge.

    :param n_tilings: number of tilings.
    :param n_tiles: tiles per dimension ``[N_0, ..., N_{D-1}]``.
    :param low: lower bounds per dimension.
    :param high: upper bounds per dimension.
    :param uniform: uniform (1) or asymmetric (``2 i + 1``) shifts between tilings.
    :param dims: observation components the tiles read (default: the first D).
    """

    def __init__(
        self,
        n_tilings: int,
        n_tiles: Sequence[int],
        low: Sequence[float],
        high: Sequence[float],
        uniform: bool = False,
        dims: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        if not len(n_tiles) == len(low) == len(high):
            raise ValueError("Tiles: n_tiles, low and high must have the same length")
        n_dims = len(n_tiles)
        lo = np.array(low, dtype=float)
        hi = np.array(high, dtype=float)
        shift = 1.0 if uniform else np.arange(n_dims, dtype=float) * 2 + 1
        width = (hi - lo) / (np.array(n_tiles) * n_tilings - shift * n_tilings + shift)
        x_min = np.stack([lo - (n_tilings - 1 - j) * width * shift for j in range(n_tilings)])
        x_max = np.stack([hi + j * width for j in range(n_tilings)])
        self.n_tilings = int(n_tilings)
        self.n_tiles = [int(n) for n in n_tiles]
        self.tiles_per_tiling = int(np.prod(self.n_tiles))
        self.n_features = self.n_tilings * self.tiles_per_tiling
        self.dims = list(range(n_dims)) if dims is None else [int(d) for d in dims]
        mult = np.concatenate([[1], np.cumprod(self.n_tiles)[:-1]]).astype(np.int64)
        # float64 constants kept out of the module's buffers so that ``.float()`` cannot round them
        self._consts = {
            "x_min": torch.from_numpy(x_min),  # [T, D]
            "x_max": torch.from_numpy(x_max),
            "n": torch.tensor(self.n_tiles, dtype=torch.float64),
            "mult": torch.from_numpy(mult),
            "offset": torch.arange(self.n_tilings, dtype=torch.int64) * self.tiles_per_tiling,
            "dims": torch.tensor(self.dims, dtype=torch.int64),
        }
        # a slice where it can be one: indexing with a list makes a tensor inside the trace,
        # which AOTInductor could not lower inside a torch.cond branch (the masked reset pass)
        d0 = self.dims[0]
        self._dim_slice = slice(d0, d0 + n_dims) if self.dims == list(range(d0, d0 + n_dims)) else None

    def _on(self, device: torch.device) -> dict[str, Tensor]:
        if self._consts["n"].device != device:
            self._consts = {k: v.to(device) for k, v in self._consts.items()}
        return self._consts

    def indices(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Tile index per tiling ``[..., n_tilings]`` (int64) and whether the point is inside."""
        c = self._on(x.device)
        xs = x[..., self._dim_slice] if self._dim_slice is not None else x.index_select(-1, c["dims"])
        xs = xs.to(torch.float64).unsqueeze(-2)  # [..., 1, D]
        inside = ((xs >= c["x_min"]) & (xs < c["x_max"])).all(-1)
        comp = torch.floor(c["n"] * (xs - c["x_min"]) / (c["x_max"] - c["x_min"]))
        comp = torch.minimum(comp.clamp_min(0), c["n"] - 1).to(torch.int64)
        return (comp * c["mult"]).sum(-1), inside

    def columns(self, x: Tensor, n_out: int) -> tuple[Tensor, Tensor]:
        """The columns ``[..., n_out, n_tilings]`` of a flat ``[n_out * n_features]`` weight row
        that multiply the tile of ``x [..., obs_dim]`` in each tiling, and whether ``x`` is
        inside each tiling ``[..., n_tilings]``."""
        idx, inside = self.indices(x)
        feature = idx + self._on(x.device)["offset"]
        return feature.unsqueeze(-2) + (torch.arange(n_out, device=x.device) * self.n_features).unsqueeze(-1), inside

    def linear(self, w: Tensor, x: Tensor, runs: Tensor | None = None) -> Tensor:
        """``w phi(x)`` by gathering the one active weight per tiling (the dense product would
        multiply ``n_features`` numbers where only ``n_tilings`` are non-zero); with ``runs``
        (:meth:`FeatureMap.linear`) gathered from the runs' weights, no row of them copied (a
        selector's chain acts on a few of ship big's 2,500 elements, F = 750)."""
        if runs is not None:
            cols, inside = self.columns(x, w.shape[-2])  # [n, E', A, T]
            picked = w.reshape(w.shape[0], -1)[runs.reshape(-1, *[1] * (cols.dim() - 1)), cols]
        else:
            idx, inside = self.indices(x)  # [R, E, T]
            feature = idx + self._on(x.device)["offset"]
            if w.dim() == 3:
                w = w.unsqueeze(1)
            lead = torch.broadcast_shapes(w.shape[:-2], feature.shape[:-1])
            n_out = w.shape[-2]
            picked = torch.gather(w.expand(*lead, *w.shape[-2:]), -1,
                                  feature.unsqueeze(-2).expand(*lead, n_out, self.n_tilings))
        picked = picked.to(torch.promote_types(w.dtype, x.dtype))
        return torch.where(inside.unsqueeze(-2), picked, 0.0).sum(-1)

    def forward(self, x: Tensor) -> Tensor:
        idx, inside = self.indices(x)
        out = torch.zeros(*idx.shape, self.tiles_per_tiling, dtype=x.dtype, device=x.device)
        out.scatter_(-1, idx.unsqueeze(-1), inside.unsqueeze(-1).to(x.dtype))
        return out.flatten(-2)


class Features(FeatureMap):
    """Concatenation of feature maps (e.g. several bases, or tiles plus a constant).

    :param maps: the maps, applied to the same observation, concatenated in order.
    """

    def __init__(self, *maps: FeatureMap) -> None:
        super().__init__()
        self.maps = nn.ModuleList(maps)
        self.n_features = sum(m.n_features for m in maps)

    def forward(self, x: Tensor) -> Tensor:
        return torch.cat([m(x) for m in self.maps], dim=-1)


def as_features(features: FeatureMap | int) -> FeatureMap:
    """A feature map from a map or an input size (``int`` -> :class:`Identity`)."""
    if isinstance(features, FeatureMap):
        return features
    return Identity(int(features))
