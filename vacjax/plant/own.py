"""A user's own arm: ``sim.model`` a path to an MJCF file (or a URDF, through MuJoCo's own URDF
compiler) and the ``[model]`` table that says what the MJCF does not.

:func:`resolve_spec` checks the file and the table before anything is traced and returns a
:class:`vacjax.plant.models.ModelSpec` (hashable, so it can sit in a static :class:`Setup`);
:func:`vacjax.plant.models.compile_model` compiles it.

``[model]`` keys: ``site`` (the task site; a body name is accepted too, the site then sits at the
body's origin — URDFs have no sites), ``task`` (``"planar"``: every joint axis parallel to one
world axis, task = the two in-plane translations and the rotation about that axis; ``"spatial"``:
the 6-D task of :data:`MODEL_SPECS["gen3"]`), ``q0`` (default posture, rad; empty: the model's
first keyframe, else its qpos0), ``links`` (body names whose masses vary; empty: every body with
a joint) and ``payload`` (kg, a point mass welded at the site).

:func:`fit_config` fits a configuration written for a shipped arm (a scenario) to the user's:
posture from the file, the file's joint friction, a shipped arm's masses as their error ratio,
and δ_H, δ_S, δ_G measured on the arm (:func:`size_bounds`); :func:`input_files` records the
model and force files' paths and sha256 for summary.json and a sweep's fingerprint.
"""

from __future__ import annotations

import functools
import hashlib
import pathlib
import sys

import mujoco
import numpy as np

from vacjax.plant.models import (  # noqa: F401 (is_path, compile_model re-exported)
    ModelSpec, compile_model, is_path, load_mj_model, load_report, model_path)
from vacjax.errors import ConfigError

TASKS = ("planar", "spatial")
PARALLEL_TOL = 1e-6  # |a × b| of unit joint axes below which they count as parallel


def _default_q0(mj: mujoco.MjModel) -> tuple[float, ...]:
    """The file's ``home`` keyframe, else its first keyframe, else qpos0 (Menagerie's arms carry
    a ``home`` key; a URDF's qpos0, all zeros, is often a singular, stretched-out posture)."""
    names = [mj.key(k).name for k in range(mj.nkey)]
    q = mj.key_qpos[names.index("home")] if "home" in names else (
        mj.key_qpos[0] if mj.nkey > 0 else mj.qpos0)
    return tuple(float(v) for v in q)


def _planar_axes(mj: mujoco.MjModel, source: str) -> tuple[str, ...]:
    """Task axes of a planar arm: every joint axis (world frame, at qpos0) parallel to one world
    axis a; the task is the two translations perpendicular to a and (nv ≥ 3) the rotation about
    a."""
    d = mujoco.MjData(mj)
    mujoco.mj_kinematics(mj, d)
    axes = d.xaxis[: mj.njnt] / np.linalg.norm(d.xaxis[: mj.njnt], axis=1, keepdims=True)
    for j in range(1, mj.njnt):
        if np.linalg.norm(np.cross(axes[0], axes[j])) > PARALLEL_TOL:
            raise ConfigError(
                f"model.task = 'planar': joint axes of {source!r} are not parallel "
                f"({mj.joint(0).name or 'joint 0'} along {np.round(axes[0], 4).tolist()}, "
                f"{mj.joint(j).name or f'joint {j}'} along {np.round(axes[j], 4).tolist()})"
            )
    normal = int(np.argmax(np.abs(axes[0])))
    if abs(abs(axes[0][normal]) - 1.0) > PARALLEL_TOL:
        raise ConfigError(
            f"model.task = 'planar': the joint axes of {source!r} are along "
            f"{np.round(axes[0], 4).tolist()}, not a world axis (x, y or z)"
        )
    plane = [("y", "z", "rx"), ("x", "z", "ry"), ("x", "y", "rz")][normal]
    return plane if mj.nv >= 3 else plane[:2]


