"""Eigenmode field: exact spatial gradient and deformation gradient vs finite differences."""
import numpy as np
import torch

from gdgen.fit.eigenmodes import EigenmodeField
from gdgen.fit.losses import ortho_loss
from gdgen.fit.handles import deform, deform_with_F, quat_to_matrix
from gdgen.fit.material_field import knn_indices, lsq_gradient, lsq_gradient_operator, local_variance


def _field(seed=0, J=5):
    torch.manual_seed(seed)
    f = EigenmodeField(J, 6, 64, centre=(0.1, -0.2, 0.3), scale=0.7).double()
    f.data_init(torch.randn(200, 3, dtype=torch.float64) * 0.5)
    return f


def test_grad_w_matches_central_differences_and_autograd():
    """Forward-mode d w/d x vs (a) reverse-mode autograd (exact, round-off) and (b) central FD.

    FD error: O(h^2 * third derivative) + O(eps/h) at smooth points (~1e-9 at h = 1e-5), but ELU
    is only C^1 (its second derivative jumps at 0), so a point whose pre-activation lies within
    h of 0 has an O(h * jump) error: the median error gets the smooth bound, the maximum O(h).
    """
    f = _field()
    x = torch.randn(40, 3, dtype=torch.float64) * 0.5
    w, g = f.forward_with_grad(x)
    xa = x.clone().requires_grad_(True)
    wa = f(xa)
    ga = torch.stack([torch.autograd.grad(wa[:, j].sum(), xa, retain_graph=True)[0] for j in range(wa.shape[1])], 1)
    np.testing.assert_allclose(g.detach().numpy(), ga.numpy(), rtol=1e-12, atol=1e-12)
    h = 1e-5
    fd = torch.stack([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in torch.eye(3, dtype=torch.float64)], -1)
    err = (g - fd).abs().detach()
    assert err.median().item() < 1e-8
    assert err.max().item() < 10 * h
    np.testing.assert_allclose(w.detach().numpy(), f(x).detach().numpy(), rtol=0, atol=1e-13)


def test_deformation_gradient_matches_central_differences():
    """F = d phi/d x from w, grad w (exact) vs central differences of phi on random handles."""
    rng = np.random.default_rng(0)
    f = _field(1)
    x = torch.as_tensor(rng.normal(size=(30, 3)) * 0.5)
    B, H = 4, f.n_handles + 1
    R = quat_to_matrix(torch.as_tensor(rng.normal(size=(B, H, 4))))
    t = torch.as_tensor(rng.normal(size=(B, H, 3)) * 0.3)
    w, gw = f.weights(x, with_grad=True)
    pos, F = deform_with_F(x, w, gw, R, t)
    np.testing.assert_allclose(pos.detach().numpy(), deform(x, w, R, t).detach().numpy(), atol=1e-13)
    h = 1e-5
    cols = []
    for e in torch.eye(3, dtype=torch.float64):
        pp = deform(x + h * e, f.weights(x + h * e), R, t)
        pm = deform(x - h * e, f.weights(x - h * e), R, t)
        cols.append((pp - pm) / (2 * h))
    F_fd = torch.stack(cols, -1)  # (B,M,3,3): column d = d phi / d x_d
    # same error budget as the grad-w test (smooth points O(h^2), ELU kinks O(h))
    err = (F - F_fd).abs().detach()
    assert err.median().item() < 1e-8
    assert err.max().item() < 10 * h
    # and against reverse-mode autograd of phi (exact up to round-off)
    xa = x.clone().requires_grad_(True)
    pa = deform(xa, f.weights(xa), R, t)
    Fa = torch.stack([torch.stack([torch.autograd.grad(pa[b, :, i].sum(), xa, retain_graph=True)[0]
                                   for i in range(3)], 1) for b in range(B)])
    np.testing.assert_allclose(F.detach().numpy(), Fa.numpy(), rtol=1e-11, atol=1e-11)


def _deform_reference(x, w, R, t):
    """phi(x) = x + sum_h w_h (R_h x + t_h - x), one handle at a time (slow reference)."""
    out = x[None].expand(R.shape[0], -1, -1).clone()
    for h in range(R.shape[1]):
        Tx = torch.einsum("bij,mj->bmi", R[:, h], x) + t[:, h, None]
        out = out + w[None, :, h, None] * (Tx - x[None])
    return out


