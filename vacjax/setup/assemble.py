"""Config → (Setup, Params, Instance): the one place host-side values become arrays.

Everything here runs before tracing, on validated :class:`vacjax.setup.config.Config` values.
Params and Instances are built in NumPy, in the dtypes a program takes, and moved to the device
in one transfer; with ``host=True`` they stay NumPy for a batch assembled on the host. A study
assembles thousands of them, and one eager ``jnp.asarray`` per leaf (a device operation of
~0.1 ms) made assembling the paper's instances take seconds.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vacjax.setup import profiles
from vacjax.sim import environment, forces, human
from vacjax.setup.config import Config
from vacjax.control import options
from vacjax.plant import models
from vacjax.setup.config import whole_steps
from vacjax.types import Fidelity, FidelityDraw, Instance, Params, Setup

SEED_MAX = 2**63 - 1


def seed_key(seed: int) -> jax.Array:
    """The root PRNG key of an integer seed in [0, 2**63), using every bit of it.

    ``jax.random.key`` takes a 32-bit seed unless x64 is on, so 2**32 + 3 would draw exactly
    as 3. Threefry's key is two 32-bit words and ``key(s)`` for s < 2**32 is ``[0, s]``; putting
    the seed's high word first keeps those keys (and every stored result) unchanged while
    making the map from seeds to keys one-to-one."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed <= SEED_MAX:
        raise ValueError(f"seed = {seed!r}: expected an integer in [0, 2**63)")
    seed = int(seed)
    if jax.config.jax_default_prng_impl != "threefry2x32":
        # another PRNG has another key layout: fold the high word in (distinct with
        # overwhelming probability, and unchanged for seeds below 2**32)
        key = jax.random.key(seed & 0xFFFFFFFF)
        return jax.random.fold_in(key, seed >> 32) if seed >> 32 else key
    words = np.array([seed >> 32, seed & 0xFFFFFFFF], np.uint32)
    return jax.random.wrap_key_data(jnp.asarray(words), impl="threefry2x32")


def _dtype():
    return np.float64 if jax.config.jax_enable_x64 else np.float32


def _host(value, dtype) -> np.ndarray:
    """``value`` as a host array of ``dtype`` (rounded as ``jnp.asarray`` rounds it); a value
    computed under a trace (a config assembled inside ``jax.eval_shape`` or a caller's ``jit``)
    stays traced."""
    if isinstance(value, jax.core.Tracer):
        return jnp.asarray(value, dtype)
    return np.asarray(value, dtype=dtype)


def setup_from_config(cfg: Config, *, record_every: int | None = None) -> Setup:
    noisy = any(v > 0 for v in cfg["plant.ft_noise_std"]) or any(
        v > 0 for v in cfg["plant.acc_noise_std"]
    )
    spec = cfg.spec
    return Setup(
        model=cfg["sim.model"],
        mode=cfg["sim.mode"],
        surface=cfg["controller.surface"],
        gain=cfg["controller.gain"],
        bound=cfg["controller.bound"],
        switching=cfg["controller.switching"],
        afc=cfg["controller.afc"],
        filter=cfg["controller.filter"],
        dt=cfg["sim.dt"],
        n_steps=cfg.n_steps,
        record_every=cfg["sim.record_every"] if record_every is None else record_every,
        transient_steps=int(round(cfg["metrics.transient"] / cfg["sim.dt"])),
        hf_cutoff=min(cfg["metrics.hf_cutoff"], 0.45 / cfg["sim.dt"]),
        vel_runaway=cfg["metrics.vel_runaway"],
        qdot_runaway=cfg["metrics.qdot_runaway"],
        noisy=noisy,
        kinematics=cfg["plant.kinematics"],
        law=cfg["controller.law"],
        inner=cfg["controller.inner"],
        admittance=cfg["admittance.law"],
        ft_filter=cfg["controller.ft_filter_coefficient"] < 1.0,
        st_adaptive=cfg["controller.st_adaptive"],
        # Only a user's arm carries its spec (a shipped model is found by name, so its Setup
        # and every compiled-program cache key stay what they were).
        **({"model_spec": spec} if spec.source else {}),
        human=cfg["force.profile"] == "human",
        wall=cfg["env.wall"],
        osc_cutoff=cfg["metrics.osc_cutoff"],
        osc_window=cfg["metrics.osc_window"],
        target_tol=cfg["metrics.target_tol"],
        bound_coupling=cfg["controller.bound_coupling"],
        antiwindup=cfg["controller.antiwindup"],
        fidelity=fidelity_from_config(cfg),
    )


