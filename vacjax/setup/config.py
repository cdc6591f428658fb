"""Typed, frozen, validated configuration (STYLE §4).

A run is configured by layering: built-in defaults → a named scenario → TOML files (``--config``)
→ ``--set key=value`` overrides. All layers are flat ``{"section.key": value}`` mappings; they are
merged, then resolved and validated *once*, before anything is traced. Every bad value fails here
with a :class:`ConfigError` naming the key, the value and what was expected.

Per-axis keys (``admittance.M``, ``controller.K`` …) accept either a list with one entry per task
axis of the model (e.g. ``[x, y, rz]`` for ``gen3_planar3``) or a scalar, which sets the
*translational* axes only; the rotational axes then take ``<key>_rot`` (SPEC §2: every per-axis
gain is a vector, and the rotational row works in N·m and kg·m²).
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import tomllib
from typing import Any, Mapping

from vacjax import choices
from vacjax.plant import models as _models
from vacjax.plant.models import MODEL_SPECS, ModelSpec
from vacjax.setup.scenarios import SCENARIOS, scenario_overrides
from vacjax.setup import schema
from vacjax.setup.schema import ConfigError, Field, Train

SURFACES = choices.values(choices.Surface)
GAINS = choices.values(choices.Gain)
BOUNDS = choices.values(choices.Bound)
SWITCHINGS = choices.values(choices.Switching)
FILTERS = choices.values(choices.Filter)
MODES = choices.values(choices.Mode)
KINEMATICS = choices.values(choices.Kinematics)
LAWS = choices.values(choices.Law)
INNER_LOOPS = choices.values(choices.InnerLoop)
ADMITTANCE_LAWS = choices.values(choices.AdmittanceLaw)
ACCELEROMETERS = choices.values(choices.Accelerometer)
BOUND_COUPLINGS = choices.values(choices.BoundCoupling)
ANTIWINDUPS = choices.values(choices.AntiWindup)




# --------------------------------------------------------------------------------------------
# Schema: every key, its kind, default, constraint and units (fields of vacjax.setup.schema).
# Kinds: int, float, bool, str (with choices), axis (per-axis float vector), floats (free-length
# list), table.
# --------------------------------------------------------------------------------------------

Key = Field


SCHEMA: dict[str, Key] = {
    # Every bit of a seed is used (randomize.seed_key), so the whole range draws distinctly.
    "seed": Key("int", 0, "PRNG seed for noise and randomisation, an integer in [0, 2**63)",
                min=0, max=2**63 - 1),
    # --- sim
    "sim.model": Key(
        "str", "gen3_planar3", "robot model (or a path to an MJCF/URDF file)",
        choices=tuple(MODEL_SPECS),
    ),
    "sim.mode": Key("str", "leading", "human-leading or human-following", choices=MODES),
    "sim.dt": Key(
        "float", 1e-3, "time step, s (controller runs every step)", gt=0.0, max=0.1,
        units="s", label="time step", reading=("ms", 1000.0),
    ),
    "sim.duration": Key("float", 8.0, "simulated time, s", gt=0.0, units="s", label="duration"),
    "sim.record_every": Key(
        "int", 1, "trajectory decimation (steps per recorded sample)", min=1,
        units="steps",
    ),
    "sim.q0": Key(
        "floats", (), "initial joint angles, rad (empty: the model's default)",
        units="rad",
    ),
    # --- plant
    "plant.true_masses": Key("floats", (), "true link masses, kg (empty: nominal)", units="kg"),
    "plant.model_masses": Key(
        "floats", (), "controller's believed link masses, kg (empty: = true)",
        units="kg",
    ),
    "plant.mass_error_scale": Key(
        "float", 1.0, "model error magnitude s: m̂ = m·(m̂₀/m₀)^s (0 = exact model)", min=0.0,
        units="1", label="model-error exponent s",
    ),
    "plant.ft_noise_std": Key(
        "axis", 0.0, "F/T sensor noise std per axis (N, N·m)", min=0.0,
        units="N", label="F/T noise std",
    ),
    "plant.ft_noise_std_rot": Key("float", 0.0, "F/T torque noise std, N·m", min=0.0, units="N·m"),
    "plant.ft_bias": Key("axis", 0.0, "F/T sensor bias per axis (N, N·m)", units="N"),
    "plant.ft_bias_rot": Key("float", 0.0, "F/T torque bias, N·m", units="N·m"),
    "plant.acc_noise_std": Key(
        "axis", 0.0, "accelerometer noise std (m/s², rad/s²)", min=0.0,
        units="m/s²", label="accelerometer noise std",
    ),
    "plant.acc_noise_std_rot": Key(
        "float", 0.0, "angular acceleration noise std", min=0.0,
        units="rad/s²",
    ),
    "plant.dls_threshold": Key(
        "float", 0.01, "manipulability below which damped least squares switches on", min=0.0,
        units="1",
    ),
    "plant.dls_damping": Key(
        "float", 0.05, "DLS damping k at zero manipulability", min=0.0,
        units="1",
    ),
    "plant.kinematics": Key(
        "str", "auto", "kinematics path: auto (unrolled chain where the model is a serial hinge "
        "chain, else MJX), mjx (MJX's general pipeline), chain (demand the chain)",
        choices=KINEMATICS,
    ),
    "plant.torque_limit_scale": Key(
        "float", 1.0, "scales the actuators' torque limits (0: no saturation)", min=0.0,
        units="1", label="torque-limit scale",
    ),
    # --- admittance (SPEC §3)
    "admittance.M": Key(
        "axis", 10.0, "desired inertia M_d, kg", gt=0.0,
        units="kg", label="desired inertia M_d", train=Train("M", 0.5, 100.0, "always"),
    ),
    "admittance.M_rot": Key(
        "float", 0.05, "desired rotational inertia, kg·m²", gt=0.0,
        units="kg·m²",
    ),
    "admittance.f_n": Key(
        "axis", 5.0, "nominal force f_n, N", gt=0.0,
        units="N", label="nominal force f_n",
    ),
    "admittance.f_n_rot": Key("float", 0.5, "nominal torque, N·m", gt=0.0, units="N·m"),
    "admittance.xdot_max": Key(
        "axis", 0.1, "power-envelope speed limit, m/s", gt=0.0,
        units="m/s", label="speed limit ẋ_max", reading=("mm/s", 1000.0),
    ),
    "admittance.xdot_max_rot": Key(
        "float", 0.5, "angular speed limit, rad/s", gt=0.0,
        units="rad/s",
    ),
    "admittance.xdot_min": Key(
        "axis", 0.02, "low-speed threshold of variable damping, m/s", gt=0.0,
        units="m/s", label="low-speed threshold ẋ_min", reading=("mm/s", 1000.0),
    ),
    "admittance.xdot_min_rot": Key(
        "float", 0.05, "low angular-speed threshold, rad/s", gt=0.0,
        units="rad/s",
    ),
    "admittance.K_c": Key(
        "axis", 50.0, "base stiffness K_c (following), N/m", min=0.0,
        units="N/m",
    ),
    "admittance.K_c_rot": Key(
        "float", 5.0, "base rotational stiffness, N·m/rad", min=0.0,
        units="N·m/rad",
    ),
    "admittance.gamma": Key(
        "axis", 20.0, "stiffness growth with |f_h| (eq. 3), 1/m", min=0.0,
        units="1/m",
    ),
    "admittance.gamma_rot": Key(
        "float", 0.0, "rotational stiffness growth, 1/rad", min=0.0,
        units="1/rad",
    ),
    "admittance.mu": Key(
        "float", 0.5, "passivity margin μ of eq. 6, 0 < μ < 1", gt=0.0, max=1.0,
        units="1",
    ),
    "admittance.eps": Key(
        "float", 1e-6, "ε of the discrete passivity limit, m²", gt=0.0,
        units="m²",
    ),
    # --- reference trajectory (following): x_r = x0 + A sin(2π f t + phase)
    "reference.amplitude": Key(
        "axis", 0.05, "reference sinusoid amplitude, m", min=0.0,
        units="m",
    ),
    "reference.amplitude_rot": Key(
        "float", 0.0, "rotational amplitude, rad", min=0.0,
        units="rad",
    ),
    "reference.freq": Key("axis", 0.25, "reference frequency, Hz", min=0.0, units="Hz"),
    "reference.freq_rot": Key(
        "float", 0.0, "rotational reference frequency, Hz", min=0.0,
        units="Hz",
    ),
    "reference.phase": Key("axis", 0.0, "reference phase, rad", units="rad"),
    "reference.phase_rot": Key("float", 0.0, "rotational reference phase, rad", units="rad"),
    # --- controller (SPEC §4–5)
    "controller.surface": Key(
        "str", "proposed", "sliding surface", choices=SURFACES,
        label="sliding surface",
    ),
    "controller.gain": Key(
        "str", "reachability", "sliding gain law", choices=GAINS,
        label="gain law",
    ),
    "controller.bound": Key(
        "str", "corrected", "‖ẍ_s‖ in eq. 31", choices=BOUNDS,
        label="‖ẍ_s‖ bound",
    ),
    "controller.switching": Key(
        "str", "variable", "switching function", choices=SWITCHINGS,
        label="switching function",
    ),
    "controller.K": Key(
        "axis", 20.0, "constant sliding gain K, N", min=0.0,
        units="N", label="sliding gain K", train=Train("K", 0.5, 500.0, "gain=constant"),
    ),
    "controller.K_rot": Key("float", 0.2, "rotational constant gain, N·m", min=0.0, units="N·m"),
    "controller.phi": Key(
        "axis", 0.1, "boundary layer φ (saturation), m/s", gt=0.0,
        units="m/s",
        label="boundary layer φ",
        reading=("mm/s", 1000.0),
        train=Train("phi", 0.001, 1.0, "switching=saturation"),
    ),
    "controller.phi_rot": Key(
        "float", 0.2, "rotational boundary layer, rad/s", gt=0.0,
        units="rad/s",
    ),
    "controller.lam": Key(
        "axis", 250.0, "variable-layer slope λ = K/φ (eq. 50; the layer settles at φ = K⁰/λ), "
        "N·s/m; eq. 48 (φ̇ + λφ = K⁰, as printed) uses the same number as the layer's "
        "bandwidth in 1/s", gt=0.0,
        units="N·s/m", label="layer slope λ = K/φ",
        train=Train("lam", 10.0, 2500.0, "switching=variable"),
    ),
    "controller.lam_rot": Key(
        "float", 1.0, "rotational λ = K/φ, N·m·s/rad (the same number is its bandwidth in 1/s)",
        gt=0.0, units="N·m·s/rad",
    ),
    "controller.Lambda": Key(
        "axis", 10.0, "conventional surface slope Λ (eq. 9), 1/s", min=0.0,
        units="1/s",
        label="surface slope Λ",
        train=Train("Lambda", 0.1, 200.0, "surface=conventional"),
    ),
    "controller.Lambda_rot": Key("float", 10.0, "rotational Λ, 1/s", min=0.0, units="1/s"),
    "controller.afc": Key("bool", False, "acceleration feedback (eq. 52)"),
    "controller.Q": Key(
        "axis", 3.0, "acceleration-error gain Q (eq. 52)", min=0.0,
        units="1", label="acceleration-feedback gain Q", train=Train("Q", 0.0, 10.0, "afc"),
    ),
    "controller.Q_rot": Key("float", 0.0, "rotational Q", min=0.0, units="1"),
    "controller.filter": Key(
        "str", "lowpass_psmf", "filter on ẍ_meas and ẍ_s", choices=FILTERS,
        label="acceleration filter",
    ),
    "controller.filter_fc": Key(
        "float", 30.0, "second-order low-pass cut-off, Hz", gt=0.0,
        units="Hz", label="filter cut-off", train=Train("filter_fc", 1.0, 200.0, "lowpass"),
    ),
    "controller.psmf_R": Key(
        "float", 2000.0, "PSMF acceleration bound R, (m/s²)/s²", gt=0.0,
        units="m/s⁴", label="PSMF bound R", train=Train("psmf_R", 10.0, 100000.0, "psmf"),
    ),
    "controller.delta_H": Key(
        "axis", 2.0, "δ_H: bound on ‖ΔH_w‖ per axis, kg", min=0.0,
        units="kg", train=Train("delta_H", 0.001, 100.0, "gain=reachability"),
    ),
    "controller.delta_H_rot": Key("float", 0.01, "rotational δ_H, kg·m²", min=0.0, units="kg·m²"),
    "controller.delta_S": Key(
        "axis", 1.0, "δ_S, N", min=0.0,
        units="N", train=Train("delta_S", 0.001, 50.0, "gain=reachability"),
    ),
    "controller.delta_S_rot": Key("float", 0.01, "rotational δ_S, N·m", min=0.0, units="N·m"),
    "controller.delta_G": Key(
        "axis", 0.0, "δ_G, N", min=0.0,
        units="N", train=Train("delta_G", 0.0, 50.0, "gain=reachability"),
    ),
    "controller.delta_G_rot": Key("float", 0.0, "rotational δ_G, N·m", min=0.0, units="N·m"),
    "controller.delta": Key(
        "axis", 2.0, "δ: other uncertainty, N", min=0.0,
        units="N", train=Train("delta", 0.001, 50.0, "gain=reachability"),
    ),
    "controller.delta_rot": Key("float", 0.02, "rotational δ, N·m", min=0.0, units="N·m"),
    "controller.eta": Key(
        "axis", 1.0, "η of the η-reachability condition, N", min=0.0,
        units="N",
        label="reachability margin η",
        train=Train("eta", 0.001, 50.0, "gain=reachability"),
    ),
    "controller.eta_rot": Key("float", 0.01, "rotational η, N·m", min=0.0, units="N·m"),
    "controller.delta_scale": Key(
        "float", 1.0, "multiplies δ_H, δ_S, δ_G, δ (sweeps)", min=0.0,
        units="1", label="uncertainty-bound scale",
    ),
    "controller.bound_f_max": Key(
        "float", 10.0, "‖f_h‖ bound used for D_max, K_max, N", gt=0.0,
        units="N",
    ),
    "controller.posture_kp": Key(
        "float", 5.0, "null-space joint centering, N·m/rad", min=0.0,
        units="N·m/rad",
    ),
    "controller.posture_kd": Key(
        "float", 1.0, "null-space joint damping, N·m·s/rad", min=0.0,
        units="N·m·s/rad",
    ),
    # --- control law and its baselines (vacjax.control.baseline, vacjax.control.super_twisting)
    "controller.law": Key(
        "str", "smc", "control law: smc (eq. 30/52), admittance-ct (admittance + computed-torque "
        "inner loop, the ros2 admittance_controller pattern), super-twisting (Levant 1993)",
        choices=LAWS,
    ),
    "controller.inner": Key(
        "str", "computed-torque", "admittance-ct inner loop: computed-torque on the believed "
        "model, or ideal (oracle: true model and force, deadbeat velocity tracking)",
        choices=INNER_LOOPS,
    ),
    "controller.kv": Key(
        "axis", 40.0, "admittance-ct velocity gain K_v, 1/s", gt=0.0,
        units="1/s", train=Train("kv", 1.0, 2000.0, "law=admittance-ct"),
    ),
    "controller.kv_rot": Key("float", 40.0, "rotational K_v, 1/s", gt=0.0),
    "controller.kp": Key(
        "axis", 400.0, "admittance-ct position gain K_p, 1/s²", gt=0.0,
        units="1/s²", train=Train("kp", 1.0, 1000000.0, "law=admittance-ct"),
    ),
    "controller.kp_rot": Key("float", 400.0, "rotational K_p, 1/s²", gt=0.0),
    "controller.ft_filter_coefficient": Key(
        "float", 1.0, "F/T exponential smoothing α as ros2's filter_coefficient: "
        "f ← α f_meas + (1 − α) f (1: no filter)", gt=0.0, max=1.0,
        units="1",
    ),
    "controller.st_L": Key(
        "axis", 20.0, "super-twisting: bound L on |dρ/dt|, the perturbation's derivative "
        "in σ̇ = w + ρ, m/s³", gt=0.0,
        units="m/s³", train=Train("st_L", 0.1, 10000.0, "law=super-twisting"),
    ),
    "controller.st_L_rot": Key("float", 20.0, "rotational L, rad/s³", gt=0.0),
    "controller.st_k1": Key(
        "float", 1.5, "super-twisting k₁ = st_k1·√L (Levant 1998's tuning)", gt=0.0,
        units="1", train=Train("st_k1", 0.1, 20.0, "law=super-twisting"),
    ),
    "controller.st_k2": Key(
        "float", 1.1, "super-twisting k₂ = st_k2·L; > 1 so that k₂ > L (Moreno & Osorio 2012)",
        gt=1.0,
        units="1",
    ),
    "controller.st_adaptive": Key(
        "bool", False, "super-twisting: L(t) = st_L + λ K⁰(t)/ĥ_ii from the reachability gain "
        "K⁰ of eq. 31 (λ = controller.lam)",
    ),
    "admittance.law": Key(
        "str", "variable", "admittance: variable (eq. 2–6) or fixed M/D/K per axis as ros2's "
        "admittance_controller", choices=ADMITTANCE_LAWS,
    ),
    "admittance.D_fixed": Key(
        "axis", 100.0, "fixed admittance damping D, N·s/m", gt=0.0,
        units="N·s/m",
    ),
    "admittance.D_fixed_rot": Key("float", 2.0, "fixed rotational damping, N·m·s/rad", gt=0.0),
    "admittance.K_fixed": Key(
        "axis", 0.0, "fixed admittance stiffness K, N/m", min=0.0,
        units="N/m",
    ),
    "admittance.K_fixed_rot": Key("float", 0.0, "fixed rotational stiffness, N·m/rad", min=0.0),
    # --- human force (SPEC §6)
    "force.profile": Key("str", "paper-push", "named force profile or 'random'"),
    "force.axis": Key("int", 0, "task axis the named profile pushes along", min=0),
    "force.axes": Key(
        "floats", (), "task axes of the random family, e.g. [0, 1, 2] (empty: [force.axis])"
    ),
    "force.scale": Key("float", 1.0, "multiplies the profile", min=0.0, units="1"),
    "force.params": Key("table", {}, "profile parameters (see vacjax.sim.forces)"),
    "force.file": Key("str", "", "recorded force data for profile 'file': CSV (t, fx … tz), "
                      "or a ROS 2 bag / .mcap of WrenchStamped"),
    "force.topic": Key("str", "", "WrenchStamped topic of a bag (empty: its only one)"),
    # --- the arm-impedance human (force.profile = "human"; vacjax/sim/human.py has the model
    # and the typical ranges with their sources)
    "human.target": Key(
        "axis", 0.0, "intended displacement of the reach from the start, m",
        units="m",
    ),
    "human.target_rot": Key("float", 0.0, "intended rotation, rad"),
    "human.start": Key("float", 0.5, "onset of the minimum-jerk reach, s", min=0.0, units="s"),
    "human.duration": Key("float", 2.0, "duration of the reach, s", gt=0.0, units="s"),
    "human.K": Key(
        "axis", 300.0, "arm stiffness K_h (relaxed: 100-800), N/m", min=0.0,
        units="N/m",
    ),
    "human.K_rot": Key("float", 0.0, "wrist stiffness, N·m/rad (0: no wrist torque)", min=0.0),
    "human.K_final": Key(
        "axis", 300.0, "stiffness after co-contraction, N/m", min=0.0,
        units="N/m",
    ),
    "human.K_final_rot": Key("float", 0.0, "wrist stiffness after co-contraction, N·m/rad",
                             min=0.0),
    "human.stiffen_start": Key("float", 0.0, "onset of the co-contraction ramp, s", min=0.0),
    "human.stiffen_time": Key("float", 0.0, "length of the ramp K -> K_final, s (0: none)",
                              min=0.0,
        units="s",),
    "human.D": Key(
        "axis", 20.0, "arm damping D_h at K (scales as sqrt K), N·s/m", min=0.0,
        units="N·s/m",
    ),
    "human.D_rot": Key("float", 0.0, "wrist damping, N·m·s/rad", min=0.0),
    "human.M": Key("axis", 1.5, "hand mass moving with the handle M_h, kg", min=0.0, units="kg"),
    "human.M_rot": Key("float", 0.0, "hand rotational inertia, kg·m²", min=0.0),
    # --- contact with a surface (vacjax/sim/environment.py)
    "env.wall": Key("bool", False, "a flat surface the tool can touch"),
    "env.normal": Key("floats", (), "direction into the surface in the translational axes"),
    "env.offset": Key("float", 0.1, "distance of the surface from the start along the normal, m",
                      min=0.0,
        units="m",),
    "env.K": Key("float", 1e4, "surface stiffness, N/m", min=0.0, units="N/m"),
    "env.D": Key("float", 50.0, "surface damping, N·s/m", min=0.0, units="N·s/m"),
    # --- sensor, actuator and friction models (every default is the idealised loop)
    "sensor.accel": Key(
        "str", "delayed", "accelerometer: delayed (sensor.accel_delay steps old) or exact (the "
        "acceleration this step's torque produces: eq. 52's loop solved in the step)",
        choices=ACCELEROMETERS,
    ),
    "sensor.accel_delay": Key(
        "int", 1, "accelerometer latency (delayed), steps", min=1,
        units="steps",
    ),
    "sensor.accel_bandwidth_hz": Key(
        "float", 0.0, "accelerometer's first-order low-pass, Hz (0: ideal)", min=0.0,
        units="Hz",
    ),
    "sensor.ft_rate_hz": Key(
        "float", 0.0, "F/T sample rate with sample-and-hold, Hz (0: every step); the F/T noise "
        "std is per sample at this rate", min=0.0,
        units="Hz",
    ),
    "sensor.ft_delay": Key(
        "float", 0.0, "F/T latency, s (a whole number of steps)", min=0.0,
        units="s",
    ),
    "actuator.delay": Key(
        "float", 0.0, "joint torque latency, s (a whole number of steps)", min=0.0,
        units="s",
    ),
    "actuator.bandwidth_hz": Key(
        "float", 0.0, "first-order lag of the joint torque, Hz (0: none)", min=0.0,
        units="Hz",
    ),
    "plant.friction_viscous": Key(
        "floats", (), "viscous joint friction per joint, N·m·s/rad (empty: none); unknown to the "
        "controller", min=0.0,
        units="N·m·s/rad",
    ),
    "plant.friction_coulomb": Key(
        "floats", (), "Coulomb joint friction per joint, N·m (empty: none), smooth: "
        "F_c tanh(q̇/plant.friction_velocity)", min=0.0,
        units="N·m",
    ),
    "plant.friction_velocity": Key(
        "float", 0.01, "regularisation velocity of the smooth Coulomb friction, rad/s", gt=0.0,
        units="rad/s",
    ),
    "controller.bound_coupling": Key(
        "str", "axis", "eq. 31 per axis (δ_H,i|ẍ_s,i|) or per row with every cross term "
        "(Σ_j δ_H,ij|ẍ_s,j|)", choices=BOUND_COUPLINGS,
    ),
    "controller.antiwindup": Key(
        "str", "none", "anti-windup of the proposed surface's integral state ẋ_s = ∫ẍ_s dt "
        "(eq. 26) while σ is outside its layer (e.g. pressing on a wall): conditional "
        "integration holds ẋ_s,i while integrating would push σ_i further out; "
        "back-calculation makes ẋ_s,i also track the layer's edge with controller."
        "antiwindup_time (Åström & Hägglund, Advanced PID Control, 2006, §3.5)",
        choices=ANTIWINDUPS,
    ),
    "controller.antiwindup_time": Key(
        "float", 0.01, "tracking time constant T_t of back-calculation anti-windup, s", gt=0.0,
        units="s",
    ),
    "controller.friction_bound": Key(
        "floats", (), "joint friction the controller is told, per joint, N·m: a bound on |τ_f,j|, "
        "mapped to each task row (Σ_j |J#ᵀ_ij| F_j) and added to the reachability gain K⁰ "
        "(eq. 31); empty or 0: unknown, left out of K⁰ and reported as not covered "
        "(metric friction_covered)", min=0.0, units="N·m",
    ),
    "controller.delta_H_rows": Key(
        "floats", (), "rows bound: |ΔH_w,ij| ≤ δ_H,ij, n×n row-major, kg, kg·m, kg·m² (empty: "
        "δ_H on the diagonal, 0 off it)", min=0.0,
        units="kg",
    ),
    # --- metrics (SPEC §7)
    # 0.5 s: the planar arms' start-up gravity sag (the same under every method, over by ~0.3 s)
    # would otherwise dominate vel_rmse and decide comparisons that are about the steady loop.
    "metrics.transient": Key(
        "float", 0.5, "initial time discarded from metrics, s", min=0.0,
        units="s",
    ),
    "metrics.hf_cutoff": Key("float", 50.0, "cut-off of chatter_hf, Hz", gt=0.0, units="Hz"),
    "metrics.vel_runaway": Key(
        "float", 5.0, "|ẋ| above which an instance diverged, m/s", gt=0.0,
        units="m/s",
    ),
    "metrics.qdot_runaway": Key(
        "float", 50.0, "|q̇| above which an instance diverged, rad/s", gt=0.0,
        units="rad/s",
    ),
    # --- model: a user's own arm (sim.model a path); checked by _resolve_model
    "model.site": Key("str", "handle", "task site (or body) the human holds"),
    "model.task": Key("str", "spatial", "'planar' (parallel joint axes) or 'spatial' (6-D)",
                      choices=("planar", "spatial")),
    "model.q0": Key("floats", (), "default posture, rad (empty: first keyframe, else qpos0)"),
    "model.links": Key("strs", (), "body names whose masses vary (empty: bodies with a joint)"),
    "model.payload": Key("float", 0.0, "point mass welded at the site, kg", min=0.0),
    "metrics.osc_cutoff": Key(
        "float", 3.0, "cut-off of the coupled-oscillation index, Hz", gt=0.0,
    ),
    "metrics.osc_window": Key("float", 0.25, "window of the coupled-oscillation index, s", gt=0.0),
    "metrics.target_tol": Key("float", 0.01, "tolerance of time_to_target, m", gt=0.0),
}

SECTIONS = ("sim", "plant", "admittance", "reference", "controller", "force", "metrics", "model",
            "human", "env", "sensor", "actuator")



# --------------------------------------------------------------------------------------------
# Resolved, frozen config
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Config:
    """A fully resolved configuration. ``values`` maps every schema key to its checked value;
    per-axis keys are tuples of length ``spec.n`` (the ``_rot`` keys are folded in)."""

    values: Mapping[str, Any]
    scenario: str | None = None
    # The model facts the config implies, resolved once by resolve() and carried forward.
    facts: "_models.ModelFacts | None" = dataclasses.field(default=None, compare=False)
    # A user's arm: what loading it did and what was fitted to it (plant/own.py: fit_config).
    arm: "Mapping[str, Any] | None" = dataclasses.field(default=None, compare=False)

    def __getitem__(self, key: str) -> Any:
        try:
            return self.values[key]
        except KeyError:
            raise ConfigError(f"{key!r}: not a configuration key") from None

    @property
    def spec(self) -> ModelSpec:
        if self.facts is not None:
            return self.facts.spec
        return MODEL_SPECS[self.values["sim.model"]]

    @property
    def seed(self) -> int:
        return int(self.values["seed"])

    @property
    def n_steps(self) -> int:
        return int(round(self["sim.duration"] / self["sim.dt"]))

    def replace(self, **flat: Any) -> "Config":
        """A new validated config with some keys changed (``{"controller.K": 70}``-style keys
        passed as ``replace(**{"controller.K": 70})``)."""
        return resolve(self.raw | dict(flat), scenario=self.scenario)

    @property
    def raw(self) -> dict[str, Any]:
        """The flat values as plain Python (lists for per-axis keys), re-loadable."""
        out: dict[str, Any] = {}
        for k, v in self.values.items():
            out[k] = list(v) if isinstance(v, tuple) else v
        return out

    def to_dict(self) -> dict[str, Any]:
        """Nested {section: {key: value}} for TOML/JSON output."""
        nested: dict[str, Any] = {}
        for k, v in self.raw.items():
            if "." in k:
                sec, name = k.split(".", 1)
                nested.setdefault(sec, {})[name] = v
            else:
                nested[k] = v
        return nested

    def to_toml(self) -> str:
        return dumps_toml(self.to_dict())


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested TOML tables → flat ``section.key`` mapping. ``force.params`` stays a table."""
    flat: dict[str, Any] = {}
    for k, v in tree.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and key not in ("force.params",) and key in SECTIONS:
            flat.update(flatten(v, prefix=f"{key}."))
        else:
            flat[key] = v
    return flat


