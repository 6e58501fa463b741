"""Depth from surface normals for a perspective camera (analytic integration, pure functions).

Conventions (as :mod:`colonorm.geometry`): OpenCV camera frame (+x right, +y down, +z forward);
pixel centres at integer coordinates ``(x, y)`` (x along the width); ``K = [[f1, 0, a], [0, f2, b],
[0, 0, 1]]`` in pixels of the tensor's own resolution (no skew); depth is z-depth; normals are unit
vectors in the camera frame facing the camera (``n . r < 0`` for the ray ``r = K^-1 (x, y, 1)``).

Derivation. The surface point of pixel ``(x, y)`` is ``X = D r`` with ``r = ((x-a)/f1, (y-b)/f2, 1)``.
The normal is orthogonal to both tangents ``dX/dx = D_x r + D (1/f1, 0, 0)`` and
``dX/dy = D_y r + D (0, 1/f2, 0)``, so ``D_x (n . r) + D n1 / f1 = 0``, i.e.::

    d log D / dx = u = -f2 n1 / den,   d log D / dy = v = -f1 n2 / den,
    den = f1 f2 (n . r) = f2 n1 (x - a) + f1 n2 (y - b) + f1 f2 n3          (< 0 for facing normals)

in units of 1/pixel (:func:`log_depth_gradients`; docs/METHOD.md section 3's formula, here in pixel rather than
normalised coordinates: both give the same per-pixel gradient). The sign is checked in the tests on
rendered planes, spheres and colons (OpenCV frame, integer pixel centres).

Integration (:func:`integrate_normals`). The log depth ``z = log D`` of the masked pixels minimises

    sum_edges (z_q - z_p - g_pq)^2 + lam sum_p (z_p - z0_p)^2

over the 4-neighbour edges ``p -> q`` whose two pixels are inside the mask, a sparse Poisson
(least-squares) problem solved exactly by a sparse LU factorisation (scipy ``splu``, float64, on the
CPU; tensors on another device go there and back). The edge target ``g_pq`` is **plane-exact**
**(choice)**: the log-depth step that the tangent plane of ``p`` predicts between ``p`` and ``q``,
``log(-n_p . r_p) - log(-n_p . r_q)``, averaged with the one of ``q``'s tangent plane (exact on any
plane, second order on curved surfaces); where a tangent plane is too oblique to reach the other
pixel's ray, the midpoint rule ``(u_p + u_q) / 2`` is used instead.

Scale. Normals fix depth only up to one factor per connected region of the mask. The tiny
``lam`` (1e-8) ties each region's mean log depth to the prior ``z0`` (the log of ``reference``, or 0)
and leaves the shape untouched (relative bias ~1e-6 on a 300-pixel image). The output is then
scaled so that its masked mean equals the masked mean of ``reference`` (or 1 without one).
Pixels outside the mask get the reference depth (or the masked mean), so the output is positive
everywhere and can feed :func:`colonorm.geometry.normals_from_depth` and the light field.

Differentiable. The solve is a :class:`torch.autograd.Function` whose backward is the adjoint solve
with the same (symmetric) factorisation, so gradients reach the normals (and the reference): the
refinement's phase 1 trains the normal network through L_gt on depth as well as on normals. The mask
is not differentiable. Factorisations depend only on the mask; pass a :class:`FactorCache` to reuse
them (training with a fixed field-of-view mask factorises once).
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla
import torch
import torch.nn.functional as F
from torch import nn

from colonorm.geometry import check_depth, check_intrinsics, check_tensor, rays

# ----------------------------------------------------------------------------------------------
# Gradients
# ----------------------------------------------------------------------------------------------


def _check_normals_K(normals: torch.Tensor, K: torch.Tensor) -> None:
    check_tensor("normals", normals, channels=3)
    check_intrinsics(K, normals)
    if (K[:, 0, 1].abs() > 1e-6 * K[:, 0, 0].abs()).any() or (K[:, 1, 0] != 0).any() or (K[:, 2, :2] != 0).any():
        raise ValueError(f"K: expected a pinhole matrix [[f1, 0, a], [0, f2, b], [0, 0, 1]] without skew, got {K[0].tolist()}")


def log_depth_gradients(normals: torch.Tensor, K: torch.Tensor, eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Normal-implied ``(d log D / dx, d log D / dy)`` per pixel, each ``(B, 1, H, W)``, 1/pixel.

    ``normals`` ``(B, 3, H, W)`` facing the camera, ``K`` ``(B, 3, 3)``. ``den`` (``f1 f2 (n . r)``,
    negative for facing normals) is clamped to at most ``-eps f1 f2 |r|`` so grazing or back-facing
    normals give large but finite gradients.
    """
    _check_normals_K(normals, K)
    H, W = normals.shape[-2:]
    f1 = K[:, 0, 0].reshape(-1, 1, 1, 1)
    f2 = K[:, 1, 1].reshape(-1, 1, 1, 1)
    r = rays(K, H, W)
    ndotr = (normals * r).sum(1, keepdim=True)
    limit = -eps * r.norm(dim=1, keepdim=True)
    den = f1 * f2 * torch.minimum(ndotr, limit)
    return -f2 * normals[:, 0:1] / den, -f1 * normals[:, 1:2] / den


