"""Per-instance randomisation (SPEC §6): Monte-Carlo draws of :class:`vacjax.types.Instance`.

A distribution spec is the ``[random]`` table of a sweep or tuning spec; its keys are
:data:`FIELDS` (listed with defaults and units by ``vacjax config --list`` and in
``docs/config.md``).

The human keys draw one value per instance for all translational rows (the human's arm is one
arm; its rotational rows keep the config's values). Typical ranges: :mod:`vacjax.sim.human`.
The sensor, actuator and friction keys draw per instance within the static limits that
:func:`fidelity_setup` sizes (delay lines for the largest delay drawn).

The delay lines are sized by the largest delay a distribution can draw and a stage is compiled
in where any draw needs it (:func:`fidelity_setup`), so every draw runs in one program.

Every draw is a pure function of a PRNG key; :func:`instance_key` derives the key of instance
``i`` of grid cell ``g`` from ``(seed, g, i)`` alone, so any cell — or any single instance — can
be re-run by itself and gives the same bits.
"""

from __future__ import annotations

from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vacjax.setup import profiles
from vacjax.sim import programs
from vacjax.setup.assemble import (  # noqa: F401  (SEED_MAX, seed_key re-exported)
    SEED_MAX, facts, fidelity_from_config, instance_from_config, link_masses,
    profile_from_config, seed_key,
)
from vacjax.setup import schema
from vacjax.setup.config import Config, ConfigError, whole_steps
from vacjax.setup.schema import Field
from vacjax.types import Fidelity, Instance

FIDELITY_KEYS = ("accel_delay", "accel_bandwidth_hz", "ft_delay", "actuator_delay",
                 "actuator_bandwidth_hz", "friction_scale")
HUMAN_RANGES = {  # key: (field of HumanArm / Wall, log-uniform, needs lo > 0)
    "human_K": ("K", True, True), "human_K_final": ("K_final", True, True),
    "human_D": ("D", False, False), "human_M": ("M", False, False),
    "human_duration": ("duration", False, True), "env_K": ("K", True, True),
    "env_D": ("D", False, False),
}
FIDELITY_KEYS = ("accel_delay", "accel_bandwidth_hz", "ft_delay", "actuator_delay",
                 "actuator_bandwidth_hz", "friction_scale")
FORCE_KINDS = ("nominal", "perturb", "random")