def fidelity_from_config(cfg: Config, *, accel_delay_max: int = 0, actuator_delay_max: float = 0.0,
                         accel_lag: bool = False, actuator_lag: bool = False,
                         ft: bool = False, ft_delay_max: float = 0.0,
                         friction: bool = False) -> Fidelity:
    """The static sensor/actuator/friction choices of a config. The keyword arguments widen
    them for per-instance draws (delay lines sized by the largest delay drawn; a stage switched
    on where some instance needs it)."""
    dt = cfg["sim.dt"]
    delayed = cfg["sensor.accel"] == "delayed"
    acc_d = max(cfg["sensor.accel_delay"], accel_delay_max) if delayed else 1
    act_d = whole_steps("actuator.delay", max(cfg["actuator.delay"], actuator_delay_max), dt)
    ft = ft or cfg["sensor.ft_rate_hz"] > 0 or cfg["sensor.ft_delay"] > 0
    ft_buffer = 0
    if ft and cfg["force.profile"] == "human":
        # the human's wrench depends on the motion, so held samples are stored, not re-evaluated:
        # the line spans the oldest sample read (the latency plus one sampling period)
        rate = cfg["sensor.ft_rate_hz"]
        period = int(round(1.0 / (rate * dt))) if rate > 0 else 1
        ft_d = whole_steps("sensor.ft_delay", max(cfg["sensor.ft_delay"], ft_delay_max), dt)
        ft_buffer = ft_d + period + 1
    return Fidelity(
        accel=cfg["sensor.accel"],
        accel_buffer=acc_d if acc_d > 1 else 0,
        accel_lag=accel_lag or cfg["sensor.accel_bandwidth_hz"] > 0,
        ft=ft,
        ft_buffer=ft_buffer,
        actuator_buffer=act_d + 1 if act_d > 0 else 0,
        actuator_lag=actuator_lag or cfg["actuator.bandwidth_hz"] > 0,
        friction=friction or any(v > 0 for v in cfg["plant.friction_viscous"])
        or any(v > 0 for v in cfg["plant.friction_coulomb"]),
    )


def fidelity_draw_from_config(cfg: Config) -> FidelityDraw:
    """The nominal per-instance sensor/actuator/friction numbers of a config."""
    dt = cfg["sim.dt"]
    dtype = _dtype()
    nv = len(cfg["sim.q0"] or cfg.spec.q0)
    rate = cfg["sensor.ft_rate_hz"]
    period = int(round(1.0 / (rate * dt))) if rate > 0 else 1
    i32 = lambda v: _host(v, np.int32)
    per_joint = lambda key: _host(cfg[key] or (0.0,) * nv, dtype)
    return FidelityDraw(
        accel_delay=i32(cfg["sensor.accel_delay"]),
        accel_bandwidth=_host(cfg["sensor.accel_bandwidth_hz"], dtype),
        ft_period=i32(period),
        ft_delay=i32(whole_steps("sensor.ft_delay", cfg["sensor.ft_delay"], dt)),
        actuator_delay=i32(whole_steps("actuator.delay", cfg["actuator.delay"], dt)),
        actuator_bandwidth=_host(cfg["actuator.bandwidth_hz"], dtype),
        friction_viscous=per_joint("plant.friction_viscous"),
        friction_coulomb=per_joint("plant.friction_coulomb"),
        friction_velocity=_host(cfg["plant.friction_velocity"], dtype),
    )


