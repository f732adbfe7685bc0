"""Neural eigenmode field w = f(x; theta_w) and its exact spatial gradient.

The MLP (default 6 linear layers, width 64, ELU) takes rest positions normalised to the rest
bounding box, x~ = (x - centre) / scale, and returns J learned weight columns. The constant
handle 0 (w_0 = 1) is prepended by :meth:`EigenmodeField.weights`, giving (M, J+1).

The gradient d w / d x is computed *exactly* by forward-mode differentiation through the
network, carried alongside the activations (tangent propagation): for a layer
h' = sigma(W h + b), dh'/dx = sigma'(W h + b) * (W dh/dx). This costs ~4 forward passes,
is differentiable w.r.t. theta (so energy terms train the field), and is batched over points.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as Fn

from gdcore.geometry import PointTree


def _elu_and_grad(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """ELU(z) and ELU'(z) (alpha = 1): z>0 -> (z, 1); else (e^z - 1, e^z)."""
    ez = torch.exp(torch.clamp(z, max=0.0))
    pos = z > 0
    return torch.where(pos, z, ez - 1.0), torch.where(pos, torch.ones_like(z), ez)


class _NearestIndex:
    """Index (M,) of the nearest row of P (S,3) for each row of x (M,3): a k-d tree of P
    (:class:`gdcore.geometry.PointTree`; detached: the index carries no gradient), built once and
    reused while P is the same tensor, unmodified (every fit step queries the gate's points).
    Copies and pickles start empty."""

    def __init__(self):
        self._P, self._version, self._tree = None, None, None

    def __call__(self, x: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
        if P is not self._P or P._version != self._version:
            self._tree = PointTree(P.detach().cpu().double().numpy())
            self._P, self._version = P, P._version
        return torch.as_tensor(self._tree.nearest(x.detach().cpu().double().numpy())[1])

    def __deepcopy__(self, memo):
        return _NearestIndex()

    def __getstate__(self):
        return {}

    def __setstate__(self, state):
        self.__init__()


class EigenmodeField(nn.Module):
    """MLP eigenmode field with built-in rest-bbox normalisation.

    centre (3,) m and scale (m) are buffers: x~ = (x - centre) / scale.
    """

    def __init__(self, n_handles: int, layers: int = 6, width: int = 64,
                 centre=(0.0, 0.0, 0.0), scale: float = 1.0):
        super().__init__()
        if layers < 2:
            raise ValueError("eigenmode MLP needs at least 2 layers")
        self.n_handles = int(n_handles)
        self.arch = {"n_handles": int(n_handles), "layers": int(layers), "width": int(width)}
        dims = [3] + [width] * (layers - 1) + [n_handles]
        self.lins = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.register_buffer("centre", torch.as_tensor(np.asarray(centre, float)).reshape(3).float())
        self.register_buffer("scale", torch.tensor(float(scale)).float())
        self.register_buffer("dir_points", None)  # Dirichlet gate (see set_dirichlet)
        self.register_buffer("dir_free", None)
        self.register_buffer("dir_ramp", None)
        self._nearest_index = _NearestIndex()  # the gate's nearest-point search (cached k-d tree)

    def set_dirichlet(self, points, fixed, ramp: float = 0.0) -> None:
        """Make the learned columns exactly 0 on fixed points: w_j(x) = g(x) f_j(x).

        ``ramp`` = 0: g(x) = 0 where the nearest of ``points`` (S,3) m is ``fixed`` (S,) bool,
        else 1 (piecewise constant: d w / d x = g d f / d x away from the cell boundaries).
        ``ramp`` > 0 (m): g = smoothstep(d(x) / ramp), d the distance to the nearest fixed
        point, so a free point next to a fixed body is elastically tied to it (its d w / d x
        carries the ramp and the elastic energy sees the connection).

        Why: pinning the fixed points then constrains only the constant handle (12 DOFs); with
        smooth unconstrained modes nothing is exactly 0 on a pinned body, the pin couples
        every handle and removes nearly all of them (cabinet: 34 of 36 per axis), so a hinged
        door cannot move. Stored as buffers (saved with the model)."""
        pts = torch.as_tensor(np.asarray(points, float)).reshape(-1, 3)
        free = torch.as_tensor(~np.asarray(fixed, bool).reshape(-1)).to(pts.dtype)
        if len(pts) != len(free):
            raise ValueError(f"set_dirichlet: {len(pts)} points but {len(free)} fixed flags")
        if not (np.isfinite(ramp) and ramp >= 0):
            raise ValueError(f"set_dirichlet: ramp must be a length >= 0 m (got {ramp!r})")
        dt = self.scale.dtype
        self.register_buffer("dir_points", pts.to(dt))
        self.register_buffer("dir_free", free.to(dt))
        self.register_buffer("dir_ramp", torch.tensor(float(ramp), dtype=dt))

    def gate(self, x: torch.Tensor, with_grad: bool = False):
        """Dirichlet gate at world points x: g (M,1) (and d g / d x (M,3) 1/m with
        ``with_grad``), or None without one."""
        if self.dir_points is None:
            return None
        P = self.dir_points.to(x.dtype)
        ramp = float(self.dir_ramp) if self.dir_ramp is not None else 0.0
        if ramp <= 0:
            g = self.dir_free.to(x.dtype)[self._nearest_index(x, P)].unsqueeze(-1)
            return (g, torch.zeros_like(x)) if with_grad else g
        Pf = P[self.dir_free < 0.5]
        diff = x - Pf[self._nearest_index(x, Pf)]
        d = diff.norm(dim=-1, keepdim=True)
        # d below 1e-6 ramp: the point is a fixed point (stored at float32 it is ~1e-9 m away)
        u = torch.where(d < 1e-6 * ramp, torch.zeros_like(d), (d / ramp).clamp(max=1.0))
        g = u * u * (3 - 2 * u)
        if not with_grad:
            return g
        dg = (6 * u * (1 - u) / ramp) * diff / d.clamp_min(1e-30)
        return g, dg

    @torch.no_grad()
    def data_init(self, x: torch.Tensor, std: float = 1.0) -> None:
        """Rescale the last layer so each learned column has mean 0 and std ``std`` over
        the rest points x (M,3) (data-dependent init: the default init gives nearly constant,
        tiny columns after 6 ELU layers, which makes the first steps slow)."""
        h = self.normalise(x)
        for lin in self.lins[:-1]:
            h = Fn.elu(lin(h))
        last = self.lins[-1]
        out = h @ last.weight.T
        sd = out.std(0).clamp_min(1e-12)
        last.weight.mul_((std / sd)[:, None])
        last.bias.copy_(-(out.mean(0) * std / sd))

    @torch.no_grad()
    def orthonormalise(self, x: torch.Tensor) -> None:
        """Mix the learned columns linearly so that w^T w / N = I exactly on x (M,3): the
        last layer becomes L^{-1} (W, b) with L L^T = w^T w / N (Cholesky, float64). The span of
        {w_j, w_j x} (the affine reduced-order subspace) is unchanged by an invertible mixing."""
        import copy

        w = copy.deepcopy(self).double()(x.double())
        G = w.T @ w / len(w)
        L = torch.linalg.cholesky(G)
        last = self.lins[-1]
        Wn = torch.linalg.solve_triangular(L, last.weight.double(), upper=False)
        bn = torch.linalg.solve_triangular(L, last.bias.double()[:, None], upper=False)[:, 0]
        last.weight.copy_(Wn.to(last.weight.dtype))
        last.bias.copy_(bn.to(last.bias.dtype))

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.centre) / self.scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Learned columns w (M,J) at world points x (M,3) m."""
        h = self.normalise(x)
        for i, lin in enumerate(self.lins):
            h = lin(h)
            if i < len(self.lins) - 1:
                h = Fn.elu(h)
        g = self.gate(x)
        return h if g is None else h * g

    def forward_with_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """w (M,J) and exact d w / d x (M,J,3) in 1/m at world points x (M,3) m."""
        h = self.normalise(x)
        M = h.shape[0]
        # tangent dh/dx~ (M, width, 3); at the input it is the identity
        dh = torch.eye(3, dtype=h.dtype, device=h.device).expand(M, 3, 3)
        for i, lin in enumerate(self.lins):
            W = lin.weight  # (out, in)
            h = lin(h)
            dh = torch.einsum("oi,mid->mod", W, dh)
            if i < len(self.lins) - 1:
                h, dsig = _elu_and_grad(h)
                dh = dh * dsig.unsqueeze(-1)
        dh = dh / self.scale  # chain rule through x~ = (x - c)/s
        gg = self.gate(x, with_grad=True)
        if gg is not None:
            g, dg = gg
            h, dh = h * g, dh * g.unsqueeze(-1) + h.unsqueeze(-1) * dg.unsqueeze(1)
        return h, dh

    # -------------------------------------------------------------- with handle 0
    def weights(self, x: torch.Tensor, with_grad: bool = False):
        """w (M,J+1) with the constant column 0 = 1; with_grad adds grad (M,J+1,3) (col 0 = 0)."""
        if not with_grad:
            w = self.forward(x)
            return torch.cat([torch.ones_like(w[:, :1]), w], 1)
        w, g = self.forward_with_grad(x)
        w = torch.cat([torch.ones_like(w[:, :1]), w], 1)
        g = torch.cat([torch.zeros_like(g[:, :1]), g], 1)
        return w, g


@torch.no_grad()
def evaluate(field: EigenmodeField, points: np.ndarray, chunk: int = 8192,
             dtype=torch.float64) -> tuple[np.ndarray, np.ndarray]:
    """(w (M,J+1), grad_w (M,J+1,3) 1/m) at points (M,3) m, evaluated in ``dtype``
    (a float64 copy of the weights: deterministic, and the gradient is exact for the
    function that is evaluated)."""
    import copy

    f = copy.deepcopy(field).to(dtype)
    pts = torch.as_tensor(np.asarray(points, float), dtype=dtype)
    ws, gs = [], []
    for s in range(0, len(pts), chunk):
        w, g = f.weights(pts[s:s + chunk], with_grad=True)
        ws.append(w)
        gs.append(g)
    return torch.cat(ws).numpy(), torch.cat(gs).numpy()
