"""A batched float64 torch twin of RPCModel, for the network's RPC warping (CPU or CUDA).

`TorchRPC` holds B cameras at once; every method takes points of shape (B, ...) where the
leading index picks the camera. Projection is the forward RPC00B model; localization solves
it with a fixed number of Newton steps on the exact 2x2 Jacobian, started from an affine
seed fitted to the query's own bounding box, so the work is the same for every point and
needs no data-dependent control flow (GPU friendly). Conventions follow satpipe.geometry.rpc:
(col, row) = (0, 0) is the centre of the top-left pixel, heights are ellipsoidal metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch

from satpipe.errors import InputError
from satpipe.geometry.rpc import OFFSET_SCALE_KEYS, RPCModel

#: points per block: keeps the (B, block, 20) monomial tensors small
_BLOCK = 1 << 16

_DTYPE = torch.float64

#: smallest side of the box an affine localization seed is fitted on (normalised units)
MIN_BOX = 1e-3


def _monomials(L: torch.Tensor, P: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    """(..., ) normalised lon, lat, height -> (..., 20) RPC00B monomials."""
    LL, PP, HH = L * L, P * P, H * H
    return torch.stack(
        [torch.ones_like(L), L, P, H, L * P, L * H, P * H, LL, PP, HH,
         P * L * H, LL * L, L * PP, L * HH, LL * P, PP * P, P * HH, LL * H, PP * H, HH * H],
        dim=-1,
    )


def _monomials_dlon(L: torch.Tensor, P: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    z, o = torch.zeros_like(L), torch.ones_like(L)
    return torch.stack(
        [z, o, z, z, P, H, z, 2 * L, z, z,
         P * H, 3 * L * L, P * P, H * H, 2 * L * P, z, z, 2 * L * H, z, z],
        dim=-1,
    )


def _monomials_dlat(L: torch.Tensor, P: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    z, o = torch.zeros_like(L), torch.ones_like(L)
    return torch.stack(
        [z, z, o, z, L, z, H, z, 2 * P, z,
         L * H, z, 2 * L * P, z, L * L, 3 * P * P, H * H, z, 2 * P * H, z],
        dim=-1,
    )


@dataclass(frozen=True)
class TorchRPC:
    """B RPC cameras as float64 tensors.

    forward: (B, 20, 4) columns col_num, col_den, row_num, row_den.
    offsets, scales: (B, 5) in the order row, col, lat, lon, alt.
    """

    forward: torch.Tensor
    offsets: torch.Tensor
    scales: torch.Tensor

    # ------------------------------------------------------------ construction
    @classmethod
    def from_models(cls, models: Sequence[RPCModel | dict[str, Any]] | RPCModel | dict[str, Any],
                    device: torch.device | str | None = None) -> "TorchRPC":
        """Build from RPCModels or their canonical dicts (one camera each)."""
        if isinstance(models, (RPCModel, dict)):
            models = [models]
        if len(models) == 0:
            raise InputError("TorchRPC needs at least one camera")
        ms = [m if isinstance(m, RPCModel) else RPCModel.from_dict(m) for m in models]
        fwd = torch.stack([torch.as_tensor(np.stack([m.col_num, m.col_den, m.row_num, m.row_den], axis=1),
                                           dtype=_DTYPE) for m in ms])
        off = torch.tensor([[getattr(m, k) for k in OFFSET_SCALE_KEYS[:5]] for m in ms], dtype=_DTYPE)
        sc = torch.tensor([[getattr(m, k) for k in OFFSET_SCALE_KEYS[5:]] for m in ms], dtype=_DTYPE)
        return cls(fwd.to(device), off.to(device), sc.to(device))

    @property
    def batch(self) -> int:
        return int(self.forward.shape[0])

    @property
    def device(self) -> torch.device:
        return self.forward.device

    def to(self, device) -> "TorchRPC":
        return TorchRPC(self.forward.to(device), self.offsets.to(device), self.scales.to(device))

    def index(self, i: int | slice | torch.Tensor) -> "TorchRPC":
        """A sub-batch of the cameras."""
        if isinstance(i, int):
            i = slice(i, i + 1)
        return TorchRPC(self.forward[i], self.offsets[i], self.scales[i])

    @staticmethod
    def cat(rpcs: Sequence["TorchRPC"]) -> "TorchRPC":
        return TorchRPC(torch.cat([r.forward for r in rpcs]), torch.cat([r.offsets for r in rpcs]),
                        torch.cat([r.scales for r in rpcs]))

    # --------------------------------------------------------- image updates
    def _per_batch(self, v) -> torch.Tensor:
        t = torch.as_tensor(v, dtype=_DTYPE, device=self.device)
        return t.expand(self.batch) if t.ndim == 0 else t

    def cropped(self, x0, y0) -> "TorchRPC":
        """The cameras of sub-images whose pixel (0, 0) is pixel (x0, y0) here (scalars or (B,))."""
        off = self.offsets.clone()
        off[:, 0] -= self._per_batch(y0)
        off[:, 1] -= self._per_batch(x0)
        return TorchRPC(self.forward, off, self.scales)

    def scaled(self, factor: float) -> "TorchRPC":
        """The cameras of the images resampled by 1/factor (pixel-centre convention)."""
        off = self.offsets.clone()
        sc = self.scales.clone()
        off[:, :2] = (off[:, :2] + 0.5) / factor - 0.5
        sc[:, :2] = sc[:, :2] / factor
        return TorchRPC(self.forward, off, sc)

    # ----------------------------------------------------------- evaluation
    def _norm(self, x: torch.Tensor, k: int) -> torch.Tensor:
        shape = (-1,) + (1,) * (x.ndim - 1)
        return (x - self.offsets[:, k].view(shape)) / self.scales[:, k].view(shape)

    def _denorm(self, x: torch.Tensor, k: int) -> torch.Tensor:
        shape = (-1,) + (1,) * (x.ndim - 1)
        return x * self.scales[:, k].view(shape) + self.offsets[:, k].view(shape)

    def _broadcast(self, *xs) -> list[torch.Tensor]:
        for x in xs:
            if isinstance(x, torch.Tensor) and x.is_floating_point() and x.dtype != _DTYPE:
                raise InputError(f"RPC coordinates must be float64 tensors, got {x.dtype} (precision)")
        ts = [torch.as_tensor(x, dtype=_DTYPE, device=self.device) for x in xs]
        ts = list(torch.broadcast_tensors(*ts))
        if ts[0].ndim == 0 or ts[0].shape[0] != self.batch:
            if self.batch != 1:
                raise InputError(f"points must have a leading batch dimension of {self.batch}")
            ts = [t.unsqueeze(0) for t in ts]
        return ts

    def _eval(self, M: torch.Tensor) -> torch.Tensor:
        """(B, n, 20) monomials -> (B, n, 4) polynomial values."""
        return torch.bmm(M, self.forward)

    def projection(self, lon, lat, alt) -> tuple[torch.Tensor, torch.Tensor]:
        """Ground (lon, lat degrees, alt metres), shape (B, ...) -> image (col, row), float64."""
        lon, lat, alt = self._broadcast(lon, lat, alt)
        shape = lon.shape
        L = self._norm(lon, 3).reshape(self.batch, -1)
        P = self._norm(lat, 2).reshape(self.batch, -1)
        H = self._norm(alt, 4).reshape(self.batch, -1)
        cols, rows = [], []
        for s in range(0, L.shape[1], _BLOCK):
            v = self._eval(_monomials(L[:, s:s + _BLOCK], P[:, s:s + _BLOCK], H[:, s:s + _BLOCK]))
            cols.append(v[..., 0] / v[..., 1])
            rows.append(v[..., 2] / v[..., 3])
        col = self._denorm(torch.cat(cols, 1).reshape(shape), 1)
        row = self._denorm(torch.cat(rows, 1).reshape(shape), 0)
        return col, row

    def _seed(self, cn: torch.Tensor, rn: torch.Tensor, H: torch.Tensor):
        """Affine start (cn, rn, H) -> (L, P), fitted on the corners of the query's box.

        cn, rn, H: (B, n) normalised. The corners are solved with many Newton steps from the
        ground centre, so the seed is good wherever the model is locally near-affine.
        """
        lo = [t.amin(1) for t in (cn, rn, H)]
        # a box at least MIN_BOX wide on every axis (a query at one height is flat in H): the
        # fit is then of full rank, which CUDA's only least-squares driver (QR) assumes
        hi = [torch.maximum(t.amax(1), l + MIN_BOX) for t, l in zip((cn, rn, H), lo)]
        corners = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)],
                               dtype=_DTYPE, device=self.device)  # (8, 3)
        box = [lo[d][:, None] + corners[None, :, d] * (hi[d] - lo[d])[:, None] for d in range(3)]
        zero = torch.zeros_like(box[0])
        Lc, Pc = self._newton(box[0], box[1], box[2], zero, zero, 12)
        A = torch.stack([box[0], box[1], box[2], torch.ones_like(box[0])], dim=-1)  # (B, 8, 4)
        rhs = torch.stack([Lc, Pc], dim=-1)  # (B, 8, 2)
        coef = torch.linalg.lstsq(A, rhs, rcond=None).solution  # (B, 4, 2)
        X = torch.stack([cn, rn, H, torch.ones_like(cn)], dim=-1)  # (B, n, 4)
        LP = torch.bmm(X, coef)
        return LP[..., 0], LP[..., 1]

    def _newton(self, cn, rn, H, L, P, iters: int):
        """Fixed-count Newton steps on the normalised forward model. All (B, n)."""
        for _ in range(iters):
            v = self._eval(_monomials(L, P, H))
            dl = self._eval(_monomials_dlon(L, P, H))
            dp = self._eval(_monomials_dlat(L, P, H))
            fc = v[..., 0] / v[..., 1]
            fr = v[..., 2] / v[..., 3]
            a = (dl[..., 0] * v[..., 1] - v[..., 0] * dl[..., 1]) / v[..., 1] ** 2  # dcol/dL
            b = (dp[..., 0] * v[..., 1] - v[..., 0] * dp[..., 1]) / v[..., 1] ** 2  # dcol/dP
            c = (dl[..., 2] * v[..., 3] - v[..., 2] * dl[..., 3]) / v[..., 3] ** 2  # drow/dL
            d = (dp[..., 2] * v[..., 3] - v[..., 2] * dp[..., 3]) / v[..., 3] ** 2  # drow/dP
            ec = cn - fc
            er = rn - fr
            det = a * d - b * c
            L = L + (d * ec - b * er) / det
            P = P + (a * er - c * ec) / det
        return L, P

    def localization(self, col, row, alt, *, iters: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
        """Image (col, row) at height alt, shape (B, ...) -> ground (lon, lat), float64.

        `iters` Newton steps after the affine seed; 4 reach 1e-9 px on satellite RPCs over
        a tile-sized query. Points where the model is singular come out non-finite.
        """
        col, row, alt = self._broadcast(col, row, alt)
        shape = col.shape
        cn = self._norm(col, 1).reshape(self.batch, -1)
        rn = self._norm(row, 0).reshape(self.batch, -1)
        H = self._norm(alt, 4).reshape(self.batch, -1)
        L0, P0 = self._seed(cn, rn, H)
        Ls, Ps = [], []
        for s in range(0, cn.shape[1], _BLOCK):
            sl = slice(s, s + _BLOCK)
            L, P = self._newton(cn[:, sl], rn[:, sl], H[:, sl], L0[:, sl], P0[:, sl], iters)
            Ls.append(L)
            Ps.append(P)
        lon = self._denorm(torch.cat(Ls, 1).reshape(shape), 3)
        lat = self._denorm(torch.cat(Ps, 1).reshape(shape), 2)
        return lon, lat