def load_toml(path: str | pathlib.Path) -> dict[str, Any]:
    return flatten(schema.read_toml(path, "--config")[1])


def parse_override(text: str) -> tuple[str, Any]:
    """``key=value`` with a TOML value (``controller.K=70``, ``plant.true_masses=[9.3,2.7,6]``,
    ``controller.surface=proposed`` — bare words are taken as strings)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value")
    key, value = text.split("=", 1)
    key, value = key.strip(), value.strip()
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value
    return key, parsed


def defaults() -> dict[str, Any]:
    return {k: v.default for k, v in SCHEMA.items()}


def resolve(flat: Mapping[str, Any], scenario: str | None = None,
            user_keys: "frozenset[str] | None" = None) -> Config:
    """Validate a flat mapping (missing keys take defaults) into a :class:`Config`.

    ``user_keys``: the keys the user set over the scenario (:func:`load` knows them); a user's
    arm keeps those and has the rest fitted to it (plant/own.py: fit_config). None: a key
    counts as the user's where it differs from the scenario's value."""
    merged = defaults()
    for key, value in flat.items():
        if key not in SCHEMA:
            raise schema.unknown_key(repr(key), value, SCHEMA, what="configuration key",
                                     docs=SCHEMA, key=key,
                                     listing=" (`vacjax config --list` shows every key)")
        merged[key] = value

    model = merged["sim.model"]
    spec, model_values = _resolve_model(merged)
    out: dict[str, Any] = dict(model_values)
    for key, s in SCHEMA.items():
        value = merged[key]
        if key.startswith("model.") or (key == "sim.model" and spec.source):  # _resolve_model
            out.setdefault(key, tuple(value) if isinstance(value, list) else value)
            continue
        if s.kind != "axis":
            out[key] = schema.check(key, value, s)
        else:
            if key.endswith("_rot"):
                continue
            rot_key = f"{key}_rot"
            rot_value = schema.number(rot_key, merged[rot_key], SCHEMA[rot_key])
            out[rot_key] = rot_value
            if isinstance(value, (list, tuple)):
                if len(value) != spec.n:
                    raise ConfigError(
                        f"{key} = {list(value)!r}: expected {spec.n} values, one per axis "
                        f"{list(spec.axes)} of model {model!r} (or a scalar for the "
                        f"translational axes)"
                    )
                out[key] = tuple(
                    schema.number(f"{key}[{i}]", v, s) for i, v in enumerate(value)
                )
            else:
                scalar = schema.number(key, value, s)
                out[key] = tuple(rot_value if r else scalar for r in spec.rotational)

    facts = _models.facts(spec)
    arm = None
    if spec.source:  # a user's arm: fit what a scenario wrote for a shipped one (plant/own.py)
        from vacjax.plant import own

        scen = scenario_overrides(scenario) if scenario in SCENARIOS else {}
        arm = own.fit_config(out, flat, scen, spec, facts, user_keys)
    _check_cross(out, spec, facts)
    return Config(values=out, scenario=scenario, facts=facts, arm=arm)


def _resolve_model(merged: Mapping[str, Any]) -> tuple[ModelSpec, dict[str, Any]]:
    """The spec of ``sim.model`` (a shipped name, or a file with its ``[model]`` table) and the
    checked ``model.*`` values."""
    from vacjax.plant import own  # local: own compiles MJCF

    model = merged["sim.model"]
    if not isinstance(model, str):
        raise ConfigError(f"sim.model = {model!r}: expected a model name or a file path")
    site, task, q0, links, payload = (
        merged[f"model.{k}"] for k in ("site", "task", "q0", "links", "payload")
    )
    if not own.is_path(model):
        if model not in MODEL_SPECS:
            raise ConfigError(
                f"sim.model = {model!r}: unknown model; expected one of {sorted(MODEL_SPECS)} "
                f"or a path to an MJCF/URDF file"
            )
        for k in ("site", "task", "q0", "links", "payload"):
            v, default = merged[f"model.{k}"], SCHEMA[f"model.{k}"].default
            if (tuple(v) if isinstance(v, list) else v) != default:
                raise ConfigError(
                    f"model.{k} = {merged[f'model.{k}']!r}: the [model] table applies only "
                    f"to sim.model = a path to an MJCF/URDF file (not the shipped {model!r})"
                )
        return MODEL_SPECS[model], {}
    for k, v in (("site", site), ("task", task)):
        if not isinstance(v, str):
            raise ConfigError(f"model.{k} = {v!r}: expected a string")
    if not isinstance(links, (list, tuple)) or not all(isinstance(b, str) for b in links):
        raise ConfigError(f"model.links = {links!r}: expected a list of body names")
    if not isinstance(q0, (list, tuple)):
        raise ConfigError(f"model.q0 = {q0!r}: expected a list of joint angles")
    q0 = tuple(schema.check("model.q0", q0, SCHEMA["model.q0"]))
    payload = schema.check("model.payload", payload, SCHEMA["model.payload"])
    spec = own.resolve_spec(model, site, task, q0, tuple(links), payload)
    values = {"sim.model": model, "model.site": site, "model.task": task, "model.q0": q0,
              "model.links": tuple(links), "model.payload": payload}
    return spec, values


def _check_cross(v: dict[str, Any], spec: ModelSpec, facts: "_models.ModelFacts") -> None:
    """Checks that involve several keys or the model."""
    from vacjax.setup import profiles  # local: profiles imports jax

    n_links = facts.n_links
    for key in ("plant.true_masses", "plant.model_masses"):
        masses = v[key]
        if masses and len(masses) != n_links:
            raise ConfigError(
                f"{key} = {list(masses)!r}: expected {n_links} link masses for model "
                f"{spec.name!r}, or an empty list"
            )
        for i, m in enumerate(masses):
            if not m > 0:
                raise ConfigError(f"{key}[{i}] = {m!r}: expected a positive mass in kg")
    if v["sim.q0"] and len(v["sim.q0"]) != facts.nq:
        raise ConfigError(
            f"sim.q0 = {list(v['sim.q0'])!r}: expected {facts.nq} joint angles for {spec.name!r}"
        )
    if v["force.axis"] >= spec.n:
        raise ConfigError(
            f"force.axis = {v['force.axis']!r}: expected an axis index < {spec.n} "
            f"(axes {list(spec.axes)})"
        )
    axes = v["force.axes"]
    if any(not float(a).is_integer() or not 0 <= a < spec.n for a in axes) or len(
        set(axes)
    ) != len(axes):
        raise ConfigError(
            f"force.axes = {list(axes)!r}: expected distinct axis indices < {spec.n} "
            f"(axes {list(spec.axes)})"
        )
    v["force.axes"] = tuple(int(a) for a in axes)
    for i, (lo, hi) in enumerate(zip(v["admittance.xdot_min"], v["admittance.xdot_max"])):
        if not lo < hi:
            raise ConfigError(
                f"admittance.xdot_min[{i}] = {lo!r}: expected a value below "
                f"admittance.xdot_max[{i}] = {hi!r}"
            )
    if v["sim.duration"] / v["sim.dt"] < 2:
        raise ConfigError(
            f"sim.duration = {v['sim.duration']!r}: expected at least two steps of sim.dt"
        )
    _check_size(v)
    _check_nyquist(v)
    _check_law(v)
    _check_fidelity(v, spec, len(spec.q0))
    if v["controller.antiwindup"] != "none" and v["controller.surface"] != "proposed":
        raise ConfigError(
            f"controller.antiwindup = {v['controller.antiwindup']!r} with controller.surface = "
            f"{v['controller.surface']!r}: expected controller.surface 'proposed' (the surface "
            f"with an integral state) or controller.antiwindup 'none'"
        )
    if (v["controller.antiwindup"] == "back-calculation"
            and v["controller.antiwindup_time"] < v["sim.dt"]):
        raise ConfigError(
            f"controller.antiwindup_time = {v['controller.antiwindup_time']!r}: expected at "
            f"least sim.dt = {v['sim.dt']!r} s (the discrete tracking is stable for T_t ≥ Δt/2; "
            f"shorter is not a time constant the step can resolve)"
        )
    if (v["force.profile"] == "human" or v["env.wall"]) and v["sensor.accel"] == "exact":
        # the exact reading closes eq. 52's loop through the arm's own compliance; with the
        # hand's mass or a contact in the solve that closed form does not hold
        raise ConfigError(
            "sensor.accel = 'exact' with the human profile or a surface: expected 'delayed' "
            "(the exact accelerometer solves eq. 52's loop through the arm alone, not through "
            "the coupled hand/contact solve)")
    profile = v["force.profile"]
    if v["force.file"] and profile != "file":
        raise ConfigError(
            f"force.file = {v['force.file']!r} with force.profile = {profile!r}: expected "
            f"force.profile = 'file' (the file is read only by that profile), or no force.file")
    if v["force.topic"] and not (profile == "file" and _is_bag(v["force.file"])):
        raise ConfigError(
            f"force.topic = {v['force.topic']!r}: expected a ROS 2 bag (.mcap or a bag folder) "
            f"as force.file with force.profile = 'file'; a CSV has no topics")
    if profile == "file":
        if not v["force.file"]:
            raise ConfigError("force.file = '': force.profile = 'file' needs a file of samples")
        profiles.file_profile(v["force.file"], spec.axes, v["sim.dt"], v["sim.duration"],
                            v["force.topic"])
    elif profile not in ("random", "human") and profile not in profiles.PROFILES:
        raise ConfigError(
            f"force.profile = {profile!r}: unknown profile; expected 'random', 'file', 'human' "
            f"or one of {sorted(profiles.PROFILES)}"
        )
    if profile not in ("random", "file", "human"):  # the profile's own fields: a typo fails
        profiles.check_params(profile, v["force.params"], where="force.params")  # here, not later
    _check_human_env(v, spec)


# The most steps one run may take: 10⁸ steps is a day of one instance at ~1 µs per step, and
# beyond 2³¹ the step counters of the scan would wrap. Longer runs are refused at validation,
# not in the allocator.
MAX_STEPS = 10**8


def _check_size(v: dict[str, Any]) -> None:
    steps = v["sim.duration"] / v["sim.dt"]
    if steps > MAX_STEPS:
        raise ConfigError(
            f"sim.duration = {v['sim.duration']!r}: {steps:.3g} steps of sim.dt = "
            f"{v['sim.dt']!r} s; expected at most {MAX_STEPS:.0e} steps (a shorter run or a "
            f"larger step)")
    if v["sim.record_every"] > steps:
        raise ConfigError(
            f"sim.record_every = {v['sim.record_every']!r}: longer than the run "
            f"({int(round(steps))} steps); expected at most {int(round(steps))}")


def _check_nyquist(v: dict[str, Any]) -> None:
    """Every cut-off of a sampled filter or band against the Nyquist frequency 1/(2 sim.dt): the
    second-order low-pass is a prewarped bilinear transform, W = tan(π f_c Δt), which is
    infinite at Nyquist and unstable beyond it; a chatter or oscillation band above Nyquist is
    empty (chatter_hf would read 0 whatever the controller does). The first-order lags of the
    accelerometer and the actuator are discretised exactly (e^{−2π f Δt}) and take any
    bandwidth."""
    nyquist = 0.5 / v["sim.dt"]
    checks = (("metrics.hf_cutoff", True, False), ("metrics.osc_cutoff", True, False),
              ("controller.filter_fc", "lowpass" in v["controller.filter"], True))
    for key, used, strict in checks:
        value = v[key]
        if used and (value >= nyquist if strict else value > nyquist * (1 + 1e-9)):
            raise ConfigError(
                f"{key} = {value!r}: {'at or ' if strict else ''}above the Nyquist frequency "
                f"1/(2 sim.dt) = {nyquist:g} Hz of sim.dt = {v['sim.dt']!r} s; expected "
                f"{'below' if strict else 'at most'} {nyquist:g} Hz")


def _is_bag(path: str) -> bool:
    p = pathlib.Path(path)
    return p.suffix.lower() == ".mcap" or p.is_dir()


def check_scored(cfg: "Config") -> None:
    """A run that produces metrics must score some step: ``metrics.transient < sim.duration``
    (checked by the commands that report metrics; a Python caller may run shorter)."""
    if not cfg["metrics.transient"] < cfg["sim.duration"]:
        raise ConfigError(
            f"metrics.transient = {cfg['metrics.transient']!r}: expected a value below "
            f"sim.duration = {cfg['sim.duration']!r} (no step would be scored)"
        )


def _check_law(v: dict[str, Any]) -> None:
    """Combinations of ``controller.law`` with options it cannot use."""
    law = v["controller.law"]
    if law == "admittance-ct" and v["controller.afc"]:
        raise ConfigError(
            "controller.afc = true: expected false with controller.law = 'admittance-ct' (eq. "
            "52's acceleration feedback compares ẍ with ẍ_s of a sliding surface, which the "
            "computed-torque loop does not have)"
        )
    if law != "admittance-ct" and v["controller.inner"] != "computed-torque":
        raise ConfigError(
            f"controller.inner = {v['controller.inner']!r}: expected 'computed-torque' unless "
            f"controller.law = 'admittance-ct' (only that law has an inner loop)"
        )
    if law != "super-twisting" and v["controller.st_adaptive"]:
        raise ConfigError(
            "controller.st_adaptive = true: expected false unless controller.law = "
            "'super-twisting'"
        )
    if v["controller.st_adaptive"] and v["controller.gain"] != "reachability":
        raise ConfigError(
            f"controller.gain = {v['controller.gain']!r}: expected 'reachability' with "
            f"controller.st_adaptive = true (L(t) is built from the reachability gain K⁰)"
        )
    if v["admittance.law"] == "fixed":
        if v["sim.mode"] == "leading" and any(k > 0 for k in v["admittance.K_fixed"]):
            raise ConfigError(
                f"admittance.K_fixed = {list(v['admittance.K_fixed'])!r}: expected 0 in "
                f"human-leading (there is no reference for the spring)"
            )
        if law == "smc" and v["controller.gain"] == "reachability":
            raise ConfigError(
                "admittance.law = 'fixed': expected controller.gain = 'constant' with "
                "controller.law = 'smc' (the reachability bound of eq. 31–32 uses the "
                "variable admittance's D_max, K_max)"
            )
        if law == "super-twisting" and v["controller.st_adaptive"]:
            raise ConfigError(
                "controller.st_adaptive = true: expected admittance.law = 'variable' (the "
                "adaptive L uses the reachability bound of the variable admittance)"
            )


def _check_human_env(v: dict[str, Any], spec: ModelSpec) -> None:
    """The human profile and the surface: combinations the model cannot use."""
    if v["force.profile"] == "human":
        if v["sim.mode"] != "leading":
            raise ConfigError(
                f"sim.mode = {v['sim.mode']!r} with force.profile = 'human': expected 'leading' "
                f"(the human's intention leads; in following the robot tracks its own reference)"
            )
        if v["force.params"]:
            raise ConfigError(
                f"force.params = {v['force.params']!r} with force.profile = 'human': expected an "
                f"empty table (the human is configured by the [human] keys)"
            )
        if v["force.scale"] != 1.0:
            raise ConfigError(
                f"force.scale = {v['force.scale']!r} with force.profile = 'human': expected 1 "
                f"(the human's force follows from human.K, human.D, human.M)"
            )
    n_t = int(sum(spec.translational))
    normal = v["env.normal"]
    if v["env.wall"]:
        if len(normal) != n_t or math.sqrt(sum(c * c for c in normal)) < 1e-9:
            raise ConfigError(
                f"env.normal = {list(normal)!r}: expected {n_t} numbers of nonzero length, a "
                f"direction into the surface in the translational axes "
                f"{[a for a, t in zip(spec.axes, spec.translational) if t]} of {spec.name!r}"
            )


def whole_steps(key: str, seconds: float, dt: float) -> int:
    """``seconds`` as a whole number of steps of ``dt``, or a ConfigError naming ``key``."""
    steps = seconds / dt
    if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
        raise ConfigError(
            f"{key} = {seconds!r}: expected a whole number of steps of sim.dt = {dt!r} s"
        )
    return int(round(steps))


def _check_fidelity(v: dict[str, Any], spec: ModelSpec, nv: int) -> None:
    """The sensor, actuator and friction keys against the step and the model."""
    dt = v["sim.dt"]
    whole_steps("sensor.ft_delay", v["sensor.ft_delay"], dt)
    whole_steps("actuator.delay", v["actuator.delay"], dt)
    rate = v["sensor.ft_rate_hz"]
    if rate > 0:
        if rate > 1.0 / dt * (1 + 1e-9):
            raise ConfigError(
                f"sensor.ft_rate_hz = {rate!r}: expected at most the control rate 1/sim.dt = "
                f"{1.0 / dt!r} Hz"
            )
        steps = 1.0 / (rate * dt)
        if abs(steps - round(steps)) > 1e-6 * steps:  # the sample period: whole control steps
            raise ConfigError(
                f"sensor.ft_rate_hz = {rate!r}: expected a rate whose period is a whole number "
                f"of steps of sim.dt = {dt!r} s (e.g. {1.0 / (dt * max(1, round(steps)))!r} Hz)"
            )
    for key in ("plant.friction_viscous", "plant.friction_coulomb", "controller.friction_bound"):
        if v[key] and len(v[key]) != nv:
            raise ConfigError(
                f"{key} = {list(v[key])!r}: expected {nv} values, one per joint of "
                f"{spec.name!r}, or an empty list"
            )
    rows = v["controller.delta_H_rows"]
    if rows and len(rows) != spec.n * spec.n:
        raise ConfigError(
            f"controller.delta_H_rows = {list(rows)!r}: expected {spec.n * spec.n} values "
            f"(an {spec.n}×{spec.n} matrix, row-major) or an empty list"
        )
    if v["sensor.accel"] == "exact" and v["controller.afc"] and "psmf" in v["controller.filter"]:
        raise ConfigError(
            f"sensor.accel = 'exact' with controller.filter = {v['controller.filter']!r}: the "
            f"PSMF's slew limit makes eq. 52's loop non-linear in ẍ, which has no closed-form "
            f"solution; expected controller.filter 'none' or 'lowpass', or sensor.accel = "
            f"'delayed'"
        )


def load(
    scenario: str | None = None,
    files: tuple[str | pathlib.Path, ...] = (),
    overrides: tuple[str, ...] | Mapping[str, Any] = (),
) -> Config:
    """Layer scenario → files → overrides and resolve. The CLI's single entry point."""


    flat: dict[str, Any] = {}
    if scenario is not None:
        flat.update(scenario_overrides(scenario))
    user: set[str] = set()
    for f in files:
        layer = load_toml(f)
        flat.update(layer)
        user.update(layer)
    if isinstance(overrides, Mapping):
        flat.update(overrides)
        user.update(overrides)
    else:
        for text in overrides:
            key, value = parse_override(text)
            flat[key] = value
            user.add(key)
    return resolve(flat, scenario=scenario, user_keys=frozenset(user))


def dumps_toml(tree: Mapping[str, Any]) -> str:
    """Nested mapping → TOML text (``tomli_w``: quotes keys that need it, escapes strings)."""
    import tomli_w

    return tomli_w.dumps(_toml_ready(tree))


def _toml_ready(v: Any) -> Any:
    """Tuples → lists and numpy scalars → Python numbers, which is all ``tomli_w`` lacks."""
    if isinstance(v, Mapping):
        return {str(k): _toml_ready(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_toml_ready(x) for x in v]
    if hasattr(v, "item") and getattr(v, "shape", None) == ():
        return v.item()
    return v