def test_deform_matches_the_per_handle_reference_forward_and_backward():
    """The GEMM form of phi equals the per-handle sum, and so do its gradients with respect to
    the weights, the quaternions and the translations (float64: round-off only)."""
    rng = np.random.default_rng(3)
    B, M, H = 5, 40, 7
    x = torch.as_tensor(rng.normal(size=(M, 3)))
    leaves = [torch.as_tensor(rng.normal(size=s)).requires_grad_(True) for s in ((M, H), (B, H, 4), (B, H, 3))]
    up = torch.as_tensor(rng.normal(size=(B, M, 3)))
    outs, grads = [], []
    for fn in (deform, _deform_reference):
        w, q, t = leaves
        phi = fn(x, w, quat_to_matrix(q), t)
        outs.append(phi.detach())
        grads.append(torch.autograd.grad((phi * up).sum(), leaves))
    np.testing.assert_allclose(outs[0].numpy(), outs[1].numpy(), rtol=0, atol=1e-12)
    for ga, gb in zip(*grads):
        np.testing.assert_allclose(ga.numpy(), gb.numpy(), rtol=1e-10, atol=1e-11)


def test_dirichlet_gate_follows_new_and_changed_gate_points():
    """The hard gate is 0 exactly at the points nearest a fixed gate point, after the gate is
    set again with other points and after its points are changed in place (load_state_dict)."""
    rng = np.random.default_rng(4)
    f = _field(J=3)
    x = torch.as_tensor(rng.uniform(-0.5, 0.5, (60, 3)))

    def expected_zero(P, fixed):  # brute force: is the nearest gate point of each x fixed?
        d = np.linalg.norm(x.numpy()[:, None] - P[None], axis=-1)
        return fixed[d.argmin(1)]

    for k in range(2):
        P = rng.uniform(-0.5, 0.5, (50, 3))
        fixed = P[:, k] < 0.0
        f.set_dirichlet(P, fixed)
        zero = (f(x) == 0).all(1).numpy()
        assert zero.any() and np.array_equal(zero, expected_zero(P, fixed))
    P2 = rng.uniform(-0.5, 0.5, (50, 3))
    state = f.state_dict()
    state["dir_points"] = torch.as_tensor(P2)
    f.load_state_dict(state)  # copies into the same buffer
    zero = (f(x) == 0).all(1).numpy()
    assert np.array_equal(zero, expected_zero(P2, fixed))


def test_identity_handles_give_rest_shape_exactly():
    f = _field(2)
    x = torch.randn(25, 3, dtype=torch.float64)
    H = f.n_handles + 1
    pos, F = deform_with_F(x, *f.weights(x, with_grad=True), torch.eye(3, dtype=torch.float64).repeat(1, H, 1, 1),
                           torch.zeros(1, H, 3, dtype=torch.float64))
    assert torch.equal(pos[0], x)
    assert torch.equal(F[0], torch.eye(3, dtype=torch.float64).expand(25, 3, 3))


def test_ortho_loss_zero_for_orthonormal_columns():
    """(1/J^2) sum (w_j.w_j'/N - delta)^2 = 0 for columns with w^T w / N = I."""
    N, J = 64, 4
    Q, _ = torch.linalg.qr(torch.randn(N, J, dtype=torch.float64))
    assert ortho_loss(Q * np.sqrt(N)).item() < 1e-24
    assert abs(ortho_loss(torch.zeros(N, J, dtype=torch.float64)).item() - J / J**2) < 1e-15


def test_knn_lsq_gradient_exact_for_linear_field():
    """g = argmin sum_j |(f_j - f_i) - g (x_j - x_i)|^2 recovers A exactly for f = A x + c."""
    rng = np.random.default_rng(4)
    x = rng.uniform(-1, 1, (300, 3))
    A = rng.normal(size=(6, 3))
    fvals = x @ A.T + rng.normal(size=6)
    idx = knn_indices(x, 20)
    assert idx.shape == (300, 20) and not (idx == np.arange(300)[:, None]).any()
    L = torch.as_tensor(lsq_gradient_operator(x, idx))
    g = lsq_gradient(torch.as_tensor(fvals), torch.as_tensor(idx), L)
    np.testing.assert_allclose(g.numpy(), np.broadcast_to(A, (300, 6, 3)), rtol=0, atol=1e-10)
    # constant field: zero variance
    v = local_variance(torch.ones(300, 2, dtype=torch.float64), torch.as_tensor(idx))
    assert v.abs().max().item() == 0.0