# The ``[random]`` table. ``optional`` fields are off (None) unless given.
FIELDS: dict[str, Field] = {
    "true_mass_jitter": Field("float", 0.0, "relative U(−a, a) jitter of the true link masses",
                              units="1", min=0.0, lt=1.0),
    "model_error": Field("float", None, "believed/true mass ratio per link, log-uniform in "
                         "[1/a, a]; replaces the config's believed masses", units="1", min=1.0,
                         optional=True),
    "model_error_links": Field("ints", None, "link indices the model error applies to "
                               "(default: all)", min=0, optional=True),
    "force": Field("str", "nominal", "force profile of each instance: the config's, jittered, "
                   "or the random family", choices=FORCE_KINDS),
    "force_time_jitter": Field("float", 0.1, "time-warp of the profile (perturb)", units="s",
                               min=0.0),
    "force_amplitude_jitter": Field("float", 0.1, "relative amplitude jitter (perturb)",
                                    units="1", min=0.0),
    "force_amplitude": Field("range", (2.0, 8.0), "amplitude range (random)", units="N",
                             min=0.0),
    "force_max_slope": Field("float", 40.0, "slope limit (random)", units="N/s", gt=0.0),
    "force_bandwidth_hz": Field("float", 3.0, "bandwidth of the knots (random)", units="Hz",
                                gt=0.0),
    "ft_noise_std": Field("range", None, "uniform F/T noise std on the translational axes "
                          "(default: the config's)", units="N", min=0.0, optional=True),
    "acc_noise_std": Field("range", None, "uniform accelerometer noise std (default: the "
                           "config's)", units="m/s²", min=0.0, optional=True),
    "q0_jitter": Field("float", 0.0, "uniform ± jitter of every joint of the initial posture",
                       units="rad", min=0.0),
    # the arm-impedance human and the surface (sim/human.py, sim/environment.py)
    "human_K": Field("range", None, "log-uniform arm stiffness (translational; default: the "
                     "config's)", units="N/m", min=0.0, optional=True),
    "human_K_final": Field("range", None, "log-uniform co-contracted stiffness", units="N/m",
                           min=0.0, optional=True),
    "human_D": Field("range", None, "uniform arm damping", units="N·s/m", min=0.0,
                     optional=True),
    "human_M": Field("range", None, "uniform hand mass", units="kg", min=0.0, optional=True),
    "human_duration": Field("range", None, "uniform reach duration", units="s", min=0.0,
                            optional=True),
    "human_target_jitter": Field("float", 0.0, "relative U(−a, a) scaling of the reach",
                                 units="1", min=0.0),
    "env_K": Field("range", None, "log-uniform surface stiffness", units="N/m", min=0.0,
                   optional=True),
    "env_D": Field("range", None, "uniform surface damping", units="N·s/m", min=0.0,
                   optional=True),
    # sensor, actuator and friction models (sim/sensing.py, sim/actuator.py, plant/friction.py)
    "accel_delay": Field("range", None, "uniform accelerometer latency, whole steps ≥ 1",
                         units="steps", min=1.0, optional=True),
    "accel_bandwidth_hz": Field("range", None, "uniform accelerometer bandwidth", units="Hz",
                                min=0.0, optional=True),
    "ft_delay": Field("range", None, "uniform F/T latency (rounded to steps)", units="s",
                      min=0.0, optional=True),
    "actuator_delay": Field("range", None, "uniform torque latency (rounded to steps)",
                            units="s", min=0.0, optional=True),
    "actuator_bandwidth_hz": Field("range", None, "uniform torque-loop bandwidth", units="Hz",
                                   min=0.0, optional=True),
    "friction_scale": Field("range", None, "uniform factor on each joint's configured friction",
                            units="1", min=0.0, optional=True),
}
DIST_KEYS = {k: f.doc for k, f in FIELDS.items()}


def validate(dist: Mapping[str, Any], cfg: Config) -> dict[str, Any]:
    """Check a distribution spec against the config; returns it with defaults filled in."""
    out = schema.check_table("random", dist, FIELDS, what="distribution key")
    n_links = facts(cfg).n_links
    links = out["model_error_links"]
    if links is not None and any(i >= n_links for i in links):
        raise ConfigError(f"random.model_error_links = {list(links)!r}: expected a list of link "
                          f"indices < {n_links}")
    for key in HUMAN_RANGES:
        if out[key] is not None and HUMAN_RANGES[key][2] and not out[key][0] > 0:
            raise ConfigError(f"random.{key} = {dist[key]!r}: expected 0 < low <= high")
    human_keys = [k for k in ("human_target_jitter", *HUMAN_RANGES)
                  if k.startswith("human") and k in dist]
    if human_keys and cfg["force.profile"] != "human":
        raise ConfigError(
            f"random.{human_keys[0]} = {dist[human_keys[0]]!r}: expected force.profile = "
            f"'human' (got {cfg['force.profile']!r}); the human keys randomise the arm model")
    if cfg["force.profile"] == "human" and out["force"] != "nominal":
        raise ConfigError(
            f"random.force = {out['force']!r} with force.profile = 'human': expected 'nominal' "
            f"(randomise the human with the human_* keys)")
    for key in FIDELITY_KEYS:
        if out[key] is None:
            continue
        lo, hi = out[key]
        if key == "accel_delay" and (lo < 1 or not float(lo).is_integer()
                                     or not float(hi).is_integer()):
            raise ConfigError(f"random.{key} = {dist[key]!r}: expected whole steps >= 1")
        if key in ("ft_delay", "actuator_delay"):
            for v in (lo, hi):
                whole_steps(f"random.{key}", v, cfg["sim.dt"])
    return out


