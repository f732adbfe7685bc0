"""gdcore.runtime's compile clock: first launches of each kernel specialisation are counted, later ones not."""
import numpy as np

from gdcore.runtime import compile_breakdown, compile_seconds, ensure_init

ti = ensure_init()  # the one Taichi runtime of the test process (cpu)


@ti.kernel
def _square(a: ti.types.ndarray(dtype=ti.f64, ndim=1), b: ti.types.ndarray(dtype=ti.f64, ndim=1)):
    for i in range(a.shape[0]):
        b[i] = a[i] * a[i]


def test_compile_clock_counts_first_launches_only():
    a = ti.ndarray(ti.f64, (4,), needs_grad=True)
    b = ti.ndarray(ti.f64, (4,), needs_grad=True)
    a.from_numpy(np.arange(4.0))
    b.grad.fill(1.0)  # (ndarray fill is a Taichi kernel of its own: launched before the clock is read)
    s0, n0 = compile_seconds()
    _square(a, b)  # forward: compiled (or loaded from the offline cache) now
    s1, n1 = compile_seconds()
    assert n1 == n0 + 1 and s1 > s0
    for _ in range(3):
        _square(a, b)  # compiled already: not counted
    assert compile_seconds() == (s1, n1)
    _square.grad(a, b)  # the adjoint is another specialisation
    s2, n2 = compile_seconds()
    assert n2 == n1 + 1 and s2 > s1
    np.testing.assert_allclose(a.grad.to_numpy(), 2 * np.arange(4.0))  # d(a^2)/da
    names = compile_breakdown()
    assert "_square" in names and "_square (adjoint)" in names
    assert list(compile_breakdown(top=1).values())[0] == max(names.values())