@functools.lru_cache(maxsize=None)
def resolve_spec(
    source: str,
    site: str = "handle",
    task: str = "spatial",
    q0: tuple[float, ...] = (),
    links: tuple[str, ...] = (),
    payload: float = 0.0,
) -> ModelSpec:
    """Check a user's arm and its ``[model]`` table; the :class:`ModelSpec` it implies.

    Raises ConfigError (one line, naming the file or key) before anything is traced."""
    if task not in TASKS:
        raise ConfigError(f"model.task = {task!r}: expected one of {list(TASKS)}")
    if not payload >= 0:
        raise ConfigError(f"model.payload = {payload!r}: expected a mass >= 0 kg")
    source = str(pathlib.Path(source).expanduser().resolve())
    mj = compile_model(source, site, float(payload))
    if mj.njnt == 0 or np.any(mj.jnt_type != mujoco.mjtJoint.mjJNT_HINGE):
        raise ConfigError(f"sim.model = {source!r}: vacjax's arms have hinge joints only")
    for b in links:
        if mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, b) < 0:
            raise ConfigError(f"model.links: no body {b!r} in {source!r} (a body no joint "
                              f"moves is fused into its parent)")
    if q0 and len(q0) != mj.nq:
        raise ConfigError(
            f"model.q0 = {list(q0)!r}: expected {mj.nq} joint angles for {source!r}"
        )
    if task == "planar":
        axes = _planar_axes(mj, source)
    else:
        if mj.nv < 6:
            raise ConfigError(
                f"model.task = 'spatial': {source!r} has {mj.nv} joints; a 6-D task needs >= 6"
            )
        axes = ("x", "y", "z", "rx", "ry", "rz")
    return ModelSpec(
        name=pathlib.Path(source).stem,
        axes=axes,
        rotational=tuple(a.startswith("r") for a in axes),
        q0=tuple(float(v) for v in q0) if q0 else _default_q0(mj),
        dynamics="inverse" if len(axes) == mj.nv else "operational",
        description=f"user model {source} ({task}, {mj.nv} joints)",
        source=source,
        site=site,
        links=tuple(links),
        payload=float(payload),
    )


def _digest(path: pathlib.Path) -> str:
    """sha256 of a file, or of a folder's files (a ROS 2 bag) in name order."""
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        if path.is_dir():
            h.update(str(f.relative_to(path)).encode() + b"\0")
        h.update(f.read_bytes())
    return h.hexdigest()


def input_files(spec: ModelSpec, force_file: str = "") -> dict:
    """What a result was computed from besides the config: the model file (a user's, or the
    shipped MJCF) and a recorded force file, each with its resolved path and sha256 (None for a
    built-in force profile)."""
    model = pathlib.Path(spec.source) if spec.source else model_path(spec.name)
    out = {"model": {"path": str(model.resolve()), "sha256": _digest(model)}, "force": None}
    if force_file:
        f = pathlib.Path(force_file).expanduser().resolve()
        out["force"] = {"path": str(f), "sha256": _digest(f) if f.exists() else None}
    return out


# Bounds a user does not have to guess (eq. 31's δ_H, δ_S, δ_G): measured on the arm itself.
DESIGN_ERROR = 0.5  # ±50 % on every link: the shipped scenarios' design error (spatial.py)
N_POSTURES = 64
POSTURE_SPREAD = 0.3  # rad about the posture: the workspace a scenario's push covers
BOUND_MARGIN = 1.25


def _task_terms(m: mujoco.MjModel, d: mujoco.MjData, spec: ModelSpec, q, qd, Jdq):
    """(H_w, G_w, S_w) at (q, q̇) of one MuJoCo C model, as dynamics.task_dynamics forms them."""
    d.qpos[:], d.qvel[:] = q, 0.0
    mujoco.mj_forward(m, d)
    H = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, H)
    G = d.qfrc_bias.copy()
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, m.site(spec.site).id)
    J = np.vstack([jp, jr])[list(spec.rows)]
    d.qvel[:] = qd
    mujoco.mj_forward(m, d)
    Cqd = d.qfrc_bias - G
    if spec.dynamics == "inverse":
        Jp = np.linalg.pinv(J)
        Hw = Jp.T @ H @ Jp
        return Hw, Jp.T @ G, Jp.T @ Cqd - Hw @ Jdq
    Hinv = np.linalg.inv(H)
    Hw = np.linalg.inv(J @ Hinv @ J.T)
    return Hw, Hw @ (J @ Hinv @ G), Hw @ (J @ Hinv @ Cqd - Jdq)