def test_orthonormalise_is_an_invertible_mixing():
    """After orthonormalise(x): w'^T w'/N = I on x and w' = w M (same span, so the same
    affine reduced subspace {w_j, w_j x}); gradients mix the same way."""
    f = _field(3, J=4)
    x = torch.randn(300, 3, dtype=torch.float64) * 0.5
    w0, g0 = f.forward_with_grad(x)
    f.orthonormalise(x)
    w1, g1 = f.forward_with_grad(x)
    w0, w1, g0, g1 = (a.detach().numpy() for a in (w0, w1, g0, g1))
    np.testing.assert_allclose(w1.T @ w1 / len(w1), np.eye(4), atol=1e-10)
    M, *_ = np.linalg.lstsq(w0, w1, rcond=None)
    np.testing.assert_allclose(w0 @ M, w1, atol=1e-9)
    np.testing.assert_allclose(np.einsum("njd,jk->nkd", g0, M), g1, atol=1e-8)


def test_dirichlet_gate_zero_on_fixed_points_and_exact_gradient():
    """Hard gate: w_j = 0 (exactly) at fixed points and = f_j at free ones. Ramp gate
    g = smoothstep(d / ramp): forward-mode d w / d x matches central differences (g is C^1,
    so the same FD bounds as the plain field apply away from the kink of the nearest-point
    distance d, which random points avoid almost surely at h = 1e-6)."""
    rng = np.random.default_rng(0)
    P = rng.uniform(-0.5, 0.5, (80, 3))
    fixed = P[:, 0] < -0.1
    x = torch.as_tensor(rng.uniform(-0.5, 0.5, (30, 3)))
    plain = _field(J=4)
    hard = _field(J=4)
    hard.set_dirichlet(P, fixed)
    Pt = torch.as_tensor(P)
    assert torch.all(hard(Pt)[torch.as_tensor(fixed)] == 0)
    assert torch.equal(hard(Pt)[torch.as_tensor(~fixed)], plain(Pt)[torch.as_tensor(~fixed)])
    w, g = hard.weights(Pt, with_grad=True)
    assert torch.all(w[torch.as_tensor(fixed), 0] == 1) and torch.all(g[torch.as_tensor(fixed)] == 0)
    ramp = _field(J=4)
    ramp.set_dirichlet(P, fixed, ramp=0.2)
    assert torch.all(ramp(Pt)[torch.as_tensor(fixed)] == 0)
    w, g = ramp.forward_with_grad(x)
    h = 1e-6
    fd = torch.stack([(ramp(x + h * e) - ramp(x - h * e)) / (2 * h) for e in torch.eye(3, dtype=torch.float64)], -1)
    assert (g - fd).abs().max().item() < 1e-6 * max(1.0, g.abs().max().item())
    # far from the fixed set (d >= ramp) the ramp gate is the identity
    far = torch.as_tensor(P[~fixed][np.min(np.linalg.norm(P[~fixed][:, None] - P[fixed][None], axis=-1), 1) > 0.2])
    assert len(far) > 0 and torch.equal(ramp(far), plain(far))


def test_dirichlet_gate_leaves_only_the_constant_handle_pinned():
    """With gated modes, pinning the fixed points removes exactly the constant handle's
    4 DOFs per axis in the reduced solver (ungated smooth modes lose more)."""
    from gdgen.reduced_model import ReducedModel
    from gdgen.fit.eigenmodes import evaluate
    from gdgen.sim.reduced_solver import ReducedSolver

    rng = np.random.default_rng(1)
    P = rng.uniform(-0.5, 0.5, (200, 3))
    fixed = P[:, 0] < -0.2
    removed = {}
    for gated in (False, True):
        f = _field(J=4)
        if gated:
            f.set_dirichlet(P, fixed)
        w, gw = evaluate(f, P)
        m = ReducedModel(rest_points=P, w=w, grad_w=gw, volume=np.full(200, 1e-3 / 200), mass=np.full(200, 1e-3),
                         E=np.tile([1e5, 0, 0, 0], (200, 1)), nu=0.3, axes=np.eye(3), info={})
        removed[gated] = ReducedSolver(m, 1 / 30, fixed=fixed).n_removed
    assert removed[True] == 4 and removed[False] > 4
