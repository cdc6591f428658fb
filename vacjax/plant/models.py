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


def _first_line(e: Exception) -> str:
    return " ".join(str(e).split())[:200]


@functools.lru_cache(maxsize=None)
def compile_model(source: str, site: str, payload: float) -> mujoco.MjModel:
    """Compile ``source`` (MJCF or URDF) with contacts off, the task site present (added at the
    origin of the body of that name if the file has no such site) and the payload attached.

    Raises ConfigError naming the file for a missing file, a compile error or a missing site."""
    path = pathlib.Path(source)
    if not path.is_file():
        raise ConfigError(f"sim.model = {source!r}: file not found")
    try:
        spec = mujoco.MjSpec.from_file(str(path))
        if path.suffix.lower() == ".urdf":
            # MuJoCo fuses a URDF's fixed links away by default; keep them, so a tool link
            # (the usual task frame) can be named as model.site.
            spec.compiler.fusestatic = False
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
        mj = spec.compile()
    except Exception as e:  # mujoco raises ValueError for parse and compile errors
        raise ConfigError(f"sim.model = {source!r}: does not compile ({_first_line(e)})") from None
    if mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, site) < 0:
        body = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, site)
        if body < 0:
            raise ConfigError(
                f"model.site = {site!r}: no site or body of that name in {source!r}"
            )
        spec.body(site).add_site(name=site, pos=[0.0, 0.0, 0.0])
        mj = spec.compile()
    if payload > 0:
        sid = mj.site(site).id
        parent = mj.body(int(mj.site_bodyid[sid])).name
        b = spec.body(parent).add_body(
            name=PAYLOAD_BODY, pos=mj.site_pos[sid].tolist(), quat=mj.site_quat[sid].tolist()
        )
        b.explicitinertial = True
        b.mass = float(payload)
        b.inertia = [_PAYLOAD_INERTIA] * 3
        mj = spec.compile()
    return mj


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
    limits = np.zeros(m.nv)
    for a in range(m.nu):
        dof = m.jnt_dofadr[m.actuator_trnid[a, 0]]
        limits[dof] = float(m.actuator_ctrlrange[a, 1]) * abs(float(m.actuator_gear[a, 0]))
    return limits