def _draw_human(translational, d: Mapping[str, Any], key: jax.Array, arm, wall, dtype):
    """The human and surface keys of a draw: (arm, wall)."""
    trans = jnp.asarray(translational)
    keys = jax.random.split(key, len(HUMAN_RANGES) + 1)

    def sample(k, name):
        lo, hi = d[name]
        if HUMAN_RANGES[name][1]:
            return jnp.exp(jax.random.uniform(k, (), dtype, np.log(lo), np.log(hi)))
        return jax.random.uniform(k, (), dtype, lo, hi)

    arm_new, wall_new = {}, {}
    for k, name in zip(keys, HUMAN_RANGES):
        if d[name] is None:
            continue
        field = HUMAN_RANGES[name][0]
        v = sample(k, name)
        if name.startswith("env"):
            wall_new[field] = v
        elif field == "duration":
            arm_new[field] = v
        else:
            arm_new[field] = jnp.where(trans, v, getattr(arm, field))
    if d["human_target_jitter"] > 0:
        a = d["human_target_jitter"]
        arm_new["target"] = arm.target * (1.0 + jax.random.uniform(keys[-1], (), dtype, -a, a))
    return arm._replace(**arm_new), wall._replace(**wall_new)


def fidelity_setup(cfg: Config, dist: Mapping[str, Any]) -> Fidelity:
    """The static sensor/actuator/friction choices that cover every draw of ``dist``."""
    d = validate(dist, cfg)
    hi = lambda k: 0.0 if d[k] is None else d[k][1]
    return fidelity_from_config(
        cfg, accel_delay_max=int(hi("accel_delay")), actuator_delay_max=hi("actuator_delay"),
        accel_lag=hi("accel_bandwidth_hz") > 0, actuator_lag=hi("actuator_bandwidth_hz") > 0,
        ft=hi("ft_delay") > 0, ft_delay_max=hi("ft_delay"),
    )


def _draw_fidelity(fd, d: Mapping[str, Any], key: jax.Array, dt: float):
    """This instance's sensor/actuator/friction numbers (from a key of its own, so the other
    draws of an instance do not depend on whether these are randomised)."""
    ks = jax.random.split(key, len(FIDELITY_KEYS))
    out = {}
    for k, name in zip(ks, FIDELITY_KEYS):
        if d[name] is None:
            continue
        lo, hi = d[name]
        if name == "accel_delay":
            out["accel_delay"] = jax.random.randint(k, (), int(lo), int(hi) + 1, jnp.int32)
        elif name in ("ft_delay", "actuator_delay"):
            steps = jax.random.randint(k, (), int(round(lo / dt)), int(round(hi / dt)) + 1,
                                       jnp.int32)
            out[name] = steps
        elif name == "friction_scale":
            nv = fd.friction_viscous.shape[0]
            f = jax.random.uniform(k, (nv,), fd.friction_viscous.dtype, lo, hi)
            out["friction_viscous"] = fd.friction_viscous * f
            out["friction_coulomb"] = fd.friction_coulomb * f
        else:
            field = {"accel_bandwidth_hz": "accel_bandwidth",
                     "actuator_bandwidth_hz": "actuator_bandwidth"}[name]
            out[field] = jax.random.uniform(k, (), fd.accel_bandwidth.dtype, lo, hi)
    return fd.replace(**out)


def instance_key(seed: int, cell: int, index: int) -> jax.Array:
    """PRNG key of instance ``index`` of grid cell ``cell``: a function of the triple alone."""
    return jax.random.fold_in(jax.random.fold_in(seed_key(seed), cell), index)


class Nominal(NamedTuple):
    """The config's nominal draw, resolved once on the host: the instance of the config (its
    seed's key), the compiled link masses and the configured true and believed masses (kg)."""

    instance: Instance
    nominal_masses: np.ndarray  # (n_links,) kg
    true_masses: np.ndarray  # (n_links,) kg
    believed_masses: np.ndarray  # (n_links,) kg


def nominal(cfg: Config) -> Nominal:
    """The nominal that :func:`draw` perturbs (build it once per batch)."""
    true, believed = link_masses(cfg)
    return Nominal(
        instance_from_config(cfg, host=True),
        np.array(facts(cfg).nominal_masses, dtype=float), true, believed,
    )


