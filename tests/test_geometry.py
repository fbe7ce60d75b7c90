"""The 4-DOF similarity group by its axioms (jaxlie style), for the JAX functions and the host ones
(`geometry.host`) alike, the host functions against the JAX ones, Jacobians vs finite differences and vs
``jax.jacfwd``, frame overlap."""

import gapmap  # noqa: F401  (float64 before jax)
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gapmap import geometry as _G
from gapmap.geometry import host


class _Jitted:
    """The geometry functions, jit-compiled once per shape (eager op-by-op dispatch made the suite slow)."""

    def __getattr__(self, name):
        f = getattr(_G, name)
        if name in ("corners", "centre", "grid_points", "identity"):
            return f
        static = (1, 2, 3) if name == "overlap_fraction" else ()
        g = jax.jit(f, static_argnums=static)
        setattr(self, name, g)
        return g


G = _Jitted()
IMPLS = pytest.mark.parametrize("impl", [G, host], ids=["jax", "host"])  # every axiom holds for both

SETTINGS = settings(max_examples=50, deadline=None)

params = st.tuples(
    st.floats(0.3, 3.0), st.floats(-np.pi + 1e-6, np.pi), st.floats(-500.0, 500.0), st.floats(-500.0, 500.0)
).map(lambda t: np.asarray(t, np.float64))


def close(a, b, atol=1e-9):
    """Parameters equal as group elements: angles compared on the circle."""
    a, b = np.asarray(a), np.asarray(b)
    d = np.asarray(G.difference(jnp.asarray(a), jnp.asarray(b)))
    scale = np.maximum(1.0, np.abs(b))
    return np.all(np.abs(d) <= atol * scale)


@IMPLS
@SETTINGS
@given(params, params, params)
def test_compose_associative(impl, a, b, c):
    assert close(impl.compose(impl.compose(a, b), c), impl.compose(a, impl.compose(b, c)))


@IMPLS
@SETTINGS
@given(params)
def test_identity_and_inverse(impl, a):
    e = impl.identity()
    assert close(impl.compose(e, a), a) and close(impl.compose(a, e), a)
    assert close(impl.compose(a, impl.inverse(a)), e) and close(impl.compose(impl.inverse(a), a), e)
    assert close(impl.inverse(impl.inverse(a)), a)


@IMPLS
@SETTINGS
@given(params)
def test_matrix_round_trip(impl, a):
    H = np.asarray(impl.to_matrix(a))
    assert close(impl.from_matrix(H), a)
    if impl is G:
        assert close(G.from_matrix(3.0 * H), a)  # homogeneous scale does not matter (host: rows taken as they are)
    s, t = a[0], a[1]
    np.testing.assert_allclose(H[:2, :2], s * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]), atol=1e-12)
    np.testing.assert_allclose(H[:, 2], [a[2], a[3], 1.0])
    np.testing.assert_allclose(H[2, :2], 0.0)