def depth_log_gradients(depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Central differences of ``log depth`` ``(B, 1, H, W)`` along x and y (one-sided on the border), 1/pixel."""
    check_depth("depth", depth)
    z = torch.log(depth)
    zp = F.pad(z, (1, 1, 1, 1), mode="replicate")
    gx = zp[:, :, 1:-1, 2:] - zp[:, :, 1:-1, :-2]
    gy = zp[:, :, 2:, 1:-1] - zp[:, :, :-2, 1:-1]
    # the replicated border halves the span of the one-sided differences
    wx = torch.full((1, 1, 1, z.shape[-1]), 0.5, dtype=z.dtype, device=z.device)
    wy = torch.full((1, 1, z.shape[-2], 1), 0.5, dtype=z.dtype, device=z.device)
    if z.shape[-1] > 1:
        wx[..., 0] = wx[..., -1] = 1.0
    if z.shape[-2] > 1:
        wy[..., 0, :] = wy[..., -1, :] = 1.0
    return gx * wx, gy * wy


def edge_targets(normals: torch.Tensor, K: torch.Tensor, eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Plane-exact log-depth steps along the horizontal ``(B, 1, H, W-1)`` and vertical ``(B, 1, H-1, W)`` edges.

    ``gx[..., y, x] ~ log D(x+1, y) - log D(x, y)``, ``gy[..., y, x] ~ log D(x, y+1) - log D(x, y)``
    (see the module docstring).
    """
    u, v = log_depth_gradients(normals, K, eps)
    H, W = normals.shape[-2:]
    r = rays(K, H, W)
    floor = eps * r.norm(dim=1, keepdim=True)

    def step(n_p, n_q, r_p, r_q, mid):
        a_pp, a_pq = -(n_p * r_p).sum(1, keepdim=True), -(n_p * r_q).sum(1, keepdim=True)
        a_qp, a_qq = -(n_q * r_p).sum(1, keepdim=True), -(n_q * r_q).sum(1, keepdim=True)
        lim_p, lim_q = floor[..., : a_pp.shape[-2], : a_pp.shape[-1]], floor[..., -a_qq.shape[-2]:, -a_qq.shape[-1]:]
        ok = (a_pp > lim_p) & (a_pq > lim_q) & (a_qp > lim_p) & (a_qq > lim_q)

        def safe(a):
            return torch.log(torch.where(ok, a, torch.ones_like(a)))

        exact = 0.5 * (safe(a_pp) - safe(a_pq) + safe(a_qp) - safe(a_qq))
        return torch.where(ok, exact, mid)

    gx = step(normals[..., :, :-1], normals[..., :, 1:], r[..., :, :-1], r[..., :, 1:], 0.5 * (u[..., :, :-1] + u[..., :, 1:]))
    gy = step(normals[..., :-1, :], normals[..., 1:, :], r[..., :-1, :], r[..., 1:, :], 0.5 * (v[..., :-1, :] + v[..., 1:, :]))
    return gx, gy


# ----------------------------------------------------------------------------------------------
# Sparse least squares
# ----------------------------------------------------------------------------------------------


class _Problem:
    """The sparse normal equations ``(A^T A + lam I) z = A^T g + lam z0`` of one mask, factorised once."""

    def __init__(self, mask: np.ndarray, lam: float):
        H, W = mask.shape
        self.mask, self.lam = mask, lam
        self.index = np.full((H, W), -1, dtype=np.int64)
        self.n = int(mask.sum())
        self.index[mask] = np.arange(self.n)
        ex = mask[:, :-1] & mask[:, 1:]
        ey = mask[:-1, :] & mask[1:, :]
        self.ex, self.ey = ex, ey
        p = np.concatenate([self.index[:, :-1][ex], self.index[:-1, :][ey]])
        q = np.concatenate([self.index[:, 1:][ex], self.index[1:, :][ey]])
        self.p, self.q = p, q
        E = len(p)
        rows = np.concatenate([np.arange(E), np.arange(E)])
        A = sp.csr_matrix((np.concatenate([-np.ones(E), np.ones(E)]), (rows, np.concatenate([p, q]))), shape=(E, self.n))
        M = (A.T @ A + lam * sp.identity(self.n, format="csr")).tocsc()
        self.lu = sla.splu(M, permc_spec="MMD_AT_PLUS_A")

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        return self.lu.solve(rhs)


class FactorCache:
    """Holds up to ``size`` factorised problems keyed by mask (least recently used ones are dropped)."""

    def __init__(self, size: int = 8):
        self.size = size
        self._items: OrderedDict = OrderedDict()

    def get(self, mask: np.ndarray, lam: float) -> _Problem:
        key = (mask.shape, lam, hash(np.packbits(mask).tobytes()))
        if key in self._items:
            prob = self._items.pop(key)
            if np.array_equal(prob.mask, mask):
                self._items[key] = prob
                return prob
        prob = _Problem(mask, lam)
        self._items[key] = prob
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return prob

    def __len__(self) -> int:
        return len(self._items)


class _Solve(torch.autograd.Function):
    """``z = M^-1 (A^T g + lam z0)`` in float64. ``M`` is symmetric, so the backward is the adjoint
    solve ``y = M^-1 grad``, then ``grad_g = A y`` and ``grad_z0 = lam y``. Both products with ``A``
    stay in float64 inside: ``M^-1`` amplifies each region's constant mode by ``1 / lam``, which
    ``A`` cancels exactly in float64 but not after a round trip through float32."""

    @staticmethod
    def forward(ctx, g: torch.Tensor, z0: torch.Tensor, problem: _Problem) -> torch.Tensor:
        ctx.problem = problem
        gd = g.detach().cpu().double().numpy()
        rhs = np.bincount(problem.q, weights=gd, minlength=problem.n) - np.bincount(problem.p, weights=gd, minlength=problem.n)
        rhs += problem.lam * z0.detach().cpu().double().numpy()
        return torch.from_numpy(problem.solve(rhs)).to(device=g.device, dtype=g.dtype)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        prob = ctx.problem
        y = prob.solve(grad.detach().cpu().double().numpy())
        grad_g = torch.from_numpy(y[prob.q] - y[prob.p]).to(device=grad.device, dtype=grad.dtype)
        grad_z0 = torch.from_numpy(prob.lam * y).to(device=grad.device, dtype=grad.dtype)
        return grad_g, grad_z0, None


def _masked_mean(x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    return (x * m).sum((1, 2, 3), keepdim=True) / m.sum((1, 2, 3), keepdim=True).clamp(min=1.0)


def integrate_normals(normals: torch.Tensor, K: torch.Tensor, mask: torch.Tensor | None = None,
                      reference: torch.Tensor | None = None, lam: float = 1e-8, eps: float = 1e-3,
                      cache: FactorCache | None = None) -> torch.Tensor:
    """Depth ``(B, 1, H, W)`` whose normals are ``normals`` (up to scale; see the module docstring).

    Args:
        normals: ``(B, 3, H, W)`` unit normals facing the camera, camera frame.
        K: ``(B, 3, 3)`` pinhole intrinsics in pixels of this resolution.
        mask: ``(B, 1, H, W)`` pixels to integrate (bool or {0, 1}); default all. Edges cross only
            between two masked pixels, so a mask that cuts along depth discontinuities (occlusions)
            keeps them from spreading.
        reference: ``(B, 1, H, W)`` positive depth; its log is the prior of each connected region's
            offset and its masked mean the output's (default: prior 0 and masked mean 1).
        lam: weight of the prior (keep it tiny: it only fixes the offsets).
        eps: grazing-angle guard of :func:`log_depth_gradients`.
        cache: reuse factorisations across calls (see :class:`FactorCache`).

    Differentiable with respect to ``normals`` and ``reference``. Runs the solve in float64 on the CPU.
    """
    _check_normals_K(normals, K)
    B, _, H, W = normals.shape
    if mask is None:
        mask_t = torch.ones(B, 1, H, W, dtype=torch.bool, device=normals.device)
    else:
        if not isinstance(mask, torch.Tensor):
            raise ValueError(f"mask: expected a torch.Tensor, got {type(mask).__name__}")
        check_tensor("mask", mask.float(), channels=1)
        if mask.shape != (B, 1, H, W):
            raise ValueError(f"mask: expected shape {(B, 1, H, W)} like the normals, got {tuple(mask.shape)}")
        mask_t = mask > 0.5 if mask.dtype != torch.bool else mask
    if reference is not None:
        check_depth("reference", reference)
        if reference.shape != (B, 1, H, W):
            raise ValueError(f"reference: expected shape {(B, 1, H, W)} like the normals, got {tuple(reference.shape)}")
    if not lam > 0:
        raise ValueError(f"lam: expected a small positive prior weight, got {lam}")
    if mask_t.flatten(1).sum(1).min() == 0:
        raise ValueError("mask: expected at least one masked pixel in every image, got an empty mask")

    gx, gy = edge_targets(normals, K, eps)
    cache = cache if cache is not None else FactorCache(size=B)
    m_np = mask_t[:, 0].cpu().numpy()
    out = []
    for b in range(B):
        prob = cache.get(m_np[b], lam)
        dev = normals.device
        g = torch.cat([gx[b, 0][torch.from_numpy(prob.ex).to(dev)], gy[b, 0][torch.from_numpy(prob.ey).to(dev)]])
        m_b = mask_t[b, 0]
        z0 = torch.log(reference[b, 0][m_b]) if reference is not None else torch.zeros(prob.n, dtype=normals.dtype, device=dev)
        z = _Solve.apply(g, z0, prob)
        zfull = torch.zeros(H, W, dtype=normals.dtype, device=dev).masked_scatter(m_b, z)
        out.append(zfull)
    z = torch.stack(out)[:, None]
    m = mask_t.to(normals.dtype)
    depth = torch.exp(z) * m
    target = _masked_mean(reference, m) if reference is not None else 1.0
    depth = depth * (target / _masked_mean(depth, m))
    fill = reference if reference is not None else _masked_mean(depth, m).expand_as(depth)
    return torch.where(mask_t, depth, fill)


class AnalyticIntegrator(nn.Module):
    """Holds ``lam``, ``eps`` and a :class:`FactorCache`; ``forward`` is :func:`integrate_normals`."""

    def __init__(self, lam: float = 1e-8, eps: float = 1e-3, cache_size: int = 8):
        super().__init__()
        self.lam, self.eps = lam, eps
        self.cache = FactorCache(cache_size)

    def forward(self, normals, K, mask=None, reference=None) -> torch.Tensor:
        return integrate_normals(normals, K, mask, reference, self.lam, self.eps, self.cache)


__all__ = ["AnalyticIntegrator", "FactorCache", "depth_log_gradients", "edge_targets", "integrate_normals", "log_depth_gradients"]