def size_bounds(spec: ModelSpec, true_masses, model_masses, xdot_max, q0=None,
                seed: int = 0) -> dict:
    """δ_H, δ_S, δ_G per task axis for the configured model error, measured on the arm.

    Over ``N_POSTURES`` postures within ±``POSTURE_SPREAD`` rad of the posture, with q̇ = J⁺ ẋ
    at the admittance's top speed (random signs per axis): δ_H,i = max Σ_j |ΔH_w,ij| over the
    axes of the same kind (translational / rotational: eq. 31 per axis covers the row's cross
    terms at similar |ẍ_s,j|), δ_G,i = max |ΔG_w,i|, δ_S,i = max |ΔS_w,i|, each × BOUND_MARGIN;
    Δ = believed − true task terms. The error: the configured believed/true masses, or, where
    they agree (an exact model), ±DESIGN_ERROR on every link (random corners), what the shipped
    scenarios' bounds are sized for. Returns the bounds and what they were sized for."""
    from vacjax.plant.models import link_bodies

    mj = load_mj_model(spec)
    links = link_bodies(mj, spec.links)
    nominal = mj.body_mass[links].copy()
    true = np.asarray(true_masses if len(true_masses) else nominal, float)
    believed = np.asarray(model_masses if len(model_masses) else true, float)
    rng = np.random.default_rng(seed)
    design = bool(np.allclose(believed, true, rtol=1e-9))
    q0 = np.asarray(spec.q0 if q0 is None or not len(q0) else q0, float)

    def scaled(scale):
        m = mj.__copy__()
        m.body_mass[links] = nominal * scale
        m.body_inertia[links] = mj.body_inertia[links] * scale[:, None]
        return m

    m_true = scaled(true / nominal)
    d_true, d_model = mujoco.MjData(m_true), None
    fixed_model = None if design else scaled(believed / nominal)
    n = spec.n
    kind = np.asarray(spec.rotational)
    same = kind[:, None] == kind[None, :]
    dH, dG, dS = np.zeros(n), np.zeros(n), np.zeros(n)
    for k in range(N_POSTURES):
        q = q0 if k == 0 else q0 + rng.uniform(-POSTURE_SPREAD, POSTURE_SPREAD, q0.shape)
        m_model = fixed_model if not design else scaled(
            true / nominal * (1 + DESIGN_ERROR * rng.choice([-1.0, 1.0], len(links))))
        d_model = mujoco.MjData(m_model)
        # q̇ at the top speed, and J̇ q̇ by a central difference (mass-independent)
        d_true.qpos[:] = q
        mujoco.mj_forward(m_true, d_true)
        jp, jr = np.zeros((3, mj.nv)), np.zeros((3, mj.nv))
        mujoco.mj_jacSite(m_true, d_true, jp, jr, mj.site(spec.site).id)
        J = np.vstack([jp, jr])[list(spec.rows)]
        xd = np.asarray(xdot_max, float) * rng.choice([-1.0, 1.0], n)
        qd = np.linalg.pinv(J) @ xd
        eps = 1e-6
        Js = []
        for sgn in (1.0, -1.0):
            d_true.qpos[:] = q + sgn * eps * qd
            mujoco.mj_kinematics(m_true, d_true)
            mujoco.mj_comPos(m_true, d_true)
            mujoco.mj_jacSite(m_true, d_true, jp, jr, mj.site(spec.site).id)
            Js.append(np.vstack([jp, jr])[list(spec.rows)])
        Jdq = (Js[0] - Js[1]) / (2 * eps) @ qd
        Ht, Gt, St = _task_terms(m_true, d_true, spec, q, qd, Jdq)
        Hm, Gm, Sm = _task_terms(m_model, d_model, spec, q, qd, Jdq)
        dH = np.maximum(dH, np.where(same, np.abs(Hm - Ht), 0.0).sum(axis=1))
        dG = np.maximum(dG, np.abs(Gm - Gt))
        dS = np.maximum(dS, np.abs(Sm - St))
    r = lambda v: tuple(float(f"{x * BOUND_MARGIN:.3g}") for x in v)
    return {
        "delta_H": r(dH), "delta_S": r(dS), "delta_G": r(dG),
        "sized_for": (f"±{DESIGN_ERROR:.0%} on every link (the configured model is exact)"
                      if design else "the configured believed/true link masses"),
        "postures": f"{N_POSTURES} within ±{POSTURE_SPREAD} rad of "
                    f"{[round(float(x), 4) for x in q0]}",
        "margin": BOUND_MARGIN,
    }


_said: set[str] = set()


def say(line: str) -> None:
    """A note on stderr, once per process (a sweep resolves one config per cell)."""
    if line not in _said:
        _said.add(line)
        print(f"vacjax: {line}", file=sys.stderr)


_bounds_cache = functools.lru_cache(maxsize=256)(
    lambda spec, true, model, xdot, q0: size_bounds(spec, true, model, xdot, q0))

BOUND_KEYS = ("controller.delta_H", "controller.delta_S", "controller.delta_G")