@IMPLS
@SETTINGS
@given(params, params)
def test_compose_is_matrix_product_and_relative(impl, a, b):
    Ha, Hb = np.asarray(impl.to_matrix(a)), np.asarray(impl.to_matrix(b))
    np.testing.assert_allclose(np.asarray(impl.to_matrix(impl.compose(a, b))), Ha @ Hb, rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(np.asarray(impl.to_matrix(impl.inverse(a))), np.linalg.inv(Ha), rtol=1e-10,
                               atol=1e-8)
    rel = impl.relative(a, b)
    np.testing.assert_allclose(np.asarray(impl.to_matrix(rel)), np.linalg.inv(Ha) @ Hb, rtol=1e-10, atol=1e-8)
    assert close(impl.compose(a, rel), b)  # H_i iHj = H_j


@IMPLS
@SETTINGS
@given(params, params, st.lists(st.tuples(st.floats(-300, 300), st.floats(-300, 300)), min_size=1, max_size=6))
def test_transform_points(impl, a, b, pts):
    pts = np.asarray(pts, np.float64)
    H = np.asarray(impl.to_matrix(a))
    ref = (H @ np.c_[pts, np.ones(len(pts))].T).T[:, :2]
    np.testing.assert_allclose(np.asarray(impl.transform_points(a, pts)), ref, rtol=1e-12, atol=1e-9)
    # acting by a composition is acting twice
    np.testing.assert_allclose(np.asarray(impl.transform_points(impl.compose(a, b), pts)),
                               np.asarray(impl.transform_points(a, impl.transform_points(b, pts))), rtol=1e-10,
                               atol=1e-8)


@IMPLS
@SETTINGS
@given(st.floats(-1e3, 1e3))
def test_wrap_angle_range(impl, t):
    w = float(impl.wrap_angle(np.asarray(t)))
    assert -np.pi < w <= np.pi
    assert np.cos(w) == pytest.approx(np.cos(t), abs=1e-9) and np.sin(w) == pytest.approx(np.sin(t), abs=1e-9)


def test_wrap_angle_boundaries_and_difference():
    assert float(G.wrap_angle(jnp.asarray(np.pi))) == pytest.approx(np.pi)
    assert float(G.wrap_angle(jnp.asarray(-np.pi))) == pytest.approx(np.pi)
    d = np.asarray(G.difference(jnp.asarray([1.0, np.pi - 0.1, 0, 0]), jnp.asarray([1.0, -np.pi + 0.1, 0, 0])))
    assert d[1] == pytest.approx(-0.2)


def _fd_jacobians(a, b, h=1e-6, f=None):
    """Central differences of ``f`` (default the JAX `relative`; host functions too), all 4 directions of both
    arguments in one batched call."""
    f = G.relative if f is None else f
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ea = np.diag(h * np.maximum(1.0, np.abs(a)))
    eb = np.diag(h * np.maximum(1.0, np.abs(b)))
    A = np.concatenate([a + ea, a - ea, np.tile(a, (8, 1))])
    B = np.concatenate([np.tile(b, (8, 1)), b + eb, b - eb])
    r = np.asarray(f(A, B))
    Ja = host.difference(r[0:4], r[4:8]).T / (2 * np.diag(ea))[None, :]
    Jb = host.difference(r[8:12], r[12:16]).T / (2 * np.diag(eb))[None, :]
    return Ja, Jb


@SETTINGS
@given(params, params)
def test_relative_jacobians_vs_finite_differences(a, b):
    Ja, Jb = (np.asarray(J) for J in G.relative_jacobians(jnp.asarray(a), jnp.asarray(b)))
    Fa, Fb = _fd_jacobians(a, b)
    scale = 1.0 + np.abs(Fa).max() + np.abs(Fb).max()
    np.testing.assert_allclose(Ja, Fa, atol=1e-6 * scale)
    np.testing.assert_allclose(Jb, Fb, atol=1e-6 * scale)


def test_relative_jacobians_batched():
    rng = np.random.default_rng(0)
    a = np.c_[rng.uniform(0.5, 2, 6), rng.uniform(-3, 3, 6), rng.uniform(-200, 200, (6, 2))]
    b = np.c_[rng.uniform(0.5, 2, 6), rng.uniform(-3, 3, 6), rng.uniform(-200, 200, (6, 2))]
    Ja, Jb = G.relative_jacobians(jnp.asarray(a), jnp.asarray(b))
    assert Ja.shape == (6, 4, 4) and Jb.shape == (6, 4, 4)
    for k in range(6):
        Fa, Fb = _fd_jacobians(a[k], b[k])
        np.testing.assert_allclose(np.asarray(Ja[k]), Fa, atol=1e-5)
        np.testing.assert_allclose(np.asarray(Jb[k]), Fb, atol=1e-5)
    # a (2, 3) batch as well
    Ja2, _ = G.relative_jacobians(jnp.asarray(a).reshape(2, 3, 4), jnp.asarray(b).reshape(2, 3, 4))
    np.testing.assert_allclose(np.asarray(Ja2).reshape(6, 4, 4), np.asarray(Ja), atol=1e-12)


# the host Jacobians (closed form, numba) against the JAX group's forward-mode derivatives: different compilers
# and formulas, so a tolerance (1e-10 of the Jacobian's largest entry: round-off, far below any wrong term)
_JACFWD = {name: jax.jit(jax.jacfwd(getattr(_G, name), argnums=(0, 1))) for name in ("relative", "compose")}


def _assert_jacobians(got, want, rtol=1e-10):
    scale = 1.0 + max(np.abs(np.asarray(w)).max() for w in want)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, np.asarray(w), rtol=rtol, atol=rtol * scale)


