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
"""

from __future__ import annotations

import functools
import hashlib
import pathlib

import mujoco
import numpy as np

from vacjax.plant.models import ModelSpec, compile_model, is_path, model_path  # noqa: F401
from vacjax.errors import ConfigError

TASKS = ("planar", "spatial")
PARALLEL_TOL = 1e-6  # |a × b| of unit joint axes below which they count as parallel


def _default_q0(mj: mujoco.MjModel) -> tuple[float, ...]:
    q = mj.key_qpos[0] if mj.nkey > 0 else mj.qpos0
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
            raise ConfigError(f"model.links: no body {b!r} in {source!r}")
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