def params_from_config(cfg: Config, *, host: bool = False) -> Params:
    """The law's numbers of a config: device arrays, or with ``host`` NumPy arrays (the same
    values) for a batch assembled on the host."""
    f = lambda key: _host(cfg[key], _dtype())
    limits = np.array(facts(cfg).torque_limits) * cfg["plant.torque_limit_scale"]
    params = Params(
        M=f("admittance.M"),
        f_n=f("admittance.f_n"),
        xdot_max=f("admittance.xdot_max"),
        xdot_min=f("admittance.xdot_min"),
        K_c=f("admittance.K_c"),
        gamma=f("admittance.gamma"),
        mu=f("admittance.mu"),
        eps=f("admittance.eps"),
        K=f("controller.K"),
        phi=f("controller.phi"),
        lam=f("controller.lam"),
        Lambda=f("controller.Lambda"),
        Q=f("controller.Q"),
        filter_fc=f("controller.filter_fc"),
        psmf_R=f("controller.psmf_R"),
        delta_H=f("controller.delta_H"),
        delta_S=f("controller.delta_S"),
        delta_G=f("controller.delta_G"),
        delta=f("controller.delta"),
        eta=f("controller.eta"),
        delta_scale=f("controller.delta_scale"),
        bound_f_max=f("controller.bound_f_max"),
        posture_kp=f("controller.posture_kp"),
        posture_kd=f("controller.posture_kd"),
        dls_threshold=f("plant.dls_threshold"),
        dls_damping=f("plant.dls_damping"),
        torque_limit=_host(limits, _dtype()),
        kv=f("controller.kv"),
        kp=f("controller.kp"),
        D_fixed=f("admittance.D_fixed"),
        K_fixed=f("admittance.K_fixed"),
        ft_alpha=f("controller.ft_filter_coefficient"),
        st_L=f("controller.st_L"),
        st_k1=f("controller.st_k1"),
        st_k2=f("controller.st_k2"),
        delta_H_rows=_delta_H_rows(cfg),
        friction_bound=_friction_bound(cfg),
        antiwindup_time=(f("controller.antiwindup_time")
                         if cfg["controller.antiwindup"] == "back-calculation" else None),
        law_options=options.codes({n: cfg[k] for n, k in options.CONFIG_KEYS.items()}, _dtype()),
    )
    return params if host else jax.device_put(params)


def facts(cfg: Config) -> models.ModelFacts:
    """The model facts a config implies (resolved once, when the config was)."""
    return cfg.facts if cfg.facts is not None else models.facts(cfg.spec)


def _delta_H_rows(cfg: Config):
    """δ_H,ij of the rows bound (n, n): the configured matrix, or δ_H on the diagonal."""
    if cfg["controller.bound_coupling"] != "rows":
        return None
    n = cfg.spec.n
    rows = cfg["controller.delta_H_rows"]
    m = np.reshape(rows, (n, n)) if rows else np.diag(cfg["controller.delta_H"])
    return _host(m, _dtype())


def _friction_bound(cfg: Config):
    """The joint friction bound the controller is told (nv,) N·m; None when unknown (empty or
    all zero: the gain and its program stay those without it)."""
    bound = cfg["controller.friction_bound"]
    if not any(v > 0 for v in bound):
        return None
    return _host(bound, _dtype())