@SETTINGS
@given(params, params)
def test_host_jacobians_are_jacfwd_of_the_jax_group(a, b):
    ja, jb = jnp.asarray(a), jnp.asarray(b)
    _assert_jacobians(host.relative_jacobians(a, b), _JACFWD["relative"](ja, jb))
    _assert_jacobians(host.compose_jacobians(a, b), _JACFWD["compose"](ja, jb))
    # the JAX module's own relative_jacobians (vmapped jacfwd) agrees as well
    _assert_jacobians(host.relative_jacobians(a, b), G.relative_jacobians(ja, jb))


@SETTINGS
@given(params, params)
def test_host_jacobians_vs_finite_differences(a, b):
    for jac, f in ((host.relative_jacobians, host.relative), (host.compose_jacobians, host.compose)):
        Ja, Jb = jac(a, b)
        Fa, Fb = _fd_jacobians(a, b, f=f)
        scale = 1.0 + np.abs(Fa).max() + np.abs(Fb).max()
        np.testing.assert_allclose(Ja, Fa, atol=1e-6 * scale, err_msg=f.__name__)
        np.testing.assert_allclose(Jb, Fb, atol=1e-6 * scale, err_msg=f.__name__)


def test_host_group_broadcasts_and_kernels_may_write_in_place():
    rng = np.random.default_rng(1)
    a = np.c_[rng.uniform(0.5, 2, 6), rng.uniform(-3, 3, 6), rng.uniform(-200, 200, (6, 2))]
    b = np.c_[rng.uniform(0.5, 2, 6), rng.uniform(-3, 3, 6), rng.uniform(-200, 200, (6, 2))]
    A, B = a.reshape(2, 3, 4), b.reshape(2, 3, 4)
    for name in ("compose", "relative"):
        f = getattr(host, name)
        assert f(A, B).shape == (2, 3, 4) and f(a[0], b[0]).shape == (4,)
        np.testing.assert_array_equal(f(A, B).reshape(6, 4), np.stack([f(x, y) for x, y in zip(a, b)]))
        np.testing.assert_array_equal(f(a[0], b), np.stack([f(a[0], y) for y in b]))  # (4,) against (6, 4)
        jac = getattr(host, name + "_jacobians")
        Ja, Jb = jac(A, b[:3])
        assert Ja.shape == Jb.shape == (2, 3, 4, 4)
        np.testing.assert_array_equal(Ja[1, 2], jac(a[5], b[2])[0])
    assert host.inverse(A).shape == (2, 3, 4) and host.compose(a[:0], b[:0]).shape == (0, 4)
    assert np.ndim(host.wrap_angle(7.0)) == 0 and host.wrap_angle(np.zeros((2, 3))).shape == (2, 3)
    frozen = a.copy()
    frozen.flags.writeable = False  # e.g. np.asarray of a jax array
    np.testing.assert_array_equal(host.relative(frozen, b), host.relative(a, b))
    # the numba kernels read all of their inputs before writing: the output may be an input
    for kernel, f in ((host.compose_into, host.compose), (host.relative_into, host.relative)):
        for k in (0, 1):
            x, y = a[0].copy(), b[0].copy()
            kernel(x, y, (x, y)[k])
            np.testing.assert_array_equal((x, y)[k], f(a[0], b[0]))
    x = a[0].copy()
    host.inverse_into(x, x)
    np.testing.assert_array_equal(x, host.inverse(a[0]))
    for t in (np.pi, -np.pi, 0.0, 7.5, -1e3):  # the kernels' scalar wrap is wrap_angle
        assert host.wrap(t) == pytest.approx(float(host.wrap_angle(t)), abs=1e-12)


def test_frame_points():
    np.testing.assert_allclose(np.asarray(G.corners(256, 192)), [[0, 0], [255, 0], [255, 191], [0, 191]])
    np.testing.assert_allclose(np.asarray(G.centre(256, 192)), [127.5, 95.5])
    g = np.asarray(G.grid_points(256, 192, 5))
    assert g.shape == (25, 2) and g.min(0).tolist() == [0, 0] and g.max(0).tolist() == [255, 191]