def fit_config(values: dict, flat, scenario_values, spec: ModelSpec, facts,
               user_keys=None) -> dict:
    """Fit a configuration written for a shipped arm (a scenario's) to a user's arm, in place;
    what was chosen, for summary.json.

    What the user set is kept: ``user_keys`` (``--set``, ``--config``, Python overrides), or,
    where they are not known (None), the keys whose value differs from the scenario's. From the scenario: ``sim.q0`` gives way to the file's posture (its
    ``home`` keyframe, else first keyframe, else qpos0; ``model.q0`` wins) when it has the wrong
    length or the file has a keyframe; the shipped arm's link masses become their believed/true
    ratio on the arm's own masses (or are dropped if the link count differs); the file's joint
    damping and frictionloss become the true plant's friction; δ_H, δ_S, δ_G are measured on the
    arm (:func:`size_bounds`)."""
    report = load_report(spec.source, spec.site, spec.payload)
    name = pathlib.Path(spec.source).name
    for line in report.lines():
        say(line)

    def user_set(key):
        if user_keys is not None:
            return key in user_keys
        return key in flat and (key not in scenario_values
                                or not _same(flat[key], scenario_values[key]))

    chosen: dict = {}
    q = values["sim.q0"]
    if q and not user_set("sim.q0") and (len(q) != facts.nq or report.keyframes):
        values["sim.q0"] = ()
        where = ("model.q0" if values.get("model.q0") else
                 "the file's 'home' keyframe" if "home" in report.keyframes else
                 "the file's first keyframe" if report.keyframes else "the file's qpos0")
        chosen["sim.q0"] = f"the scenario's {list(q)} replaced by {where}: {list(spec.q0)}"
    tm, mm = values["plant.true_masses"], values["plant.model_masses"]
    if (tm or mm) and not (user_set("plant.true_masses") or user_set("plant.model_masses")):
        if tm and mm and len(tm) == len(mm) == facts.n_links:
            nominal = np.asarray(facts.nominal_masses)
            ratio = np.asarray(mm) / np.asarray(tm)
            values["plant.true_masses"] = tuple(float(x) for x in nominal)
            values["plant.model_masses"] = tuple(float(x) for x in nominal * ratio)
            chosen["plant.masses"] = (f"the scenario's believed/true ratio "
                                      f"{[round(float(r), 4) for r in ratio]} on the arm's masses")
        else:
            values["plant.true_masses"] = values["plant.model_masses"] = ()
            chosen["plant.masses"] = "the scenario's link masses (another arm's) dropped: exact"
    for key, attr in (("plant.friction_viscous", "damping"),
                      ("plant.friction_coulomb", "frictionloss")):
        v = getattr(report, attr)
        if not values[key] and not user_set(key) and any(v):
            values[key] = tuple(v)
            chosen[key] = f"the file's joint {attr} {list(v)}"
    # the configured error at plant.mass_error_scale = 1: the bounds are the controller's
    # design, fixed while a sweep scales the error (they do not follow the knob they test)
    true = np.asarray(values["plant.true_masses"] or facts.nominal_masses, float)
    model = np.asarray(values["plant.model_masses"] or true, float)
    b = _bounds_cache(spec, tuple(true), tuple(model), tuple(values["admittance.xdot_max"]),
                      tuple(values["sim.q0"] or spec.q0))
    kept = []
    for key in BOUND_KEYS:
        keep_t, keep_r = user_set(key), user_set(f"{key}_rot")
        kept += [k for k, keep in ((key, keep_t), (f"{key}_rot", keep_r)) if keep]
        values[key] = tuple(old if (keep_r if r else keep_t) else new for old, new, r in
                            zip(values[key], b[key.split(".")[1]], spec.rotational))
    chosen["bounds"] = {**{k.split(".")[1]: list(values[k]) for k in BOUND_KEYS},
                        "measured": {k: list(b[k]) for k in ("delta_H", "delta_S", "delta_G")},
                        "sized_for": b["sized_for"], "postures": b["postures"],
                        "margin": b["margin"],
                        "kept_from_config": kept}
    for k, v in chosen.items():
        if k != "bounds":
            say(f"arm {name}: {k}: {v}")
    say(f"arm {name}: δ_H, δ_S, δ_G measured on the arm for {b['sized_for']}: "
        f"{b['delta_H']}, {b['delta_S']}, {b['delta_G']}"
        + (f" (kept from the config: {', '.join(chosen['bounds']['kept_from_config'])})"
           if chosen["bounds"]["kept_from_config"] else ""))
    return {"file": spec.source, "load": report.lines(), "chosen": chosen}


def _same(a, b) -> bool:
    norm = lambda v: tuple(v) if isinstance(v, (list, tuple)) else v
    return norm(a) == norm(b)
