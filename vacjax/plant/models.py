"""The robot models vacjax ships, and the task-space facts the controller needs about each.

The MJCF files live in ``models/`` at the project root and are written by ``models/generate.py``
from the project's own copy of the Gen3 parameters (``vacjax/data/gen3.json``). This module holds
the few facts that are not in the MJCF: which rows of the handle Jacobian form the task space,
which of those rows are rotational (their gains are in N·m and kg·m², SPEC §2), the default
initial posture, and which Cartesian-dynamics form the controller uses.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib

import mujoco
import numpy as np

from vacjax.errors import ConfigError

MODELS_DIR = pathlib.Path(__file__).resolve().parents[2] / "models"
# Installed (non-editable) packages carry the MJCF inside the package.
_PACKAGED_MODELS_DIR = pathlib.Path(__file__).resolve().parents[1] / "data" / "models"

# Rows of the stacked (jacp; jacr) 6 x nv site Jacobian, by name.
ROW_INDEX = {"x": 0, "y": 1, "z": 2, "rx": 3, "ry": 4, "rz": 5}


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """Task-space description of one shipped model.

    Attributes:
      name: model name, also the MJCF file stem.
      axes: task-space axis names, in order; each is a row of the handle Jacobian (ROW_INDEX).
      rotational: per axis, True for an orientation row (units rad, N·m, kg·m²).
      q0: default initial joint angles (rad), away from the singular configuration.
      dynamics: 'inverse' (square J: H_w = J#ᵀ H J#, SPEC §2) or 'operational'
        (redundant arm: Λ = (J H⁻¹ Jᵀ)⁻¹).
      description: one line for listings.
    """

    name: str
    axes: tuple[str, ...]
    rotational: tuple[bool, ...]
    q0: tuple[float, ...]
    dynamics: str
    description: str
    # A user's own arm (``sim.model`` a path, the ``[model]`` table); shipped models keep the
    # defaults, so their specs (and every Setup hash) are what they were.
    source: str = ""  # MJCF or URDF file; "" for a shipped model (models/<name>.xml)
    site: str = "handle"  # the task site (handle) the human holds
    links: tuple[str, ...] = ()  # body names whose masses vary; () = every body with a joint
    payload: float = 0.0  # kg, point mass welded at the site (part of the plant, not a link)

    @property
    def n(self) -> int:
        return len(self.axes)

    @property
    def rows(self) -> tuple[int, ...]:
        return tuple(ROW_INDEX[a] for a in self.axes)

    @property
    def translational(self) -> tuple[bool, ...]:
        return tuple(not r for r in self.rotational)


MODEL_SPECS: dict[str, ModelSpec] = {
    "planar2": ModelSpec(
        name="planar2",
        axes=("x", "z"),
        rotational=(False, False),
        q0=(0.6, 1.4),
        dynamics="inverse",
        description="2-link arm in the vertical x-z plane (paper Sec. 3.1-3.2, Figs. 1-3)",
    ),
    "gen3_planar3": ModelSpec(
        name="gen3_planar3",
        axes=("x", "y", "rz"),
        rotational=(False, False, True),
        q0=(0.0, 1.6, 0.8),
        dynamics="inverse",
        description="Kinova Gen3 as a planar 3-DoF arm, joints 1, 4, 6 (paper Sec. 3.3, Fig. 4a)",
    ),
    "gen3": ModelSpec(
        name="gen3",
        axes=("x", "y", "z", "rx", "ry", "rz"),
        rotational=(False, False, False, True, True, True),
        q0=(0.0, 0.35, 0.0, 1.9, 0.0, 0.85, 1.5708),
        dynamics="operational",
        description="Kinova Gen3 7-DoF with FT-300 and handle, 6-D task space",
    ),
}


def model_path(name: str) -> pathlib.Path:
    """Path of a shipped model's MJCF file."""
    if name not in MODEL_SPECS:
        raise ValueError(
            f"sim.model = {name!r}: unknown model; expected one of {sorted(MODEL_SPECS)}"
        )
    for folder in (MODELS_DIR, _PACKAGED_MODELS_DIR):
        path = folder / f"{name}.xml"
        if path.exists():
            return path
    raise FileNotFoundError(f"MJCF for model {name!r} not found in {MODELS_DIR}")


SUFFIXES = (".xml", ".mjcf", ".urdf")
PAYLOAD_BODY = "vacjax_payload"
# A point mass still needs a positive-definite inertia for MuJoCo's compiler: 1 g·cm²-scale.
_PAYLOAD_INERTIA = 1e-7  # kg·m²


def is_path(model: str) -> bool:
    """Whether ``sim.model`` names a file rather than a shipped model."""
    return model.lower().endswith(SUFFIXES) or "/" in model


@dataclasses.dataclass(frozen=True)
class LoadReport:
    """What loading a user's arm file did and what vacjax reads from it (:func:`load_report`).

    Attributes:
      source: the file.
      base_link: the body the first chain joint hangs from (``world`` when it is the world).
      chain_joints: the hinge joints from the base to the site's body, in order (the arm).
      held: joints off that path (a gripper's fingers, …), removed: their bodies held rigid.
      skipped: what a dynamics-only load dropped (mesh geoms and assets, textures, …).
      removed: actuators, tendons, equality constraints and sensors that no longer apply.
      fused: static bodies fused into their parents (fixed links; keeps the chain path).
      limits, limit_sources: per chain joint, the torque limit (N·m, 0: none) and where it came
        from (``ctrlrange x gear``, ``forcerange``, ``actuatorfrcrange``, ``none``).
      servo: the file's actuators on the chain are servos (position/velocity), not motors.
      integrator, timestep: the file's (vacjax steps semi-implicit Euler at ``sim.dt``).
      damping, frictionloss, armature: per chain joint, as the file sets them.
    """

    source: str
    base_link: str
    chain_joints: tuple[str, ...]
    held: tuple[str, ...]
    skipped: tuple[str, ...]
    removed: tuple[str, ...]
    fused: int
    limits: tuple[float, ...]
    limit_sources: tuple[str, ...]
    servo: bool
    integrator: str
    timestep: float
    damping: tuple[float, ...]
    frictionloss: tuple[float, ...]
    armature: tuple[float, ...]
    keyframes: tuple[str, ...]

    def lines(self) -> list[str]:
        """The notes a user sees on load (stderr), one line each."""
        name = pathlib.Path(self.source).name
        out = []
        if self.skipped or self.removed or self.held or self.fused:
            parts = list(self.skipped) + list(self.removed)
            if self.held:
                parts.append(f"joints off the chain held rigid: {', '.join(self.held)}")
            if self.fused:
                parts.append(f"{self.fused} fixed link(s) fused into their parents")
            out.append(f"arm {name}: dynamics-only load: {'; '.join(parts)}")
        srcs = sorted(set(self.limit_sources))
        lim = ", ".join(f"{v:g}" for v in self.limits)
        out.append(f"arm {name}: torque limits [{lim}] N·m from {' / '.join(srcs)}")
        if self.servo:
            out.append(f"arm {name}: warning: the file's actuators are servos (position/velocity "
                       "control); vacjax applies joint torques, their ctrlrange is not a torque "
                       "limit (the limits above come from forcerange)")
        ignored = []
        if self.integrator != "Euler":
            ignored.append(f"integrator {self.integrator} (vacjax steps semi-implicit Euler)")
        ignored.append(f"timestep {self.timestep:g} s (sim.dt is used)")
        if any(self.armature):
            ignored.append(f"armature {[round(a, 6) for a in self.armature]} kg·m²")
        used = []
        if any(self.damping):
            used.append("joint damping → plant.friction_viscous")
        if any(self.frictionloss):
            used.append("frictionloss → plant.friction_coulomb")
        text = f"arm {name}: ignored: {'; '.join(ignored)}"
        if used:
            text += f"; used (unless set): {', '.join(used)} (the true plant's friction)"
        out.append(text)
        return out


def _first_line(e: Exception) -> str:
    return " ".join(str(e).split())[:200]


_JOINT_KIND = {mujoco.mjtJoint.mjJNT_FREE: "free", mujoco.mjtJoint.mjJNT_BALL: "ball",
               mujoco.mjtJoint.mjJNT_SLIDE: "slide", mujoco.mjtJoint.mjJNT_HINGE: "hinge"}


def _strip_assets(spec: mujoco.MjSpec, path: pathlib.Path) -> tuple[str, ...]:
    """Delete what a dynamics-only load does not need and may not find (mesh geoms and assets,
    texture, heightfield and skin files); keep a body's meshes only where its inertia comes
    from them and their files are present. Raises ConfigError for a body whose only mass is in
    meshes that are absent."""
    folder = path.parent / (spec.meshdir or "")
    meshes = {m.name: m for m in spec.meshes}
    present = lambda m: not m.file.startswith("package://") and (folder / m.file).is_file()
    keep = set()
    # inertiafromgeom="true": every body's inertia comes from its geoms, <inertial> or not
    from_geoms = spec.compiler.inertiafromgeom == mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_TRUE
    for body in spec.bodies:
        if body.name == "world" or (body.explicitinertial and not from_geoms):
            continue
        geoms = list(body.geoms)
        mesh = [g for g in geoms if g.type == mujoco.mjtGeom.mjGEOM_MESH]
        if mesh and (len(mesh) == len(geoms) or from_geoms) and (body.joints or body.bodies):
            absent = [g.meshname for g in mesh if g.meshname in meshes
                      and not present(meshes[g.meshname])]
            if absent:
                why, fix = (("compiler inertiafromgeom='true'", "set inertiafromgeom='auto'")
                            if from_geoms else ("no <inertial>", "give the body an <inertial>"))
                raise ConfigError(
                    f"sim.model = {str(path)!r}: body {body.name!r} has {why} and its mass "
                    f"would come from mesh {absent[0]!r}, whose file is absent "
                    f"({meshes[absent[0]].file}); {fix}")
            keep.update(g.meshname for g in mesh)
    n_geom = 0
    for g in list(spec.geoms):
        if g.type == mujoco.mjtGeom.mjGEOM_MESH and g.meshname not in keep:
            spec.delete(g)
            n_geom += 1
    n_mesh = 0
    for m in list(spec.meshes):
        if m.name not in keep:
            spec.delete(m)
            n_mesh += 1
    skipped = []
    if n_geom or n_mesh:
        skipped.append(f"{n_geom} mesh geom(s) (visual/collision) and {n_mesh} mesh asset(s)")
    n_tex = 0
    for t in list(spec.textures):
        if t.file or any(t.cubefiles):
            spec.delete(t)
            n_tex += 1
    if n_tex:
        for mat in spec.materials:
            mat.textures = [""] * len(mat.textures)
        skipped.append(f"{n_tex} texture(s)")
    for kind in ("hfields", "skins"):
        items = [x for x in getattr(spec, kind) if getattr(x, "file", "")]
        for x in items:
            spec.delete(x)
        if items:
            skipped.append(f"{len(items)} {kind[:-1]}(s)")
    return tuple(skipped)


def _compile(spec: mujoco.MjSpec, source: str) -> mujoco.MjModel:
    try:
        return spec.compile()
    except Exception as e:  # mujoco raises ValueError for compile errors
        raise ConfigError(f"sim.model = {source!r}: does not compile ({_first_line(e)})") from None


@functools.lru_cache(maxsize=None)
def _load(source: str, site: str, payload: float) -> tuple[mujoco.MjModel, LoadReport]:
    path = pathlib.Path(source)
    if not path.is_file():
        raise ConfigError(f"sim.model = {source!r}: file not found")
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except Exception as e:  # mujoco raises ValueError for parse errors
        raise ConfigError(f"sim.model = {source!r}: does not parse ({_first_line(e)})") from None
    skipped = _strip_assets(spec, path)
    integrator = mujoco.mjtIntegrator(spec.option.integrator).name.removeprefix("mjINT_")
    integrator = {"EULER": "Euler", "RK4": "RK4", "IMPLICIT": "implicit",
                  "IMPLICITFAST": "implicitfast"}.get(integrator, integrator)
    timestep = float(spec.option.timestep)
    # vacjax integrates the plant itself; MJX does not implement the implicit integrators and
    # would refuse the file's at trace time, so the dynamics copy uses Euler.
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    spec.compiler.fusestatic = False
    mj0 = _compile(spec, source)

    # the task site (a body name: a site at its origin — URDFs have no sites)
    sid = mujoco.mj_name2id(mj0, mujoco.mjtObj.mjOBJ_SITE, site)
    if sid >= 0:
        site_body = int(mj0.site_bodyid[sid])
    else:
        site_body = mujoco.mj_name2id(mj0, mujoco.mjtObj.mjOBJ_BODY, site)
        if site_body < 0:
            sites = [mj0.site(i).name for i in range(mj0.nsite) if mj0.site(i).name]
            bodies = [mj0.body(i).name for i in range(1, mj0.nbody) if mj0.body(i).name]
            raise ConfigError(
                f"model.site = {site!r}: no site or body of that name in {source!r} "
                f"(sites: {', '.join(sites) if sites else 'none'}; bodies: "
                f"{', '.join(bodies[-4:])}{' …' if len(bodies) > 4 else ''})")
    path_bodies = []  # world → site body
    b = site_body
    while b != 0:
        path_bodies.append(b)
        b = int(mj0.body_parentid[b])
    path_bodies.reverse()
    chain = [j for b in path_bodies for j in range(mj0.body_jntadr[b],
                                                     mj0.body_jntadr[b] + mj0.body_jntnum[b])]
    jname = lambda j: mj0.joint(j).name or f"joint {j}"
    for j in chain:
        kind = _JOINT_KIND.get(mujoco.mjtJoint(mj0.jnt_type[j]), "?")
        if kind != "hinge":
            raise ConfigError(
                f"sim.model = {source!r}: {kind} joint {jname(j)!r} on the chain to "
                f"{site!r}; vacjax's arms are fixed-base chains of hinge joints")
    if not chain:
        raise ConfigError(
            f"model.site = {site!r}: on body {mj0.body(site_body).name!r} of {source!r}, "
            f"which no joint moves (not on the arm's chain)")
    first = int(mj0.jnt_bodyid[chain[0]])
    base_body = int(mj0.body_parentid[first])
    held_ids = [j for j in range(mj0.njnt) if j not in chain]
    # bodies rigid with the chain once the off-chain joints are held: no held joint above them
    moved_by_held = np.zeros(mj0.nbody, bool)
    for b in range(1, mj0.nbody):
        moved_by_held[b] = moved_by_held[mj0.body_parentid[b]] or any(
            j in held_ids for j in range(mj0.body_jntadr[b], mj0.body_jntadr[b]
                                         + mj0.body_jntnum[b]))
    for e in range(mj0.neq):
        if not mj0.eq_active0[e]:
            continue
        t = mujoco.mjtEq(mj0.eq_type[e])
        o1, o2 = int(mj0.eq_obj1id[e]), int(mj0.eq_obj2id[e])
        ename = mj0.eq(e).name or f"equality {e}"
        if t in (mujoco.mjtEq.mjEQ_CONNECT, mujoco.mjtEq.mjEQ_WELD) and not (
                moved_by_held[o1] or moved_by_held[o2]):
            raise ConfigError(
                f"sim.model = {source!r}: closed loop: {ename!r} ties body "
                f"{mj0.body(o1).name!r} to {mj0.body(o2).name!r}; vacjax's arms are open "
                f"serial chains")
        if t == mujoco.mjtEq.mjEQ_JOINT and (o1 in chain or o2 in chain):
            raise ConfigError(
                f"sim.model = {source!r}: {ename!r} couples chain joint "
                f"{jname(o1 if o1 in chain else o2)!r}; vacjax's chain joints are independent")

    # the edit: off-chain joints held, what referred to them removed, keyframes on the chain
    chain_names = {mj0.joint(j).name for j in chain}
    removed = []
    # the spec lists joints in the compiled order (depth-first over bodies, then in body order)
    spec_joints = list(spec.joints)
    assert [j.name for j in spec_joints] == [mj0.joint(j).name for j in range(mj0.njnt)]
    held = tuple(jname(j) for j in held_ids)
    for j in held_ids:
        spec.delete(spec_joints[j])
    acts = [a for a in spec.actuators
            if not (a.trntype == mujoco.mjtTrn.mjTRN_JOINT and a.target in chain_names)]
    gone = []
    for kind, items in (("actuator", acts), ("tendon", list(spec.tendons)),
                        ("equality constraint", list(spec.equalities)),
                        ("sensor", list(spec.sensors)), ("contact pair", list(spec.pairs)),
                        ("contact exclude", list(spec.excludes))):
        for x in items:
            spec.delete(x)
        if items and kind not in ("sensor", "contact pair", "contact exclude"):
            gone.append(f"{len(items)} {kind}(s)")
    if gone:
        removed.append(f"removed with the held joints: {', '.join(gone)}")
    keys = []
    for k in range(mj0.nkey):
        q = [float(mj0.key_qpos[k, mj0.jnt_qposadr[j]]) for j in chain]
        keys.append((mj0.key(k).name, q))
    for key in list(spec.keys):
        spec.delete(key)
    for name, q in keys:
        spec.add_key(name=name, qpos=q)
    if sid < 0:
        spec.body(mj0.body(site_body).name).add_site(name=site, pos=[0.0, 0.0, 0.0])
    try:
        fused = int(spec.fuse_static())
    except Exception as e:
        raise ConfigError(f"sim.model = {source!r}: does not compile ({_first_line(e)})") from None
    mj = _compile(spec, source)
    if payload > 0:
        sid = mj.site(site).id
        parent = mj.body(int(mj.site_bodyid[sid])).name
        b = spec.body(parent).add_body(
            name=PAYLOAD_BODY, pos=mj.site_pos[sid].tolist(), quat=mj.site_quat[sid].tolist()
        )
        b.explicitinertial = True
        b.mass = float(payload)
        b.inertia = [_PAYLOAD_INERTIA] * 3
        mj = _compile(spec, source)
    limits, sources, servo = _limit_sources(mj, source)
    dofs = [int(mj.jnt_dofadr[j]) for j in range(mj.njnt)]
    report = LoadReport(
        source=source,
        base_link=mj0.body(base_body).name or "world",
        chain_joints=tuple(mj.joint(j).name for j in range(mj.njnt)),
        held=held, skipped=skipped, removed=tuple(removed), fused=fused,
        limits=tuple(float(v) for v in limits), limit_sources=tuple(sources), servo=servo,
        integrator=integrator, timestep=timestep,
        damping=tuple(float(mj.dof_damping[d]) for d in dofs),
        frictionloss=tuple(float(mj.dof_frictionloss[d]) for d in dofs),
        armature=tuple(float(mj.dof_armature[d]) for d in dofs),
        keyframes=tuple(mj.key(k).name for k in range(mj.nkey)),
    )
    return mj, report


def compile_model(source: str, site: str, payload: float) -> mujoco.MjModel:
    """Compile ``source`` (MJCF or URDF) for vacjax's dynamics: meshes that only draw or collide
    skipped, the chain from the base to the task site's body kept and every other joint held,
    fixed links fused (so a URDF stays a serial chain), contacts off, Euler, the task site
    present (added at the origin of the body of that name if the file has no such site) and the
    payload attached. What it did is in :func:`load_report`.

    Raises ConfigError naming the file for a missing, unparsable or uncompilable file, a missing
    site, a site no joint moves, a free, ball or slide joint or a closed loop on the chain, a
    body whose mass is only in absent meshes, and a torque limit ≤ 0."""
    return _load(source, site, payload)[0]


def load_report(source: str, site: str, payload: float = 0.0) -> LoadReport:
    """What loading ``source`` did (:class:`LoadReport`)."""
    return _load(source, site, payload)[1]


def spec_of(model: "str | ModelSpec") -> ModelSpec:
    """The spec of a shipped model's name, or ``model`` itself when it is a spec."""
    if isinstance(model, ModelSpec):
        return model
    if model not in MODEL_SPECS:
        raise ValueError(
            f"sim.model = {model!r}: unknown model; expected one of {sorted(MODEL_SPECS)}"
        )
    return MODEL_SPECS[model]


@functools.lru_cache(maxsize=None)
def load_mj_model(model: "str | ModelSpec") -> mujoco.MjModel:
    """The compiled MuJoCo C model of a shipped name or a spec (cached; treat as read-only).
    A user's arm (``spec.source``) is compiled by :mod:`vacjax.plant.own` (MJCF or URDF,
    payload added)."""
    spec = spec_of(model)
    if spec.source:
        return compile_model(spec.source, spec.site, spec.payload)
    return mujoco.MjModel.from_xml_path(str(model_path(spec.name)))


def link_bodies(mj_model: mujoco.MjModel, names: tuple[str, ...] = ()) -> np.ndarray:
    """Ids of the 'links' whose masses vary: the named bodies, or (``names`` empty) the moving
    bodies (bodies carrying a joint)."""
    if names:
        return np.array([mj_model.body(b).id for b in names], dtype=int)
    return np.nonzero(mj_model.body_jntnum > 0)[0]


@dataclasses.dataclass(frozen=True)
class ModelFacts:
    """What a model implies for a configuration, resolved once (:func:`facts`) and carried
    forward by the config, assembly and randomisation instead of being looked up again.

    Attributes:
      spec: the task-space description (shipped or a user's arm).
      nq, nv: joint counts.
      link_bodies: (n_links,) body ids whose masses vary.
      nominal_masses: (n_links,) kg, as compiled (lumped by fusestatic for gen3_planar3).
      torque_limits: (nv,) N·m from the actuators' ctrlrange (0: no actuator limit).
    """

    spec: ModelSpec
    nq: int
    nv: int
    link_bodies: tuple[int, ...]
    nominal_masses: tuple[float, ...]
    torque_limits: tuple[float, ...]

    @property
    def n(self) -> int:
        return self.spec.n

    @property
    def n_links(self) -> int:
        return len(self.link_bodies)

    @property
    def q0(self) -> tuple[float, ...]:
        return self.spec.q0

    @property
    def translational(self) -> tuple[bool, ...]:
        return self.spec.translational


@functools.lru_cache(maxsize=None)
def facts(model: "str | ModelSpec") -> ModelFacts:
    """The resolved :class:`ModelFacts` of a shipped name or a spec (cached per model)."""
    spec = spec_of(model)
    m = load_mj_model(spec)
    links = link_bodies(m, spec.links)
    return ModelFacts(
        spec=spec,
        nq=int(m.nq),
        nv=int(m.nv),
        link_bodies=tuple(int(b) for b in links),
        nominal_masses=tuple(float(x) for x in m.body_mass[links]),
        torque_limits=tuple(float(x) for x in _torque_limits(m)),
    )


def nominal_link_masses(model: "str | ModelSpec") -> np.ndarray:
    """Masses (kg) of the links as compiled (lumped by fusestatic for gen3_planar3)."""
    return np.array(facts(model).nominal_masses, dtype=float)


def torque_limits(model: "str | ModelSpec") -> np.ndarray:
    """Actuator torque limits (N·m) per joint, from the actuators' ctrlrange."""
    return np.array(facts(model).torque_limits, dtype=float)


def _torque_limits(m: mujoco.MjModel) -> np.ndarray:
    return _limit_sources(m, "")[0]


def _limit(lo: float, hi: float, scale: float) -> float:
    return min(-lo, hi) * scale


def _limit_sources(m: mujoco.MjModel, source: str) -> tuple[np.ndarray, list[str], bool]:
    """Per dof: the joint torque limit (N·m; 0 = none) and where it came from — a motor's
    ``ctrlrange × gear``, else the actuator's ``forcerange`` (× gear: it bounds the actuator's
    force), else the joint's ``actuatorfrcrange`` (where MuJoCo puts a URDF's ``effort``), else
    none — and whether the joint actuators are servos (a bias term: position/velocity
    actuators, whose ctrlrange is a position, not a torque). A range that does not straddle 0
    is a ConfigError (a limit ≤ 0)."""
    limits = np.zeros(m.nv)
    sources = ["none"] * m.nv
    servo = False
    seen = set()

    def check(lo, hi, what, a_or_j):
        if not (lo < 0.0 < hi):
            raise ConfigError(
                f"sim.model = {source!r}: {what} [{lo:g}, {hi:g}] of {a_or_j!r} gives a torque "
                f"limit <= 0; expected a range around 0")

    for a in range(m.nu):
        if m.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
            continue
        j = int(m.actuator_trnid[a, 0])
        dof = int(m.jnt_dofadr[j])
        gear = abs(float(m.actuator_gear[a, 0]))
        is_servo = m.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_NONE
        servo |= bool(is_servo)
        name = m.actuator(a).name or f"actuator {a}"
        if not is_servo and m.actuator_ctrllimited[a]:
            lo, hi = (float(v) for v in m.actuator_ctrlrange[a])
            check(lo, hi, "ctrlrange", name)
            limits[dof], sources[dof] = _limit(lo, hi, gear), "ctrlrange x gear"
        elif m.actuator_forcelimited[a]:
            lo, hi = (float(v) for v in m.actuator_forcerange[a])
            check(lo, hi, "forcerange", name)
            limits[dof], sources[dof] = _limit(lo, hi, gear), "forcerange"
        else:
            continue
        seen.add(dof)
    for j in range(m.njnt):
        dof = int(m.jnt_dofadr[j])
        if dof in seen or not m.jnt_actfrclimited[j]:
            continue
        lo, hi = (float(v) for v in m.jnt_actfrcrange[j])
        check(lo, hi, "actuatorfrcrange", m.joint(j).name or f"joint {j}")
        limits[dof], sources[dof] = _limit(lo, hi, 1.0), "actuatorfrcrange"
    return limits, sources, servo