def test_overlap_fraction_sanity():
    w, h = 256.0, 192.0
    assert float(G.overlap_fraction(G.identity(), w, h)) == 1.0
    assert float(G.overlap_fraction(jnp.asarray([1.0, 0.0, 5000.0, 0.0]), w, h)) == 0.0
    half = float(G.overlap_fraction(jnp.asarray([1.0, 0.0, (w - 1) / 2 + 1.0, 0.0]), w, h, n=40))
    assert half == pytest.approx(0.5, abs=0.05)
    # a shift to the other side overlaps as much; a batch gives a batch
    both = np.asarray(G.overlap_fraction(jnp.asarray([[1.0, 0.0, 64.0, 0.0], [1.0, 0.0, -64.0, 0.0]]), w, h, n=40))
    assert both.shape == (2,) and both[0] == pytest.approx(both[1]) and 0.6 < both[0] < 0.85
    # rotating by pi about the frame centre keeps the frame in place
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    p = np.asarray(G.compose(G.compose(jnp.asarray([1.0, 0.0, *c]), jnp.asarray([1.0, np.pi, 0.0, 0.0])),
                             jnp.asarray([1.0, 0.0, *(-c)])))
    assert float(G.overlap_fraction(jnp.asarray(p), w, h)) == pytest.approx(1.0)


@SETTINGS
@given(st.floats(-300.0, 300.0), st.floats(-250.0, 250.0))
def test_overlap_fraction_of_a_translation_counts_grid_rows_and_columns(dx, dy):
    # a translation moves the grid's columns by dx and its rows by dy: the fraction is exactly the share of
    # columns times the share of rows that land inside (computed here without the library)
    w, h, n = 256.0, 192.0, 12
    xs, ys = np.linspace(0.0, w - 1.0, n), np.linspace(0.0, h - 1.0, n)
    cols = np.sum((xs + dx >= -1e-6) & (xs + dx <= w - 1.0 + 1e-6))
    rows = np.sum((ys + dy >= -1e-6) & (ys + dy <= h - 1.0 + 1e-6))
    p = np.array([1.0, 0.0, dx, dy])
    exact = cols * rows / n ** 2
    assert float(G.overlap_fraction(jnp.asarray(p), w, h, n)) == pytest.approx(exact, abs=1e-12)
    assert float(host.overlap_fraction(p, w, h, n)) == pytest.approx(exact, abs=1e-12)


@SETTINGS
@given(params)
def test_overlap_fraction_is_the_shared_area(a):
    # the grid share approximates the exact area of frame j's footprint inside frame i (polygon clipping)
    from gapmap.simulate import footprints, intersection_area

    w, h = 256, 192
    quads = footprints(np.stack([host.identity(), a]), w, h)
    area = intersection_area(quads[0], quads[1]) / (a[0] ** 2 * (w - 1.0) * (h - 1.0))
    assert float(G.overlap_fraction(jnp.asarray(a), float(w), float(h), 60)) == pytest.approx(area, abs=0.05)


_HOST = ("to_matrix", "compose", "inverse", "relative", "difference", "transform_points", "wrap_angle")


