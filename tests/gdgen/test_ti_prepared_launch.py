"""gdcore.runtime.PreparedLaunch: a relaunched bound kernel equals the ordinary call."""
import numpy as np
import pytest

from gdcore.runtime import PreparedLaunch, ensure_init

ti = ensure_init()


@ti.kernel
def _axpy(a: ti.f64, n: ti.i32, x: ti.types.ndarray(dtype=ti.f64, ndim=2), y: ti.types.ndarray(dtype=ti.f64, ndim=2)):
    for i, j in ti.ndrange(x.shape[0], x.shape[1]):
        y[i, j] = a * x[i, j] + n


@ti.kernel
def _ret(x: ti.types.ndarray(dtype=ti.f64, ndim=1)) -> ti.f64:
    return x[0]


def test_prepared_launch_reads_inputs_written_in_place():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((7, 5))
    y = np.full_like(x, np.nan)  # poisoned: every element must be written
    p = PreparedLaunch(_axpy, 2.5, 3, x, y)
    assert p.fast  # the CPU backend of the pinned Taichi takes the fast path
    for _ in range(3):
        x[...] = rng.standard_normal(x.shape)  # new input into the bound buffer
        p.launch()
        np.testing.assert_array_equal(y, 2.5 * x + 3)
        y_ref = np.empty_like(y)
        _axpy(2.5, 3, x, y_ref)
        np.testing.assert_array_equal(y, y_ref)


def test_prepared_launch_falls_back_where_it_cannot_bind():
    x = np.arange(3.0)
    assert not PreparedLaunch(_ret, x).fast  # a return value: ordinary calls
    p = PreparedLaunch(_axpy, 1.0, 1, x, x)  # 1-D arrays for 2-D annotations: not bound ...
    assert not p.fast
    with pytest.raises(Exception, match="dim"):  # ... and the ordinary call's error on launch
        p.launch()


def test_prepared_launch_rejects_non_contiguous_buffers():
    x = np.zeros((6, 4))[:, ::2]
    y = np.zeros((6, 2))
    p = PreparedLaunch(_axpy, 1.0, 0, x, y)
    assert not p.fast  # a strided view is not bound by address


@ti.kernel
def _gather(idx: ti.types.ndarray(dtype=ti.i32, ndim=1), x: ti.types.ndarray(dtype=ti.f64, ndim=1),
            y: ti.types.ndarray(dtype=ti.f64, ndim=1)):
    for i in range(idx.shape[0]):
        y[i] = x[idx[i]]


def test_prepared_launch_binds_int32_arrays_and_rejects_other_integer_dtypes():
    x = np.arange(10.0) * 1.5
    idx = np.array([3, 1, 4, 1, 5], np.int32)
    y = np.full(5, np.nan)
    p = PreparedLaunch(_gather, idx, x, y)
    assert p.fast
    for _ in range(2):
        idx[...] = idx[::-1].copy()  # new indices written into the bound buffer
        p.launch()
        np.testing.assert_array_equal(y, x[idx])
    assert not PreparedLaunch(_gather, idx.astype(np.int64), x, y).fast  # not the annotated dtype
