"""Human force profiles from the configuration: the named, deterministic profiles
(:data:`PROFILES`, their parameter fields :data:`PROFILE_FIELDS`), the random family, the
per-instance perturbation, and recorded force files (CSV, or a ROS 2 bag / MCAP of
``geometry_msgs/msg/WrenchStamped``), each made into a :class:`vacjax.sim.forces.ForceProfile`
that the loop evaluates.

Three ways to get a profile:

* :func:`make_profile` — named, deterministic profiles (host-side numpy → jnp); see
  :data:`PROFILES` for the list.
* :func:`random_profile` — the random family, drawn from a PRNG key in pure JAX
  (``jax.vmap(lambda k: random_profile(k, n, duration=8.0))(keys)``).
* :func:`perturb_profile` — per-instance jitter of any profile (amplitude scale, time warp).

The seed's push (paper Fig. 5a) is negative (towards −x), so the defaults here use negative
forces.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import pathlib
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from vacjax.errors import ConfigError
from vacjax.setup import schema
from vacjax.setup.schema import Field
from vacjax.sim.forces import N_KNOTS, ForceProfile
from vacjax.sim.forces import pack as _pack

__all__ = [
    "FILE_COLUMNS",
    "PROFILES",
    "PROFILE_DEFAULTS",
    "PROFILE_DURATIONS",
    "PROFILE_FIELDS",
    "check_params",
    "file_profile",
    "make_profile",
    "perturb_profile",
    "random_profile",
    "read_force_file",
]

def _paper_push(n_axes, axis, *, nominal, peak, times):
    """The seed's push, paper Fig. 5a, on one axis.

    Default timing (``times``, 8 knots, seconds):

    ========  ==========================================
    0.0–0.5   ramp 0 → ``nominal`` (−5 N, the nominal force f_n)
    0.5–2.5   hold ``nominal``
    2.5–3.0   ramp to ``peak`` (−7 N, a harder push)
    3.0–4.0   hold ``peak``
    4.0–4.5   ramp back to ``nominal``
    4.5–6.0   hold ``nominal`` (velocity must stay at ẋ_max here)
    6.0–6.5   release to 0
    > 6.5     zero (scenario runs to ~8 s, :data:`PROFILE_DURATIONS`)
    ========  ==========================================

    The paper does not give exact timing. These times are chosen to match Fig. 5a's caption
    ("higher velocity is maintained even if the interaction force restores the nominal level
    from −7 N between 4–5 s"); the body text says "between 5–6 s" instead, which the ``times``
    parameter can reproduce (e.g. ``times=[0, .5, 3, 3.5, 5, 5.5, 7, 7.5]``).
    """
    v = [0.0, nominal, nominal, peak, peak, nominal, nominal, 0.0]
    return _pack(times, v, n_axes, axis)


def _paper_push_3d(n_axes, axis, *, nominal, peak, times, weights):
    """The seed's push on three consecutive task axes ``axis, axis+1, axis+2`` at once (the
    spatial arm): axis ``axis + j`` carries ``weights[j]`` × the ``paper-push`` values
    (same timing, so the push keeps its direction and changes its magnitude). Default weights
    (1, 0.6, 0.4): −5/−7 N on x, −3/−4.2 N on y, −2/−2.8 N on z. Weights past the model's last
    axis are dropped (like every named profile, it builds on any model and axis)."""
    base = _paper_push(n_axes, axis, nominal=nominal, peak=peak, times=times)
    knot_f = jnp.zeros_like(base.knot_f)
    for j, w in enumerate(weights[: n_axes - axis]):
        knot_f = knot_f.at[:, axis + j].set(w * base.knot_f[:, axis])
    return base._replace(knot_f=knot_f)


def _step(n_axes, axis, *, value, t0, rise):
    """0 until ``t0``, linear rise to ``value`` over ``rise`` s (0 → ideal step), hold."""
    return _pack([t0, t0 + rise], [0.0, value], n_axes, axis)


def _ramp(n_axes, axis, *, slope, t0, t1):
    """0 until ``t0``, slope ``slope`` (N/s) until ``t1``, then hold ``slope·(t1−t0)``."""
    return _pack([t0, t1], [0.0, slope * (t1 - t0)], n_axes, axis)


def _sine(n_axes, axis, *, amplitude, freq, offset, phase):
    """``offset + amplitude·sin(2π freq t + phase)`` for all t (no knots used but the offset)."""
    return _pack([0.0], [offset], n_axes, axis, sin_amp=amplitude, sin_freq=freq, sin_phase=phase)


def _zero(n_axes, axis):
    """No human force."""
    return _pack([0.0], [0.0], n_axes, axis)


def _pulse(n_axes, axis, *, value, t0, t1, rise):
    """0, rise to ``value`` over [t0, t0+rise], hold, fall to 0 over [t1, t1+rise], 0 after."""
    return _pack([t0, t0 + rise, t1, t1 + rise], [0.0, value, value, 0.0], n_axes, axis)


def _following_grip(n_axes, axis, *, times, levels, sign, wobble_amp, wobble_freq):
    """Human-following grip (paper Sec. 4, Fig. 18: "the human randomly changed the grabbing
    force"): a smooth, slowly varying grip of 2–6 N magnitude.

    Default: grip rises from 0 to 3 N over 0–0.5 s, then passes through a few bumps —
    knots at 1.5, 2.5, …, 9.5 s with magnitudes 5.5, 2.5, 4, 5.5, 3, 4.5, 2.5, 5, 3.5 N
    (linear in between, slopes ≤ 3 N/s) — and holds 3.5 N after 9.5 s (the human keeps
    holding the handle). A ``wobble_amp`` = 0.5 N sinusoid at ``wobble_freq`` = 0.7 Hz is
    added (zero at t = 0). ``sign`` = −1 applies it along −axis, like the seed's push.
    """
    return _pack(
        times,
        [sign * v + 0.0 for v in levels],
        n_axes,
        axis,
        sin_amp=sign * wobble_amp,
        sin_freq=wobble_freq,
    )


def _piecewise(n_axes, axis, *, times, values):
    """User knots: piecewise-linear through (``times``, ``values``), constant beyond the ends."""
    return _pack(times, values, n_axes, axis)


# --- parameter validation ---------------------------------------------------------------------


def _param(doc: str, units: str = "N", **bounds) -> Field:
    """A scalar profile parameter (default filled in from the profile's defaults)."""
    return Field("float", None, doc, units=units, **bounds)


def _knots(doc: str, units: str = "N", length=None, min_len=1, max_len=N_KNOTS,
         monotone=False) -> Field:
    """A knot-sequence profile parameter."""
    return Field("floats", None, doc, units=units, length=length, min_len=min_len,
                 max_len=None if length is not None else max_len, monotone=monotone)


class _Spec(NamedTuple):
    builder: Callable[..., ForceProfile]
    description: str
    defaults: dict[str, Any]
    checks: dict[str, Field]
    duration: float
    cross: Callable[[dict], str | None] | None = None  # cross-parameter check → error text


_PAPER_TIMES = (0.0, 0.5, 2.5, 3.0, 4.0, 4.5, 6.0, 6.5)
_GRIP_TIMES = (0.0, 0.5, 1.5, 2.5, 3.5, 4.5, 5.5, 6.5, 7.5, 8.5, 9.5)
_GRIP_LEVELS = (0.0, 3.0, 5.5, 2.5, 4.0, 5.5, 3.0, 4.5, 2.5, 5.0, 3.5)

_SPECS: dict[str, _Spec] = {
    "paper-push": _Spec(
        _paper_push,
        "seed Fig. 5a push: 0→-5 N (0-0.5 s), -7 N (3-4 s), back to -5 N (4.5-6 s), release by 6.5 s",
        dict(nominal=-5.0, peak=-7.0, times=_PAPER_TIMES),
        dict(nominal=_param("force held while moving"), peak=_param("force of the harder push"),
             times=_knots("knot times of the push", "s", length=8, monotone=True)),
        8.0,
    ),
    "paper-push-3d": _Spec(
        _paper_push_3d,
        "paper-push on three axes (x, y, z) at once, scaled per axis by `weights` (1, 0.6, 0.4)",
        dict(nominal=-5.0, peak=-7.0, times=_PAPER_TIMES, weights=(1.0, 0.6, 0.4)),
        dict(nominal=_param("force held while moving"), peak=_param("force of the harder push"),
             times=_knots("knot times of the push", "s", length=8, monotone=True),
             weights=_knots("scale of each axis", "1", min_len=1, max_len=6)),
        8.0,
    ),
    "step": _Spec(
        _step,
        "0 until t0, rise to value over `rise` s, hold",
        dict(value=-5.0, t0=0.5, rise=1e-3),
        dict(value=_param("step height"), t0=_param("step time", "s"),
             rise=_param("rise time", "s", min=0.0)),
        3.0,
    ),
    "ramp": _Spec(
        _ramp,
        "0 until t0, slope N/s until t1, then hold",
        dict(slope=-5.0, t0=0.5, t1=1.5),
        dict(slope=_param("slope", "N/s"), t0=_param("start", "s"), t1=_param("end", "s")),
        3.0,
        lambda p: None if p["t1"] >= p["t0"] else f"t1={p['t1']!r} < t0={p['t0']!r}; expected t1 >= t0",
    ),
    "sine": _Spec(
        _sine,
        "offset + amplitude*sin(2*pi*freq*t + phase)",
        dict(amplitude=3.0, freq=0.5, offset=0.0, phase=0.0),
        dict(amplitude=_param("amplitude"), freq=_param("frequency", "Hz", min=0.0),
             offset=_param("offset"), phase=_param("phase", "rad")),
        6.0,
    ),
    "zero": _Spec(_zero, "no human force", {}, {}, 5.0),
    "pulse": _Spec(
        _pulse,
        "0, value on [t0, t1] (edges `rise` s long), 0 after",
        dict(value=-5.0, t0=0.5, t1=1.5, rise=1e-3),
        dict(value=_param("pulse height"), t0=_param("start", "s"), t1=_param("end", "s"),
             rise=_param("edge time", "s", min=0.0)),
        3.0,
        lambda p: None
        if p["t1"] >= p["t0"] + p["rise"]
        else f"t1={p['t1']!r} < t0+rise={p['t0'] + p['rise']!r}; expected t1 >= t0 + rise",
    ),
    "following-grip": _Spec(
        _following_grip,
        "human-following grip: smooth bumps of 2-6 N (sign -1), 0.5 N 0.7 Hz wobble, ~10 s",
        dict(times=_GRIP_TIMES, levels=_GRIP_LEVELS, sign=-1.0, wobble_amp=0.5, wobble_freq=0.7),
        dict(
            times=_knots("knot times", "s", monotone=True),
            levels=_knots("grip levels at the knots (magnitudes)"),
            sign=_param("direction of the force (±1)", "1"),
            wobble_amp=_param("tremor amplitude"),
            wobble_freq=_param("tremor frequency", "Hz", min=0.0),
        ),
        10.0,
        lambda p: None
        if len(p["times"]) == len(p["levels"])
        else f"times has {len(p['times'])} entries, levels {len(p['levels'])}; expected equal lengths",
    ),
    "piecewise": _Spec(
        _piecewise,
        f"user knots: piecewise-linear through times/values (<= {N_KNOTS} knots)",
        dict(times=(0.0, 1.0), values=(0.0, -5.0)),
        dict(times=_knots("knot times", "s", monotone=True), values=_knots("force at the knots")),
        5.0,
        lambda p: None
        if len(p["times"]) == len(p["values"])
        else f"times has {len(p['times'])} entries, values {len(p['values'])}; expected equal lengths",
    ),
}

PROFILES: dict[str, str] = {name: s.description for name, s in _SPECS.items()}
"""Named profile → one-line description."""

PROFILE_FIELDS: dict[str, dict[str, Field]] = {
    name: {k: dataclasses.replace(f, default=s.defaults[k]) for k, f in s.checks.items()}
    for name, s in _SPECS.items()
}
"""Named profile → its parameters as schema fields (``force.params`` keys: default, units)."""

PROFILE_DEFAULTS: dict[str, dict[str, Any]] = {name: dict(s.defaults) for name, s in _SPECS.items()}
"""Named profile → default parameters (copies; editing them changes nothing)."""

PROFILE_DURATIONS: dict[str, float] = {name: s.duration for name, s in _SPECS.items()}
"""Named profile → suggested scenario length in seconds (with default parameters)."""

# Attach the builders' timing docs to the public function for help().
_docs = "\n".join(
    f"``{name}``\n    {(_SPECS[name].builder.__doc__ or '').strip()}\n" for name in _SPECS
)


def check_params(name: str, params: Mapping[str, Any], where: str | None = None) -> dict:
    """The parameters of profile ``name`` checked against its fields, defaults filled in.
    Raises ``ValueError`` naming the parameter, the value and what was expected; with
    ``where`` (e.g. ``"force.params"``) a :class:`ConfigError` worded like the config's."""
    spec = _SPECS[name]
    fields = PROFILE_FIELDS[name]
    expected = ", ".join(spec.defaults) or "(none)"
    p = dict(spec.defaults)
    for k, v in params.items():
        if k not in fields:
            if where is not None:
                raise schema.unknown_key(f"{where}.{k}", v, fields,
                                         what=f"parameter of profile {name!r}", docs=fields, key=k)
            hint = schema.suggest(k, fields, fields)
            raise ValueError(f"make_profile({name!r}): unknown parameter {k!r} (value {v!r}); "
                             f"expected one of: {expected}{hint}")
        try:
            p[k] = schema.check(k, v, fields[k])
        except ConfigError:
            if where is not None:
                raise ConfigError(f"{where}.{k} = {v!r}: expected {fields[k].expectation()}",
                                  key=f"{where}.{k}", value=v,
                                  expected=fields[k].expectation()) from None
            raise ValueError(f"make_profile({name!r}): parameter {k!r}={v!r}; expected "
                             f"{fields[k].expectation()}") from None
    if spec.cross is not None:
        msg = spec.cross(p)
        if msg:
            if where is not None:
                raise ConfigError(f"{where} = {dict(params)!r}: {msg}", key=where, value=params)
            raise ValueError(f"make_profile({name!r}): {msg}")
    return p


def make_profile(name: str, n_axes: int, axis: int = 0, **params) -> ForceProfile:
    """Named force profile on task axis ``axis`` of ``n_axes`` (other axes zero).

    ``params`` override the profile's defaults (:data:`PROFILE_DEFAULTS`). Raises
    ``ValueError`` for an unknown name (listing the known ones), an unknown parameter, or a
    parameter value of the wrong kind (naming the parameter, the value and what was expected).
    """
    if name not in _SPECS:
        raise ValueError(
            f"unknown force profile {name!r}; known profiles: {', '.join(sorted(_SPECS))}"
        )
    spec = _SPECS[name]
    if isinstance(n_axes, bool) or not isinstance(n_axes, (int, np.integer)) or n_axes < 1:
        raise ValueError(f"make_profile({name!r}): n_axes={n_axes!r}; expected an integer >= 1")
    if isinstance(axis, bool) or not isinstance(axis, (int, np.integer)) or not 0 <= axis < n_axes:
        raise ValueError(
            f"make_profile({name!r}): axis={axis!r}; expected an integer in [0, {n_axes - 1}]"
        )
    p = check_params(name, params)
    return spec.builder(int(n_axes), int(axis), **p)


if make_profile.__doc__:  # None under python -OO
    make_profile.__doc__ += "\n    Named profiles:\n\n" + "\n".join(
        "    " + line for line in _docs.splitlines()
    )


# ----------------------------------------------------------------------------------------------
# Random family (pure JAX)
# ----------------------------------------------------------------------------------------------


def _concrete(x):
    try:
        return float(x)
    except (TypeError, jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return None


def random_profile(
    key: jax.Array,
    n_axes: int,
    *,
    duration,
    axes: Sequence[int] = (0,),
    amplitude=(2.0, 8.0),
    max_slope=40.0,
    n_knots: int = N_KNOTS,
    bandwidth_hz=3.0,
    sign: float | None = -1.0,
) -> ForceProfile:
    """Random human push: piecewise-linear knots drawn from ``key`` (pure JAX, vmappable).

    * ``n_knots`` knots (static, 3..N_KNOTS; padded to N_KNOTS) at sorted random times on
      ``[0, duration]``, the first at t=0 and the last at t=duration, both with force 0.
      Consecutive knots are at least ``1/(2·bandwidth_hz)`` s apart (the time a human needs to
      reverse a push at ``bandwidth_hz``); the slack is spread with a flat Dirichlet draw.
    * Interior knot magnitudes are drawn uniformly in ``amplitude = (lo, hi)``, independently
      per axis in ``axes`` (other axes zero), times ``sign`` (±1), or a random ±1 per axis
      when ``sign is None``. Knots are then limited, in order, so that every segment's slope is
      at most ``max_slope`` N/s and ``|f(t)| <= max_slope·min(t, duration−t)``; hence the force
      leaves and returns to 0 within the slope limit, ``|f| <= hi`` everywhere, and knots near
      the ends may be below ``lo``.
    * No sinusoid (``sin_amp = 0``).

    ``duration``, ``amplitude``, ``max_slope``, ``bandwidth_hz`` may be traced; ``n_axes``,
    ``axes``, ``n_knots`` are static. Raises ``ValueError`` if (when concrete)
    ``(n_knots−1)/(2·bandwidth_hz) > duration``. Batch: ``jax.vmap(lambda k:
    random_profile(k, n, duration=T))(jax.random.split(key, B))``.
    """
    axes = tuple(int(a) for a in axes)
    if not axes or any(not 0 <= a < n_axes for a in axes) or len(set(axes)) != len(axes):
        raise ValueError(
            f"random_profile: axes={axes!r}; expected distinct integers in [0, {n_axes - 1}]"
        )
    if not 3 <= int(n_knots) <= N_KNOTS:
        raise ValueError(f"random_profile: n_knots={n_knots!r}; expected an integer in [3, {N_KNOTS}]")
    n_knots = int(n_knots)
    c_dur, c_bw = _concrete(duration), _concrete(bandwidth_hz)
    if c_dur is not None and c_bw is not None:
        if c_bw <= 0:
            raise ValueError(f"random_profile: bandwidth_hz={bandwidth_hz!r}; expected > 0")
        if (n_knots - 1) / (2 * c_bw) > c_dur:
            raise ValueError(
                f"random_profile: duration={duration!r} is too short for n_knots={n_knots} at "
                f"bandwidth_hz={bandwidth_hz!r}; expected duration >= (n_knots-1)/(2*bandwidth_hz)"
                f" = {(n_knots - 1) / (2 * c_bw):g} s (use fewer knots)"
            )
    dtype = jnp.result_type(float)
    duration = jnp.asarray(duration, dtype)
    lo, hi = (jnp.asarray(a, dtype) for a in amplitude)
    s = jnp.asarray(max_slope, dtype)
    min_gap = 1.0 / (2.0 * jnp.asarray(bandwidth_hz, dtype))

    na = len(axes)
    n_gaps = n_knots - 1
    # One draw for everything (each separate threefry call costs compile time).
    u = jax.random.uniform(key, (n_gaps + (n_knots - 2) * na + na,), dtype)
    u_gap, u_amp, u_sign = u[:n_gaps], u[n_gaps:-na], u[-na:]

    slack = jnp.maximum(duration - n_gaps * min_gap, 0.0)
    # Flat Dirichlet weights = normalised Exp(1) draws.
    e = -jnp.log1p(-u_gap)
    w = e / jnp.sum(e)
    gaps = min_gap + slack * w
    t = jnp.concatenate([jnp.zeros(1, dtype), jnp.cumsum(gaps)])
    t = t.at[-1].set(duration)  # exact end despite rounding
    t = jnp.minimum(t, duration)
    gaps = jnp.diff(t)

    mag = lo + (hi - lo) * u_amp.reshape(n_knots - 2, na)
    if sign is None:
        sgn = jnp.where(u_sign < 0.5, 1.0, -1.0).astype(dtype)
    else:
        sgn = jnp.full((na,), jnp.sign(jnp.asarray(sign, dtype)))
    # Envelope reachable from 0 at both ends within the slope limit.
    env = s * jnp.minimum(t[1:-1], duration - t[1:-1])
    target = sgn * jnp.minimum(mag, env[:, None])

    def limit(prev, xs):
        tgt, g = xs
        f = jnp.clip(tgt, prev - s * g, prev + s * g)
        return f, f

    _, interior = jax.lax.scan(limit, jnp.zeros(na, dtype), (target, gaps[:-1]))
    vals = jnp.concatenate([jnp.zeros((1, na), dtype), interior, jnp.zeros((1, na), dtype)])

    pad = N_KNOTS - n_knots
    t = jnp.concatenate([t, jnp.full((pad,), t[-1])])
    vals = jnp.concatenate([vals, jnp.zeros((pad, na), dtype)])
    knot_f = jnp.zeros((N_KNOTS, n_axes), dtype).at[:, jnp.asarray(axes)].set(vals)
    z = jnp.zeros((n_axes,), dtype)
    return ForceProfile(t, knot_f, z, z, z)


# ----------------------------------------------------------------------------------------------
# Per-instance jitter
# ----------------------------------------------------------------------------------------------

_WARP_POINTS = 16


def perturb_profile(
    key: jax.Array,
    profile: ForceProfile,
    *,
    time_jitter=0.1,
    amplitude_jitter=0.1,
) -> ForceProfile:
    """Jitter one profile (pure JAX; vmap over keys to make a batch of variants).

    * Amplitude: each axis is scaled by ``1 + ε``, ``ε ~ U(−amplitude_jitter,
      amplitude_jitter)`` (one ε per axis for its knots and its sinusoid, so plateaus stay
      plateaus).
    * Time: knot times go through a random monotone warp ``t ↦ t + δ(t)``: δ is
      piecewise-linear through 16 evenly spaced points, spacing
      ``h = max(4·time_jitter, span/13)`` starting at ``knot_t[0] − h`` (so they cover all
      knots), with values ``U(−time_jitter, time_jitter)``. Since ``h ≥ 4·time_jitter`` the
      warp's slope is ≥ 1/2: each knot moves by at most ``time_jitter``, order is kept,
      repeated knots (ideal steps, padding) stay together, and close knots (a fast rise)
      move almost together, so edges shift in time without changing shape. Knots at
      t >= 0 are kept at t >= 0.
      Sinusoid frequency and phase are not changed.
    """
    knot_t = jnp.asarray(profile.knot_t)
    dtype = knot_t.dtype
    n = profile.knot_f.shape[-1]
    u = jax.random.uniform(key, (n + _WARP_POINTS,), dtype, -1.0, 1.0)  # one draw
    aj = jnp.asarray(amplitude_jitter, dtype)
    scale = 1.0 + u[:n] * aj

    t_lo, t_hi = knot_t[0], knot_t[-1]
    span = t_hi - t_lo
    tj = jnp.abs(jnp.asarray(time_jitter, dtype))
    h = jnp.maximum(jnp.maximum(4.0 * tj, span / (_WARP_POINTS - 3)), 1e-6)
    grid = t_lo - h + h * jnp.arange(_WARP_POINTS, dtype=dtype)
    delta = u[n:] * tj
    new_t = knot_t + jnp.interp(knot_t, grid, delta)
    # Guard against rounding (and the degenerate span=0 case): keep non-decreasing.
    new_t = jax.lax.cummax(new_t)
    # Knots at t >= 0 stay at t >= 0 (a profile that starts at 0 N at t=0 still does).
    new_t = jnp.maximum(new_t, jnp.minimum(knot_t[0], 0.0))

    table = profile.table
    if table is not None:
        # The same warp on the recorded samples: the value at the warped time w(t) is the
        # recorded f(t), so the table is resampled at w⁻¹ of its own sample times.
        ts = profile.table_dt * jnp.arange(table.shape[0], dtype=dtype)
        warped = jax.lax.cummax(ts + jnp.interp(ts, grid, delta))
        src = jnp.interp(ts, warped, ts)
        table = jax.vmap(lambda col: jnp.interp(src, ts, col), in_axes=1, out_axes=1)(table)
        table = table * scale
    return ForceProfile(
        knot_t=new_t,
        knot_f=profile.knot_f * scale,
        sin_amp=profile.sin_amp * scale,
        sin_freq=profile.sin_freq,
        sin_phase=profile.sin_phase,
        table=table,
        table_dt=profile.table_dt,
    )


# ----------------------------------------------------------------------------------------------
# Recorded force data (host side)
# ----------------------------------------------------------------------------------------------

FILE_COLUMNS = {"fx": "x", "fy": "y", "fz": "z", "tx": "rx", "ty": "ry", "tz": "rz"}


def _file_error(path, problem):

    return ConfigError(f"force.file = {str(path)!r}: {problem}")


# A recorded force longer than this is not read (a 1 kHz recording of ~8 minutes; the table it
# is resampled into holds one row per step anyway).
FILE_MAX_ROWS = 500_000
FILE_MAX_BYTES = 64 * 2**20


@functools.lru_cache(maxsize=16)
def _read_csv(path: str, mtime_ns: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    del mtime_ns  # part of the cache key only: an edited file is read again
    size = pathlib.Path(path).stat().st_size
    if size > FILE_MAX_BYTES:
        raise _file_error(path, f"{size / 2**20:.3g} MB; expected a CSV of at most "
                                f"{FILE_MAX_BYTES // 2**20} MB ({FILE_MAX_ROWS} samples)")
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as e:
        raise _file_error(path, f"unreadable ({e.__class__.__name__}: {e})") from None
    rows = [r for r in rows if r and not r[0].lstrip().startswith("#")]
    if len(rows) < 3:
        raise _file_error(path, "expected a header row and at least two samples")
    if len(rows) - 1 > FILE_MAX_ROWS:
        raise _file_error(path, f"{len(rows) - 1} samples; expected at most {FILE_MAX_ROWS}")
    header = [h.strip().lower() for h in rows[0]]
    twice = sorted({h for h in header if header.count(h) > 1})
    if twice:
        raise _file_error(path, f"header {rows[0]!r}: column {twice[0]!r} appears twice; "
                                f"expected each column once")
    unknown = [h for h in header if h != "t" and h not in FILE_COLUMNS]
    if "t" not in header or unknown:
        raise _file_error(
            path, f"header {rows[0]!r}: expected a 't' column and any of {list(FILE_COLUMNS)}"
            + (f" (unknown: {unknown})" if unknown else "")
        )
    try:
        data = np.array([[float(v) for v in r] for r in rows[1:]], dtype=np.float64)
    except ValueError as e:
        raise _file_error(path, f"not a number ({e})") from None
    if data.shape[1] != len(header):
        raise _file_error(path, f"rows have {data.shape[1]} values, the header {len(header)}")
    return _check_samples(path, header, data)


WRENCH_TYPE = "geometry_msgs/msg/WrenchStamped"


@functools.lru_cache(maxsize=16)
def _read_mcap(path: str, mtime_ns: int, topic: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``geometry_msgs/msg/WrenchStamped`` samples of an MCAP file (a ROS 2 bag's storage), on
    ``topic`` or the only topic of that type; t from the header stamps, from the first."""
    del mtime_ns

    try:
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory
    except ImportError:
        raise _file_error(path, "reading ROS 2 bags / MCAP needs the optional extra: "
                          "pip install 'vacjax[ros]'") from None
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            channels = summary.channels.values() if summary else []
            schemas = summary.schemas if summary else {}
            wrench = sorted(c.topic for c in channels
                            if schemas.get(c.schema_id) and schemas[c.schema_id].name == WRENCH_TYPE)
            if topic and topic not in wrench or not topic and len(wrench) != 1:
                raise _file_error(path, f"force.topic = {topic!r}: expected one of the "
                                  f"{WRENCH_TYPE} topics {wrench}" if wrench
                                  else f"no {WRENCH_TYPE} topic in the bag")
            rows, ns = [], []
            for _, _, message, msg in reader.iter_decoded_messages(topics=[topic or wrench[0]]):
                st, w = msg.header.stamp, msg.wrench
                # integer nanoseconds: an epoch stamp as a float64 of seconds keeps only ~0.2 µs
                ns.append(st.sec * 1_000_000_000 + st.nanosec if (st.sec or st.nanosec)
                          else message.log_time)
                rows.append((0.0, w.force.x, w.force.y, w.force.z,
                             w.torque.x, w.torque.y, w.torque.z))
    except ConfigError:
        raise
    except Exception as e:  # a truncated or foreign file: the reader's own message
        raise _file_error(path, f"unreadable bag ({e.__class__.__name__}: {e})") from None
    data = np.array(rows, dtype=np.float64).reshape(-1, 7)
    if len(data) < 2:
        raise _file_error(path, "expected at least two wrench messages")
    data[:, 0] = 1e-9 * (np.array(ns, dtype=np.int64) - ns[0])
    return _check_samples(path, ["t", *FILE_COLUMNS], data)


def _check_samples(path, header, data):
    bad = np.argwhere(~np.isfinite(data))
    if bad.size:
        r, c = bad[0]
        raise _file_error(path, f"NaN or infinite value in column {header[c]!r} at data row {r + 1}")
    cols = dict(zip(header, data.T))
    t = cols.pop("t")
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise _file_error(path, f"time not increasing at data row {i + 1} (t = {t[i]!r} after {t[i - 1]!r})")
    return t, cols


def read_force_file(path: str, topic: str = "") -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Samples of a recorded force file: (t (T,) s, {column: (T,)} N or N·m). CSV with a header
    of ``t`` and any of ``fx, fy, fz, tx, ty, tz``; or a ROS 2 bag (its folder or ``.mcap``
    file) of ``geometry_msgs/msg/WrenchStamped`` on ``topic`` (optional extra ``vacjax[ros]``).
    Raises ConfigError naming the file."""
    p = pathlib.Path(path)
    if p.is_dir():  # a ROS 2 bag folder: its MCAP storage
        found = sorted(p.glob("*.mcap"))
        if not found:
            raise _file_error(path, "a bag folder without an .mcap file (sqlite3 bags: "
                              "convert with `ros2 bag convert` to MCAP)")
        p = found[0]
    if not p.is_file():
        raise _file_error(path, "file not found")
    if p.suffix.lower() == ".mcap":
        return _read_mcap(str(p.resolve()), p.stat().st_mtime_ns, topic)
    return _read_csv(str(p.resolve()), p.stat().st_mtime_ns)


def file_profile(path: str, axes: Sequence[str], dt: float, duration: float,
                 topic: str = "") -> ForceProfile:
    """A profile that replays recorded data on the task ``axes`` (names as in ModelSpec.axes):
    each column is resampled (linear interpolation, held beyond its ends) to the simulation's
    step, t = 0, Δt, …, duration, once here, so the step reads one row by index. Columns with no
    task axis (e.g. ``tz`` on a 2-axis planar arm) are ignored; task axes with no column are 0."""
    t, cols = read_force_file(path, topic)
    used = {FILE_COLUMNS[c]: v for c, v in cols.items() if FILE_COLUMNS[c] in axes}
    if not used:
        raise _file_error(
            path, f"no column for the model's task axes {list(axes)} (columns {list(cols)})"
        )
    if t[-1] > duration + 0.5 * dt or t[0] < -0.5 * dt:
        raise _file_error(
            path, f"samples from t = {t[0]!r} to {t[-1]!r} s, outside the run [0, sim.duration "
                  f"= {duration!r}] s; expected a recording within the run (trim it, or set "
                  f"sim.duration)")
    n_rows = int(round(duration / dt)) + 1
    ts = dt * np.arange(n_rows)
    table = np.zeros((n_rows, len(axes)))
    for i, a in enumerate(axes):
        if a in used:
            table[:, i] = np.interp(ts, t, used[a])
    n = len(axes)
    f = lambda x: jnp.asarray(x, dtype=float)
    return ForceProfile(
        knot_t=f(np.linspace(0.0, duration, N_KNOTS)), knot_f=f(np.zeros((N_KNOTS, n))),
        sin_amp=f(np.zeros(n)), sin_freq=f(np.zeros(n)), sin_phase=f(np.zeros(n)),
        table=f(table), table_dt=f(dt),
    )