@SETTINGS
@given(params, params, st.lists(st.tuples(st.floats(-300, 300), st.floats(-300, 300)), min_size=1, max_size=6))
def test_host_functions_are_the_jax_functions(a, b, pts):
    pts = np.asarray(pts, np.float64)
    ja, jb = jnp.asarray(a), jnp.asarray(b)
    args = {"to_matrix": (a,), "compose": (a, b), "inverse": (a,), "relative": (a, b), "difference": (a, b),
            "transform_points": (a, pts), "wrap_angle": (np.asarray(7.0 * a[1]),)}
    for name in _HOST:
        got = getattr(host, name)(*args[name])
        want = np.asarray(getattr(G, name)(*(jnp.asarray(x) for x in args[name])))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9, err_msg=name)
    H = host.to_matrix(np.stack([a, b]))
    np.testing.assert_allclose(host.from_matrix(H), np.asarray(G.from_matrix(jnp.asarray(H))), atol=1e-12)
    np.testing.assert_array_equal(host.identity(), np.asarray(G.identity()))
    np.testing.assert_array_equal(host.corners(256, 192), np.asarray(G.corners(256, 192)))
    # batched like the JAX ones: a (2, 4) batch of parameters and a (2, K, 2) batch of points
    np.testing.assert_allclose(host.transform_points(np.stack([a, b]), np.stack([pts, pts])),
                               np.asarray(G.transform_points(jnp.stack([ja, jb]), jnp.asarray(np.stack([pts, pts])))),
                               rtol=1e-12, atol=1e-9)
    flipped = a * np.array([-1.0, 1.0, 1.0, 1.0]) + np.array([0.0, np.pi, 0.0, 0.0])  # (-s, theta + pi)
    np.testing.assert_allclose(host.to_matrix(host.canonical(flipped)), host.to_matrix(flipped[None]), atol=1e-9)
    assert host.canonical(flipped)[0, 0] > 0


@SETTINGS
@given(params)
def test_numpy_overlap_fraction_is_the_jax_one(a):
    """The same grid points inside, but for those on a border to round-off (numba and XLA round apart)."""
    a = np.asarray(a, np.float64)
    _, ties = _overlap_fraction_numpy(a, 256.0, 192.0, 10)
    assert float(host.overlap_fraction(a, 256.0, 192.0, 10)) == pytest.approx(
        float(G.overlap_fraction(jnp.asarray(a), 256.0, 192.0, 10)), abs=ties / 100 + 1e-12)


def _overlap_fraction_numpy(p, width, height, n):
    """The numpy form `host.overlap_fraction`'s kernel replaces (the direct reference) -> (fraction, ties): ties
    counts the grid points within 1e-9 px of a border (1e-6 px outside the frame), which another rounding of
    ``H x`` (numba, BLAS, FMA or not: a few ulp of the ~300 px coordinates) may put on either side."""
    gx, gy = np.meshgrid(np.linspace(0.0, width - 1.0, n), np.linspace(0.0, height - 1.0, n))
    q = host.to_matrix(p)[..., :2, :] @ np.stack([gx.ravel(), gy.ravel(), np.ones(n * n)])
    eps = 1e-6
    x, y = q[..., 0, :], q[..., 1, :]
    inside = (x >= -eps) & (x <= width - 1.0 + eps) & (y >= -eps) & (y <= height - 1.0 + eps)
    near = np.minimum(np.minimum(np.abs(x + eps), np.abs(x - (width - 1.0 + eps))),
                      np.minimum(np.abs(y + eps), np.abs(y - (height - 1.0 + eps)))) <= 1e-9
    return inside.mean(-1), near.sum(-1)


@SETTINGS
@given(params, st.sampled_from([2, 3, 10, 17]), st.sampled_from([(256.0, 192.0), (5.0, 3.0), (1.0, 40.0)]))
def test_overlap_fraction_kernel_is_the_numpy_form(a, n, size):
    """Every grid point inside or out as the numpy form decides, but for those on a border to round-off (none for
    the near-identities below: their border points are 1e-7 px or more from the 1e-6 px margin), batched or not."""
    a = np.asarray(a, np.float64)
    w, h = size
    want, ties = _overlap_fraction_numpy(a, w, h, n)
    assert abs(host.overlap_fraction(a, w, h, n) - want) <= ties / n**2 + 1e-12
    for p in (np.array([1.0, 0.0, 0.0, 0.0]), np.array([1.0, 1e-9, 1e-7, -1e-7]), np.array([1.0, np.pi, w - 1, h - 1])):
        want, ties = _overlap_fraction_numpy(p, w, h, n)
        assert ties == 0 and host.overlap_fraction(p, w, h, n) == want
    batch = np.stack([a, a * np.array([1.0, -1.0, 0.5, 2.0])])[None]
    want, ties = _overlap_fraction_numpy(batch, w, h, n)
    assert np.all(np.abs(host.overlap_fraction(batch, w, h, n) - want) <= ties / n**2 + 1e-12)