class DrawContext(NamedTuple):
    """What a draw reads of its config: hashable, so every config with the same context (cells
    that differ in gains, say) shares one compiled batch draw (:func:`draw_batch`)."""

    # force.params (with its axes) of a 'random' force.profile, sorted; None for any other
    # profile, whose table is an argument of the draw (configs that differ in it share one)
    random_profile: tuple | None
    duration: float  # s
    dt: float  # s
    axes: tuple  # force axes of the random family
    translational: tuple  # per task row


def _frozen(v):
    return tuple(_frozen(x) for x in v) if isinstance(v, (list, tuple)) else v


def context(cfg: Config) -> DrawContext:
    """The :class:`DrawContext` of a config."""
    axes = tuple(cfg["force.axes"] or (cfg["force.axis"],))
    random_profile = None
    if cfg["force.profile"] == "random":
        p = dict(cfg["force.params"])
        p.setdefault("axes", axes)
        random_profile = tuple(sorted((k, _frozen(v)) for k, v in p.items()))
    return DrawContext(random_profile, float(cfg["sim.duration"]),
                       float(cfg["sim.dt"]), axes, tuple(bool(t) for t in facts(cfg).translational))


def draw(
    cfg: Config, dist: Mapping[str, Any], key: jax.Array, base: Nominal | None = None
) -> Instance:
    """One randomised instance around the config's nominal (``base``, default
    :func:`nominal` ``(cfg)``). Pure in ``key`` (vmap it over keys for a batch: see
    :func:`draw_batch`)."""
    d = validate(dist, cfg) if "force_max_slope" not in dist else dict(dist)
    return _draw(context(cfg), d, key, nominal(cfg) if base is None else base,
                 cfg["plant.mass_error_scale"])


def _draw(ctx: DrawContext, d: Mapping[str, Any], key: jax.Array, base: Nominal,
          mass_error_scale) -> Instance:
    inst = base.instance
    dtype = inst.q0.dtype
    nominal_m = jnp.asarray(base.nominal_masses, dtype)
    true = jnp.asarray(base.true_masses, dtype)
    ratio = jnp.asarray(base.believed_masses, dtype) / true
    k_true, k_err, k_force, k_ft, k_acc, k_q0, k_noise = jax.random.split(key, 7)
    n_links = nominal_m.shape[0]
    if d["true_mass_jitter"] > 0:
        a = d["true_mass_jitter"]
        true = true * (1.0 + jax.random.uniform(k_true, (n_links,), dtype, -a, a))
    if d["model_error"] is not None:
        la = jnp.log(d["model_error"])
        r = jnp.exp(jax.random.uniform(k_err, (n_links,), dtype, -la, la))
        if d["model_error_links"] is not None:
            mask = np.zeros(n_links, bool)
            mask[list(d["model_error_links"])] = True
            r = jnp.where(mask, r, 1.0)
        ratio = r**mass_error_scale
    believed = true * ratio

    profile = inst.profile
    n_axes = inst.ft_noise_std.shape[0]
    if ctx.random_profile is not None:  # the config's own random profile is drawn per key
        profile = jax.tree.map(
            lambda a: jnp.asarray(a, dtype),
            profiles.random_profile(key, n_axes, duration=ctx.duration, **dict(ctx.random_profile)),
        )
    if d["force"] == "perturb":
        profile = profiles.perturb_profile(
            k_force, profile, time_jitter=d["force_time_jitter"],
            amplitude_jitter=d["force_amplitude_jitter"],
        )
    elif d["force"] == "random":
        profile = profiles.random_profile(
            k_force, n_axes, duration=ctx.duration, axes=ctx.axes,
            amplitude=d["force_amplitude"], max_slope=d["force_max_slope"],
            bandwidth_hz=d["force_bandwidth_hz"],
        )
    profile = jax.tree.map(lambda a: a.astype(dtype), profile)

    trans = jnp.asarray(ctx.translational)
    ft = inst.ft_noise_std
    if d["ft_noise_std"] is not None:
        lo, hi = d["ft_noise_std"]
        ft = jnp.where(trans, jax.random.uniform(k_ft, (), dtype, lo, hi), ft)
    acc = inst.acc_noise_std
    if d["acc_noise_std"] is not None:
        lo, hi = d["acc_noise_std"]
        acc = jnp.where(trans, jax.random.uniform(k_acc, (), dtype, lo, hi), acc)
    q0 = inst.q0
    if d["q0_jitter"] > 0:
        a = d["q0_jitter"]
        q0 = q0 + jax.random.uniform(k_q0, q0.shape, dtype, -a, a)
    arm, wall = inst.human, inst.wall
    if any(d[k] is not None for k in HUMAN_RANGES) or d["human_target_jitter"] > 0:
        arm, wall = _draw_human(ctx.translational, d, jax.random.fold_in(key, 12), arm, wall,
                                dtype)
    fidelity = inst.fidelity
    if any(d.get(k) is not None for k in FIDELITY_KEYS):
        fidelity = _draw_fidelity(fidelity, d, jax.random.fold_in(key, 0x5E45), ctx.dt)
    return inst.replace(
        human=arm,
        wall=wall,
        fidelity=fidelity,
        true_scale=true / nominal_m,
        model_scale=believed / nominal_m,
        profile=profile,
        ft_noise_std=ft,
        acc_noise_std=acc,
        q0=q0,
        key=jax.random.key_data(k_noise),
    )


