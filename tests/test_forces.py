"""Tests for vacjax.sim.forces (human force profiles as data)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vacjax.setup import profiles
from vacjax.sim import forces as F

DT = 1e-3
DUR = 8.0


# Compiled once per shape; eager op-by-op dispatch would dominate the test time.
ev = jax.jit(F.evaluate)
_grid = jax.jit(jax.vmap(F.evaluate, in_axes=(None, 0)))
_batch_grid = jax.jit(jax.vmap(jax.vmap(F.evaluate, in_axes=(None, 0)), in_axes=(0, None)))


def _dense(profile, t_end=DUR, dt=DT):
    ts = np.arange(0.0, t_end + dt / 2, dt)
    return ts, np.asarray(_grid(profile, jnp.asarray(ts)))


def _batch_dense(profiles, t_end=DUR, dt=DT):
    ts = np.arange(0.0, t_end + dt / 2, dt)
    return ts, np.asarray(_batch_grid(profiles, jnp.asarray(ts)))  # (B, T, n)


@pytest.fixture(scope="module")
def random_batch():
    keys = jax.random.split(jax.random.key(123), 128)
    gen = jax.jit(jax.vmap(lambda k: profiles.random_profile(k, 3, duration=DUR, axes=(0, 2))))
    return gen(keys)


# ---------------------------------------------------------------------------------- paper-push


@pytest.mark.parametrize(
    "t, expected",
    [
        (0.0, 0.0),
        (0.25, -2.5),
        (0.5, -5.0),
        (1.5, -5.0),
        (2.5, -5.0),
        (2.75, -6.0),
        (3.0, -7.0),
        (3.5, -7.0),
        (4.0, -7.0),
        (4.5, -5.0),
        (5.0, -5.0),
        (6.0, -5.0),
        (6.5, 0.0),
        (7.0, 0.0),
        (8.0, 0.0),
        (20.0, 0.0),
        (-1.0, 0.0),
    ],
)
def test_paper_push_values(t, expected):
    p = profiles.make_profile("paper-push", 3, axis=1)
    f = np.asarray(ev(p, t))
    assert f.shape == (3,)
    np.testing.assert_allclose(f[1], expected, atol=1e-5)
    np.testing.assert_array_equal(f[[0, 2]], 0.0)


def test_paper_push_continuity_and_axis():
    p = profiles.make_profile("paper-push", 3, axis=1)
    assert p.knot_t.shape == (F.N_KNOTS,) and p.knot_f.shape == (F.N_KNOTS, 3)
    assert np.all(np.diff(np.asarray(p.knot_t)) >= 0)
    ts, f = _dense(p)
    assert np.all(f[:, [0, 2]] == 0.0)
    # Continuous: the largest step on a 1 ms grid is max slope (5 N / 0.5 s = 10 N/s) * dt.
    assert np.abs(np.diff(f[:, 1])).max() <= 10.0 * DT * 1.01
    assert f[:, 1].min() == pytest.approx(-7.0, abs=1e-5)
    assert f[:, 1].max() == pytest.approx(0.0, abs=1e-6)


def test_paper_push_parameters_override():
    times = [0.0, 0.5, 3.0, 3.5, 5.0, 5.5, 7.0, 7.5]
    p = profiles.make_profile("paper-push", 2, axis=0, nominal=-4.0, peak=-9.0, times=times)
    np.testing.assert_allclose(ev(p, 4.0)[0], -9.0, atol=1e-5)
    np.testing.assert_allclose(ev(p, 6.0)[0], -4.0, atol=1e-5)
    np.testing.assert_allclose(ev(p, 7.5)[0], 0.0, atol=1e-6)


# ------------------------------------------------------------------------------ other named ones


def test_named_profiles_basic():
    for name in profiles.PROFILES:
        p = profiles.make_profile(name, 2, axis=1)
        assert p.knot_t.shape == (F.N_KNOTS,)
        ts, f = _dense(p, t_end=profiles.PROFILE_DURATIONS[name], dt=1e-2)
        assert np.all(np.isfinite(f)) and np.all(f[:, 0] == 0.0), name
    assert set(profiles.PROFILE_DURATIONS) == set(profiles.PROFILES) == set(profiles.PROFILE_DEFAULTS)


def test_step_ramp_pulse_sine_zero():
    s = profiles.make_profile("step", 1, value=3.0, t0=1.0, rise=0.0)
    assert float(ev(s, 0.999)[0]) == 0.0
    assert float(ev(s, 1.0)[0]) == pytest.approx(3.0)  # right-continuous ideal step
    r = profiles.make_profile("ramp", 1, slope=2.0, t0=1.0, t1=3.0)
    assert float(ev(r, 2.0)[0]) == pytest.approx(2.0)
    assert float(ev(r, 10.0)[0]) == pytest.approx(4.0)
    pu = profiles.make_profile("pulse", 1, value=-5.0, t0=1.0, t1=2.0)
    assert [float(ev(pu, t)[0]) for t in (0.5, 1.5, 2.5)] == pytest.approx([0, -5, 0])
    si = profiles.make_profile("sine", 1, amplitude=2.0, freq=0.5, offset=1.0)
    assert float(ev(si, 0.5)[0]) == pytest.approx(3.0, abs=1e-5)
    z = profiles.make_profile("zero", 4)
    assert np.all(np.asarray(ev(z, 1.234)) == 0.0)


def test_following_grip_range():
    p = profiles.make_profile("following-grip", 2)
    ts, f = _dense(p, t_end=10.0)
    g = -f[ts >= 1.0, 0]
    assert g.min() >= 2.0 - 1e-5 and g.max() <= 6.0 + 1e-5
    assert f[0, 0] == pytest.approx(0.0, abs=1e-6)
    assert np.abs(np.diff(f[:, 0])).max() / DT < 10.0  # smooth: slow slopes


# ---------------------------------------------------------------------------------- validation


def test_unknown_profile_name():
    with pytest.raises(ValueError, match="paper-pushh") as e:
        profiles.make_profile("paper-pushh", 2)
    for known in profiles.PROFILES:
        assert known in str(e.value)


def test_bad_parameters():
    with pytest.raises(ValueError, match=r"'valu'.*3\.5.*value, t0, rise"):
        profiles.make_profile("step", 1, valu=3.5)
    with pytest.raises(ValueError, match=r"'rise'=-1.*>= 0"):
        profiles.make_profile("step", 1, rise=-1)
    with pytest.raises(ValueError, match=r"'times'.*8 finite numbers"):
        profiles.make_profile("paper-push", 1, times=[0.0, 1.0])
    with pytest.raises(ValueError, match=r"'times'.*non-decreasing"):
        profiles.make_profile("paper-push", 1, times=[0, 1, 2, 3, 4, 5, 7, 6])
    with pytest.raises(ValueError, match="t1"):
        profiles.make_profile("pulse", 1, t0=2.0, t1=1.0)
    with pytest.raises(ValueError, match="axis=3"):
        profiles.make_profile("zero", 3, axis=3)
    with pytest.raises(ValueError, match="n_knots"):
        profiles.random_profile(jax.random.key(0), 1, duration=1.0, n_knots=16, bandwidth_hz=3.0)


# -------------------------------------------------------------------------- jit / vmap / random


def test_evaluate_jit_vmap_matches_loop(random_batch):
    t = 3.3
    batched = jax.jit(jax.vmap(F.evaluate, in_axes=(0, None)))(random_batch, t)
    assert batched.shape == (128, 3)
    for b in (0, 17, 127):
        single = jax.tree.map(lambda x: x[b], random_batch)
        np.testing.assert_allclose(batched[b], ev(single, t), rtol=1e-6, atol=1e-6)
    # per-instance times as well
    ts = jnp.linspace(0.0, DUR, 128)
    out = jax.jit(jax.vmap(F.evaluate))(random_batch, ts)
    assert out.shape == (128, 3) and np.all(np.isfinite(out))


def test_random_reproducible_and_distinct():
    gen = jax.jit(lambda k: profiles.random_profile(k, 2, duration=DUR))
    a = gen(jax.random.key(7))
    b = gen(jax.random.key(7))
    c = gen(jax.random.key(8))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.array_equal(np.asarray(a.knot_f), np.asarray(c.knot_f))
    assert not np.array_equal(np.asarray(a.knot_t), np.asarray(c.knot_t))


def test_random_family_limits(random_batch):
    p = random_batch
    kt = np.asarray(p.knot_t)
    assert np.all(np.diff(kt, axis=1) >= 0)
    assert np.all(np.diff(kt, axis=1) >= 1.0 / (2 * 3.0) - 1e-5)  # default n_knots: no padding
    ts, f = _batch_dense(p)
    # only the chosen axes
    assert np.all(f[:, :, 1] == 0.0)
    fa = f[:, :, [0, 2]]
    assert np.abs(fa).max() <= 8.0 + 1e-4  # amplitude limit
    # sign=-1; evaluate sums 15 knot differences of up to 8 N in float32 (≈ 15·8·eps ≈ 1.4e-5)
    assert np.all(fa <= 2e-5)
    slope = np.abs(np.diff(fa, axis=1)) / DT
    assert slope.max() <= 40.0 * 1.001 + 1e-2  # slope limit
    np.testing.assert_allclose(fa[:, 0], 0.0, atol=1e-6)  # starts at 0
    np.testing.assert_allclose(fa[:, -1], 0.0, atol=1e-4)  # returns to 0 at the end
    # typical knots reach the amplitude range
    assert np.median(np.abs(np.asarray(p.knot_f)[:, 1:-1, 0])) > 2.0


def test_random_family_spectrum(random_batch):
    ts, f = _batch_dense(random_batch)
    x = f[:, :, 0]  # zero at both ends, so no window needed
    spec = np.abs(np.fft.rfft(x, n=4 * x.shape[1], axis=1)) ** 2
    freqs = np.fft.rfftfreq(4 * x.shape[1], DT)
    frac = spec[:, freqs < 5.0].sum(1) / spec.sum(1)
    assert frac.min() > 0.95


def test_random_sign_none_and_options():
    keys = jax.random.split(jax.random.key(3), 64)
    p = jax.jit(jax.vmap(lambda k: profiles.random_profile(k, 1, duration=4.0, sign=None, n_knots=6,
                                            amplitude=(1.0, 3.0), max_slope=20.0)))(keys)
    kf = np.asarray(p.knot_f)[:, :, 0]
    signs = np.sign(kf[:, 2])
    assert (signs > 0).any() and (signs < 0).any()
    assert np.abs(kf).max() <= 3.0 + 1e-5
    # padding repeats the last knot
    assert np.all(np.asarray(p.knot_t)[:, 5:] == 4.0)


# ------------------------------------------------------------------------------------ gradients


def test_gradients_finite():
    p = profiles.make_profile("paper-push", 2)

    def loss(knot_f, t):
        return jnp.sum(F.evaluate(p._replace(knot_f=knot_f), t) ** 2)

    gloss = jax.jit(jax.grad(loss))

    for t in (0.0, 0.25, 2.5, 3.2, 6.5, 7.0, 100.0):  # knot times, mid-segment, past the padding
        g = gloss(p.knot_f, t)
        assert np.all(np.isfinite(g))
    g = gloss(p.knot_f, 3.5)
    assert float(g[3, 0]) != 0.0  # the -7 N knot moves the force at 3.5 s
    # grad w.r.t. time and knot times, including a zero-length (step) segment
    s = profiles.make_profile("step", 1, rise=0.0, t0=1.0)
    gt = jax.grad(lambda t: ev(s, t)[0])(1.0)
    gk = jax.grad(lambda kt: ev(s._replace(knot_t=kt), 1.0)[0])(s.knot_t)
    assert np.isfinite(gt) and np.all(np.isfinite(gk))
    gr = jax.grad(lambda t: ev(p, t)[0])(0.25)
    assert float(gr) == pytest.approx(-10.0, rel=1e-4)


# ------------------------------------------------------------------------------------- perturb


def test_perturb_profile():
    base = profiles.make_profile("paper-push", 2)
    keys = jax.random.split(jax.random.key(0), 64)
    pp = jax.jit(jax.vmap(lambda k: profiles.perturb_profile(k, base, time_jitter=0.1,
                                                      amplitude_jitter=0.2)))(keys)
    kt, bt = np.asarray(pp.knot_t), np.asarray(base.knot_t)
    assert np.all(np.diff(kt, axis=1) >= 0)  # monotone
    assert np.abs(kt - bt).max() <= 0.1 + 1e-5
    assert np.abs(kt - bt).max() > 0.01
    assert np.all(kt >= 0.0)
    np.testing.assert_array_equal(kt[:, 7:], np.repeat(kt[:, 7:8], F.N_KNOTS - 7, axis=1))
    ratio = np.asarray(pp.knot_f)[:, 1, 0] / -5.0  # plateau scale = 1 + eps
    assert np.all(np.abs(ratio - 1.0) <= 0.2 + 1e-5) and ratio.std() > 0.01
    # plateaus stay plateaus (one scale per axis)
    np.testing.assert_allclose(pp.knot_f[:, 1, 0], pp.knot_f[:, 2, 0], rtol=1e-6)
    assert np.all(np.asarray(pp.knot_f)[:, :, 1] == 0.0)
    # an ideal step keeps its shape, just moves
    s = profiles.make_profile("step", 1, rise=0.0, t0=1.0)
    ps = jax.jit(jax.vmap(lambda k: profiles.perturb_profile(k, s, time_jitter=0.05,
                                                      amplitude_jitter=0.0)))(keys)
    st = np.asarray(ps.knot_t)
    assert np.all(st[:, 0] == st[:, 1]) and np.abs(st[:, 0] - 1.0).max() <= 0.05 + 1e-6
    assert np.unique(st[:, 0]).size > 10
    # same key, same bits
    a = jax.jit(lambda k: profiles.perturb_profile(k, base, time_jitter=0.1, amplitude_jitter=0.2))(keys[0])
    for x, y in zip(a, jax.tree.map(lambda x: x[0], pp)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_stack_profiles():
    ps = [profiles.make_profile(n, 2) for n in ("paper-push", "step", "sine")]
    st = F.stack_profiles(ps)
    assert st.knot_f.shape == (3, F.N_KNOTS, 2)
    out = jax.jit(jax.vmap(F.evaluate, in_axes=(0, None)))(st, 2.0)
    for i, p in enumerate(ps):
        np.testing.assert_allclose(out[i], ev(p, 2.0), rtol=1e-6)