def link_masses(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """(true, believed) link masses in kg, with ``plant.mass_error_scale`` applied:
    m̂ = m · (m̂₀/m₀)^s, so s = 0 is the exact model and s = 1 the configured error."""
    nominal = np.array(facts(cfg).nominal_masses, dtype=float)
    true = np.array(cfg["plant.true_masses"] or nominal, dtype=float)
    believed = np.array(cfg["plant.model_masses"] or true, dtype=float)
    s = cfg["plant.mass_error_scale"]
    believed = true * (believed / true) ** s
    return true, believed


def profile_from_config(cfg: Config, key: jax.Array | None = None) -> forces.ForceProfile:
    n = facts(cfg).n
    name = cfg["force.profile"]
    if name == "file":
        return profiles.file_profile(
            cfg["force.file"], facts(cfg).spec.axes, cfg["sim.dt"], cfg["sim.duration"],
            cfg["force.topic"],
        )
    if name == "human":  # the human's force is computed in the loop (sim/human.py); no curve
        return profiles.make_profile("zero", n)
    if name == "random":
        key = seed_key(cfg.seed) if key is None else key
        params = dict(cfg["force.params"])
        params.setdefault("axes", cfg["force.axes"] or (cfg["force.axis"],))
        return profiles.random_profile(key, n, duration=cfg["sim.duration"], **params)
    return profiles.make_profile(name, n, axis=cfg["force.axis"], **cfg["force.params"])


def instance_from_config(cfg: Config, key: jax.Array | None = None, *,
                         host: bool = False) -> Instance:
    """The nominal instance of a config (``key`` defaults to the seed's key,
    :func:`seed_key`): device arrays, or with ``host`` NumPy arrays (the same values) for a
    batch assembled on the host."""
    dt = _dtype()
    spec = facts(cfg).spec
    nominal = np.array(facts(cfg).nominal_masses, dtype=float)
    true, believed = link_masses(cfg)
    key = seed_key(cfg.seed) if key is None else key
    q0 = cfg["sim.q0"] or spec.q0
    inst = Instance(
        true_scale=_host(true / nominal, dt),
        model_scale=_host(believed / nominal, dt),
        profile=jax.tree.map(lambda a: _host(a, dt), profile_from_config(cfg, key)),
        force_scale=_host(cfg["force.scale"], dt),
        ft_noise_std=_host(cfg["plant.ft_noise_std"], dt),
        ft_bias=_host(cfg["plant.ft_bias"], dt),
        acc_noise_std=_host(cfg["plant.acc_noise_std"], dt),
        q0=_host(q0, dt),
        ref_amplitude=_host(cfg["reference.amplitude"], dt),
        ref_freq=_host(cfg["reference.freq"], dt),
        ref_phase=_host(cfg["reference.phase"], dt),
        key=jax.random.key_data(key),
        human=human_from_config(cfg),
        wall=wall_from_config(cfg),
        fidelity=fidelity_draw_from_config(cfg),
    )
    return jax.tree.map(lambda a: _host(a, a.dtype), inst) if host else jax.device_put(inst)


def human_from_config(cfg: Config) -> human.HumanArm:
    """The configured human (``[human]`` keys), per-axis entries (n,)."""
    f = lambda key: _host(cfg[key], _dtype())  # noqa: E731
    return human.HumanArm(
        target=f("human.target"), start=f("human.start"), duration=f("human.duration"),
        K=f("human.K"), K_final=f("human.K_final"), stiffen_start=f("human.stiffen_start"),
        stiffen_time=f("human.stiffen_time"), D=f("human.D"), M=f("human.M"),
    )


def wall_from_config(cfg: Config) -> environment.Wall:
    """The configured surface (``[env]`` keys); the normal is normalised and zero on the
    rotational rows (a placeholder normal when ``env.wall`` is off)."""
    spec = cfg.spec
    normal = np.zeros(spec.n)
    rows = np.flatnonzero(np.asarray(spec.translational))
    given = np.asarray(cfg["env.normal"], float)
    if given.size == rows.size and np.linalg.norm(given) > 0:
        normal[rows] = given / np.linalg.norm(given)
    else:
        normal[rows[0]] = 1.0
    d = _dtype()
    return environment.Wall(normal=_host(normal, d), offset=_host(cfg["env.offset"], d),
                            K=_host(cfg["env.K"], d), D=_host(cfg["env.D"], d))


def from_config(cfg: Config, *, record_every: int | None = None):
    """(Setup, Params, Instance) of a config."""
    return (
        setup_from_config(cfg, record_every=record_every),
        params_from_config(cfg),
        instance_from_config(cfg),
    )


def concat_rows(trees) -> Any:
    """Pytrees of batched rows (Params, Instances) joined along their leading axis, on the host
    as NumPy: a call's inputs are assembled without thousands of small device operations."""
    return jax.tree.map(lambda *a: np.concatenate([np.asarray(x) for x in a], axis=0), *trees)


def repeat_rows(tree, n: int) -> Any:
    """A pytree of one row (Params, Instance) repeated as ``n`` rows, on the host."""
    return jax.tree.map(lambda a: np.repeat(np.asarray(a)[None], n, axis=0), tree)