def is_noisy(cfg: Config, dist: Mapping[str, Any]) -> bool:
    """Whether draws can carry sensor noise (selects the noise code at trace time)."""
    d = validate(dist, cfg)
    cfg_noise = any(v > 0 for v in cfg["plant.ft_noise_std"]) or any(
        v > 0 for v in cfg["plant.acc_noise_std"]
    )
    dist_noise = any(d[k] is not None and d[k][1] > 0 for k in ("ft_noise_std", "acc_noise_std"))
    return cfg_noise or dist_noise


# A draw is a few thousand scalar operations run once per batch: LLVM's O1 compiles it in half the
# time of the default level with the same bits on the CPU (tests/test_randomize.py checks it;
# O0 does not keep them).
DRAW_COMPILER_OPTIONS = {"xla_backend_optimization_level": 1}


def _draw_program(cfg: Config, dist: Mapping[str, Any], keys: jax.Array):
    """The compiled batch draw of ``cfg``'s :class:`DrawContext` and ``dist`` and its arguments,
    kept for the life of the process."""
    from vacjax import compile_progress

    d = validate(dist, cfg)
    ctx = context(cfg)
    key = ("draw", ctx, repr(sorted(d.items())))
    fn = programs.cached(key, lambda: jax.jit(jax.vmap(
        lambda base, s, k: _draw(ctx, d, k, base, s), in_axes=(None, None, 0))))
    # the exponent is traced: a sweep over it shares the program (and no pow → sqrt rewrite)
    args = (nominal(cfg), np.asarray(cfg["plant.mass_error_scale"], np.float32), keys)
    return compile_progress.compile_program(fn, *args, what="instance draws", quiet=True,
                                            key=key, compiler_options=DRAW_COMPILER_OPTIONS), args


def draw_batch(cfg: Config, dist: Mapping[str, Any], keys: jax.Array) -> Instance:
    """A batch of instances, one per key (``keys``: a typed key array of shape (B,)). One
    compiled draw per (:class:`DrawContext`, distribution): a sweep's cells reuse it."""
    fn, args = _draw_program(cfg, dist, keys)
    return fn(*args)


def prepare_draws(items, keys: jax.Array) -> None:
    """Compile the batch draws of ``items`` (``(cfg, dist)`` pairs) for ``keys``' shape, two at a
    time: each worker's XLA compile runs while the other traces. Later :func:`draw_batch` calls
    with keys of that shape reuse them."""
    import concurrent.futures

    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        for future in [pool.submit(_draw_program, cfg, dist, keys) for cfg, dist in items]:
            future.result()


def cell_keys(seed: int, cell: int, indices: np.ndarray) -> jax.Array:
    """Keys of the given instance indices of one grid cell."""
    fold = programs.cached(("cell_keys",), lambda: jax.jit(
        lambda base, idx: jax.vmap(lambda i: jax.random.fold_in(base, i))(idx)))
    return fold(jax.random.fold_in(seed_key(seed), cell), np.asarray(indices, np.uint32))
