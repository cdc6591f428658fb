"""The plant: MJX rigid-body terms, per-instance link masses, and the Cartesian dynamics of SPEC §2.

Design (why this is fast and still exact):

* Kinematics, the handle Jacobian J and J̇q̇ do not depend on mass: they are computed **once per
  step** and shared by the plant and the controller's believed model — by MJX's general pipeline
  (``mjx.kinematics``, ``com_pos``, ``com_vel``; :func:`mjx_frames`), or, for the serial hinge
  chains every shipped arm is, by the same computation unrolled into scalar expressions
  (:mod:`vacjax.plant.chain`), which XLA:CPU runs several times faster under ``vmap``.
* Scaling a link's mass by s scales its inertia by s and keeps its centre of mass (SPEC §2), so the
  link's spatial inertia (``cinert``) scales by exactly s. The composite-rigid-body (``crb``) and
  Newton–Euler (``rne``) passes are linear in ``cinert`` and frame-invariant, so the true plant's
  and the believed model's H(q) and C q̇ + G come from the same frames with ``cinert`` scaled per
  instance — no batched ``mjx.Model``, no second ``mjx.forward``. ``mjx`` only ever reads the
  masses through ``cinert`` here (contacts and constraints are off), which tests/test_plant.py
  checks against MuJoCo C models compiled with the same masses.
* The plant advances with MuJoCo's semi-implicit Euler (q̇ ← q̇ + Δt q̈, q ← q + Δt q̇), the
  integrator of the MJCF, from q̈ = H⁻¹(τ + Jᵀ f_h − (C q̇ + G)).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# mujoco.mjx prints "Failed to import warp" on stdout when its optional GPU backend is absent;
# keep the CLI's output (and a user's piped results) clean.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from vacjax.plant import chain as chain_lib
from vacjax.plant import linalg
from vacjax.plant.linalg import matmul as mm
from vacjax.plant import models as _models
from vacjax.plant.models import ModelSpec


@dataclasses.dataclass(frozen=True, eq=False)
class Plant:
    """A shipped model ready for MJX, with the static facts the step needs.

    The MJX model is a constant of the traced program (shared by every instance); what varies per
    instance are the link-mass *scales* passed to :func:`dynamics_terms`.
    """

    spec: ModelSpec
    mjx_model: mjx.Model
    data0: mjx.Data
    site_id: int
    site_body: int
    link_bodies: np.ndarray  # (n_links,) body ids
    nominal_masses: np.ndarray  # (n_links,) kg
    torque_limits: np.ndarray  # (nv,) N·m
    jnt_range: np.ndarray  # (nv, 2) rad, NaN where unlimited in the real arm
    dtype: jnp.dtype
    body_dof_mask: np.ndarray  # (nbody, nv) 1 where dof j moves body b (ancestor-or-self)
    site_root: int  # root body of the handle's subtree (frame point of cdof)
    chain: chain_lib.Chain | None = None  # serial hinge chain: unrolled kinematics (chain.py)

    @property
    def nv(self) -> int:
        return int(self.mjx_model.nv)

    @property
    def n(self) -> int:
        return self.spec.n

    @property
    def n_links(self) -> int:
        return len(self.link_bodies)

    def body_scale(self, link_scale: jax.Array) -> jax.Array:
        """(..., n_links) link mass scales → (..., nbody) scales (1 for bodies that do not move).
        Built from static slices (no scatter: scatters are slow on XLA:CPU)."""
        one = jnp.ones(link_scale.shape[:-1] + (1,), dtype=link_scale.dtype)
        where = {int(b): i for i, b in enumerate(self.link_bodies)}
        cols = [
            link_scale[..., where[b] : where[b] + 1] if b in where else one
            for b in range(self.mjx_model.nbody)
        ]
        return jnp.concatenate(cols, axis=-1)

    def mass_scale(self, masses: jax.Array) -> jax.Array:
        """Link masses (kg) → scales relative to the compiled model."""
        return jnp.asarray(masses) / jnp.asarray(self.nominal_masses, dtype=self.dtype)


@functools.lru_cache(maxsize=None)
def _load_plant(spec: ModelSpec, x64: bool, kinematics: str) -> Plant:
    name = spec.name
    mj = _models.load_mj_model(spec)
    facts = _models.facts(spec)
    # Concrete arrays even when first called while tracing (they are cached across traces).
    # On this process's own first device: under multi-process jax.distributed, devices()[0]
    # belongs to process 0 and is not addressable from the others.
    device = jax.local_devices()[0]
    with jax.ensure_compile_time_eval():
        mx = mjx.put_model(mj, device=device)
        d0 = mjx.make_data(mx, device=device)
    site_id = int(mj.site(spec.site).id)
    jnt_range = np.full((mj.nv, 2), np.nan)
    for j in range(mj.njnt):
        lo, hi = mj.jnt_range[j]
        if hi > lo:
            jnt_range[mj.jnt_dofadr[j]] = (lo, hi)
    if np.any(mj.jnt_type != mujoco.mjtJoint.mjJNT_HINGE):
        raise ValueError(f"model {name!r}: vacjax's arms have hinge joints only")
    ancestors = np.zeros((mj.nbody, mj.nbody), bool)  # ancestors[b, a]: a is b or above it
    for b in range(mj.nbody):
        a = b
        while True:
            ancestors[b, a] = True
            if a == 0:
                break
            a = mj.body_parentid[a]
    body_dof_mask = ancestors[:, mj.dof_bodyid].astype(np.float64)
    return Plant(
        spec=spec,
        mjx_model=mx,
        data0=d0,
        site_id=site_id,
        site_body=int(mj.site_bodyid[site_id]),
        link_bodies=np.array(facts.link_bodies, dtype=int),
        nominal_masses=np.array(facts.nominal_masses, dtype=float),
        torque_limits=np.array(facts.torque_limits, dtype=float),
        jnt_range=jnt_range,
        dtype=jnp.float64 if x64 else jnp.float32,
        body_dof_mask=body_dof_mask,
        site_root=int(mj.body_rootid[mj.site_bodyid[site_id]]),
        chain=_chain(mj, site_id, name, kinematics),
    )


KINEMATICS = ("auto", "mjx", "chain")


def _chain(mj: mujoco.MjModel, site_id: int, name: str, kinematics: str) -> chain_lib.Chain | None:
    """The unrolled serial chain, unless ``kinematics`` (``plant.kinematics``) asks for MJX's
    general pipeline.

    ``auto``: the chain where the model is one. ``mjx``: always MJX. ``chain``: the chain, and
    an error for a model that is not one."""
    if kinematics not in KINEMATICS:
        raise ValueError(
            f"plant.kinematics = {kinematics!r}: expected one of {', '.join(map(repr, KINEMATICS))}"
        )
    chain = None if kinematics == "mjx" else chain_lib.from_model(mj, site_id)
    if kinematics == "chain" and chain is None:
        raise ValueError(
            f"plant.kinematics = 'chain': model {name!r} is not a serial hinge chain"
        )
    return chain


def load_plant(name: "str | ModelSpec", kinematics: str = "auto") -> Plant:
    """Load a shipped model by name (``planar2``, ``gen3_planar3``, ``gen3``) or a user's arm by
    its :class:`ModelSpec` for MJX, with the kinematics path ``kinematics`` (``auto`` | ``mjx`` |
    ``chain``, see :func:`_chain`).

    The dtype follows JAX's x64 flag at the time of the call (float32 by default; load inside
    ``jax.enable_x64(True)`` for float64).
    """
    return _load_plant(_models.spec_of(name), bool(jax.config.jax_enable_x64), kinematics)


class Kinematics(NamedTuple):
    """Mass-independent task-space kinematics of the handle at one state.

    x: (n,) task position (m; rad for rotational rows — ψ = yaw for the planar arm; for the
       spatial arm the rotational rows hold the orientation error log(R R_refᵀ), see
       :func:`task_position`).
    xdot: (n,) task velocity J q̇.
    J: (n, nv) task Jacobian (rows of jacp; jacr).
    Jdot_qdot: (n,) J̇ q̇.
    R: (3, 3) handle orientation (world from site).
    """

    x: jax.Array
    xdot: jax.Array
    J: jax.Array
    Jdot_qdot: jax.Array
    R: jax.Array


class JointDynamics(NamedTuple):
    """H(q): (nv, nv) mass matrix; bias: (nv,) C(q, q̇) q̇ + G(q) (MuJoCo's qfrc_bias)."""

    H: jax.Array
    bias: jax.Array


# Matrix products written as dots ask for full float32: at XLA's default precision a GPU may
# multiply float32 in TF32 (10-bit mantissa), which puts ~1e-3 relative noise into the
# orientation error and its rate. XLA:CPU computes float32 dots in float32 either way.
FULL = jax.lax.Precision.HIGHEST


def _rotation_vector(R: jax.Array) -> jax.Array:
    """log map SO(3) → R³, where-safe at the identity and away from π."""
    cos = jnp.clip((jnp.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    w = jnp.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    sin2 = jnp.sqrt(jnp.maximum(jnp.sum(w * w), 1e-30))  # = 2 sin θ
    theta = jnp.arctan2(sin2 / 2.0, cos)
    small = theta < 1e-4
    theta_safe = jnp.where(small, 1.0, theta)
    factor = jnp.where(small, 0.5 + theta**2 / 12.0, theta_safe / jnp.where(small, 1.0, sin2))
    return factor * w


def log_rate_matrix(e: jax.Array) -> jax.Array:
    """J_l(e)⁻¹ (3, 3): ė = J_l(e)⁻¹ ω for e = log(R R_refᵀ) and ω the world angular velocity
    (left Jacobian of SO(3), Barfoot 2017 eq. 7.77). J_l⁻¹ = I − ½[e]× + (1/θ² − (1 + cos θ) /
    (2 θ sin θ))[e]×², θ = |e| (series below 1e-4 rad)."""
    theta2 = jnp.sum(e * e)
    theta = safe_sqrt(theta2)
    small = theta < 1e-4
    ts = jnp.where(small, 1.0, theta)
    c = jnp.where(small, 1.0 / 12.0, 1.0 / ts**2 - (1.0 + jnp.cos(ts)) / (2.0 * ts * jnp.sin(ts)))
    E = jnp.array([[0.0, -e[2], e[1]], [e[2], 0.0, -e[0]], [-e[1], e[0], 0.0]], dtype=e.dtype)
    return jnp.eye(3, dtype=e.dtype) - 0.5 * E + c * jnp.matmul(E, E, precision=FULL)


def task_position(
    spec: ModelSpec, pos: jax.Array, R: jax.Array, R_ref: jax.Array | None = None
) -> jax.Array:
    """Task coordinates from the handle's position (m) and orientation R (3, 3).

    Planar arm (n < 6): the rz row is the yaw ψ = atan2(R₁₀, R₀₀). Spatial arm: the rotational
    rows are the world-frame orientation error e = log(R R_refᵀ) (rotation vector, rad) from
    ``R_ref`` (the handle orientation at t = 0 in the closed loop; identity when None). The
    velocity rows are the angular velocity ω (jacr), and ė = J_l(e)⁻¹ ω = ω + ½ e × ω + O(|e|²|ω|)
    (see :func:`log_rate_matrix`), so e is ∫ω dt to a relative error ≤ |e|/2: a meaningful
    chart for the admittance's x − x_c while |e| stays small (≤ 0.1 rad → ≤ 5 %).
    """
    if R_ref is not None and spec.n >= 6:
        R = jnp.matmul(R, R_ref.T, precision=FULL)
    rot = _rotation_vector(R)
    parts = []
    for a in spec.axes:
        if a in ("x", "y", "z"):
            parts.append(pos[_models.ROW_INDEX[a]])
        elif spec.n < 6 and a == "rz":
            parts.append(jnp.arctan2(R[1, 0], R[0, 0]))  # planar yaw ψ
        else:
            parts.append(rot[_models.ROW_INDEX[a] - 3])
    return jnp.stack(parts)


def mjx_frames(plant: Plant, qpos: jax.Array, qvel: jax.Array) -> chain_lib.Frames:
    """The step's frames from MJX's general pipeline (``kinematics``, ``com_pos``, ``com_vel``):
    any tree of joints. :func:`state_terms` uses :func:`vacjax.plant.chain.frames` instead where the
    arm is a serial hinge chain (every shipped model); this path is its reference in the tests."""
    m = plant.mjx_model
    d = plant.data0.replace(qpos=qpos, qvel=qvel)
    with jax.default_matmul_precision("highest"):  # MJX's products as dots (FULL, above)
        d = mjx.kinematics(m, d)
        d = mjx.com_pos(m, d)
        d = mjx.com_vel(m, d)
    e = chain_lib.entries
    return chain_lib.Frames(
        site_pos=e(d.site_xpos[plant.site_id]),
        site_mat=e(d.site_xmat[plant.site_id].reshape(3, 3)),
        origin=e(d.subtree_com[plant.site_root]),
        cdof=e(d.cdof), cdof_dot=e(d.cdof_dot), cvel=e(d.cvel), cinert=e(d._impl.cinert),
    )


def frames(plant: Plant, qpos: jax.Array, qvel: jax.Array) -> chain_lib.Frames:
    """The frames of one state: the unrolled serial-chain kinematics where the model is one,
    MJX's general pipeline otherwise."""
    if plant.chain is not None:
        return chain_lib.frames(plant.chain, qpos, qvel)
    return mjx_frames(plant, qpos, qvel)


def initial_kinematics(plant: Plant, qpos: jax.Array, qvel: jax.Array) -> Kinematics:
    """The handle's task-space kinematics alone (no mass hypothesis), at the start of a run: the
    spatial arm's rotational rows are measured from this state's own orientation (zero here)."""
    f = frames(plant, qpos, qvel)
    R_ref = chain_lib.to_array(f.site_mat, plant.dtype) if plant.n >= 6 else None
    return materialize(_kinematics(plant, f, qvel, R_ref))


def _kinematics(plant: Plant, f: chain_lib.Frames, qvel: jax.Array,
                R_ref: jax.Array | None) -> Kinematics:
    dtype = plant.dtype
    nv = plant.nv
    qv = [qvel[j] for j in range(nv)]
    moves = plant.body_dof_mask[plant.site_body] > 0

    # --- handle Jacobian and J̇q̇ (mjx.jac / jac_dot with the static dof mask) ----------------
    C = chain_lib
    offset = C.vsub(f.site_pos, f.origin)
    cv = f.cvel[plant.site_body]
    pvel_lin = C.vsub(cv[3:], C.cross(offset, cv[:3]))
    cols, cols_dot = [], []  # per dof: (jacp; jacr) and its rate
    for j in range(nv):
        if not moves[j]:
            cols.append([0.0] * 6)
            cols_dot.append([0.0] * 6)
            continue
        c, cd = f.cdof[j], f.cdof_dot[j]
        cols.append(C.vadd(c[3:], C.cross(c[:3], offset)) + list(c[:3]))
        cols_dot.append(
            C.vadd(C.vadd(cd[3:], C.cross(cd[:3], offset)), C.cross(c[:3], pvel_lin))
            + list(cd[:3])
        )
    rows = plant.spec.rows
    J_s = [[cols[j][r] for j in range(nv)] for r in rows]
    jdq = [C.dot([cols_dot[j][r] for j in range(nv)], qv) for r in rows]
    xd = [C.dot(row, qv) for row in J_s]
    J = C.to_array(J_s, dtype)
    Jdot_qdot = C.to_array(jdq, dtype)
    xdot = C.to_array(xd, dtype)
    point = C.to_array(f.site_pos, dtype)
    R = C.to_array(f.site_mat, dtype)
    x = task_position(plant.spec, point, R, R_ref)
    kin = Kinematics(x=x, xdot=xdot, J=J, Jdot_qdot=Jdot_qdot, R=R)
    return kin


def state_terms(
    plant: Plant, qpos: jax.Array, qvel: jax.Array, link_scales: jax.Array,
    R_ref: jax.Array | None = None,
) -> tuple[Kinematics, tuple[JointDynamics, ...]]:
    """Everything a control step needs at (q, q̇), for several mass hypotheses at once.

    Args:
      qpos, qvel: (nv,) joint angles (rad) and rates (rad/s).
      link_scales: (k, n_links) link-mass scales relative to the compiled model — row 0 is the
        true plant, row 1 the controller's believed model, etc.
      R_ref: (3, 3) reference orientation of the spatial arm's rotational rows
        (:func:`task_position`); ignored by the planar models.

    Returns:
      (kinematics, one JointDynamics per row of link_scales).
    """
    f = frames(plant, qpos, qvel)
    kin = _kinematics(plant, f, qvel, R_ref)
    return materialize((kin, joint_dynamics(plant, f, qvel, link_scales)))


def materialize(tree):
    """The tree (of arrays) through one ``lax.optimization_barrier``: the identity, with the
    identity's derivative.

    Why: the frames and joint dynamics are long elementwise expressions with several consumers
    (task dynamics of both models, forward dynamics, metrics). Without the barrier XLA:CPU
    fused them into the consumers, recomputing the chain's kinematics (sines and cosines
    included) many times per step: the gen3_planar3 closed loop ran ≈ 2.5× slower (measured
    with ``vacjax bench``). The compiled HLO holds no barrier, but the fusions end at its
    operands: each array of the tree is computed once (:func:`vacjax.chain.barrier` does the
    same for lists of scalars by stacking them into one array first).
    """
    return jax.lax.optimization_barrier(tree)


def joint_dynamics(
    plant: Plant, f: chain_lib.Frames, qvel: jax.Array, link_scales: jax.Array
) -> tuple[JointDynamics, ...]:
    """H(q) and C(q, q̇) q̇ + G(q) for each row of ``link_scales`` from one set of frames.

    With I_b body b's spatial inertia at the compiled masses (``cinert``) and s_b its scale:

        H = Σ_b s_b H_b,   H_b[i, j] = mask[b,i] mask[b,j] cdof_i · (I_b cdof_j)        (CRBA)
        bias = Σ_b s_b G_b,  G_b[j] = mask[b,j] cdof_j · (I_b a_b + v_b ×* I_b v_b)      (RNEA)

    where a_b (bias acceleration, gravity included) and v_b (``cvel``) do not depend on mass, so
    the per-body terms are built once and every mass hypothesis is a weighted sum of them. The
    dof masks are static, so the sums run over exactly the nonzero (body, dof) pairs, written as
    scalar expressions over the entries (:mod:`vacjax.plant.chain`): under ``vmap`` XLA fuses them
    into a few elementwise loops, where batched einsums over 3×6 blocks lower to one tiny dot
    per instance (≈ 2× slower for the whole step on XLA:CPU).
    """
    C = chain_lib
    m = plant.mjx_model
    nv = plant.nv
    mask = plant.body_dof_mask > 0
    qv = [qvel[j] for j in range(nv)]
    if m.opt.disableflags & mjx.DisableBit.GRAVITY:
        gravity = [0.0, 0.0, 0.0]
    else:
        gravity = [float(-g) for g in np.asarray(m.opt.gravity)]
    link_of = {int(b): i for i, b in enumerate(plant.link_bodies)}
    k = link_scales.shape[0]
    # Per-body terms, mass-independent: (body, H_b upper triangle by (i, j), G_b by j).
    per_body, bodies = [], []
    for b in range(m.nbody):
        dofs = [j for j in range(nv) if mask[b, j]]
        if not dofs:
            continue
        inert = f.cinert[b]
        cacc = [0.0, 0.0, 0.0] + gravity  # bias acceleration of the body: Σ_j ċdof_j q̇_j − g
        for j in dofs:
            cacc = C.vadd(cacc, C.vscale(qv[j], f.cdof_dot[j]))
        v = f.cvel[b]
        frc = C.vadd(C.inert_mul(inert, cacc), C.motion_cross_force(v, C.inert_mul(inert, v)))
        ic = {j: C.inert_mul(inert, f.cdof[j]) for j in dofs}
        Hb = {(i, j): C.dot(f.cdof[i], ic[j]) for i in dofs for j in dofs if i <= j}
        Gb = {j: C.dot(frc, f.cdof[j]) for j in dofs}
        per_body.append((Hb, Gb))
        bodies.append(b)
    # Materialised once (C.barrier): otherwise XLA fuses them into H and C q̇ + G of every
    # hypothesis and evaluates them once per output entry.
    per_body = C.barrier(per_body)
    H: list = [[[0.0] * nv for _ in range(nv)] for _ in range(k)]
    bias: list = [[0.0] * nv for _ in range(k)]
    for b, (Hb, Gb) in zip(bodies, per_body):
        s = link_scales[:, link_of[b]] if b in link_of else None
        for h in range(k):
            for (i, j), term in Hb.items():
                H[h][i][j] = C.add(H[h][i][j], term if s is None else C.mul(s[h], term))
            for j, term in Gb.items():
                bias[h][j] = C.add(bias[h][j], term if s is None else C.mul(s[h], term))
    armature = [float(a) for a in np.asarray(m.dof_armature)]
    out = []
    for h in range(k):
        Hh = [[C.add(H[h][min(i, j)][max(i, j)], armature[i] if i == j else 0.0)
               for j in range(nv)] for i in range(nv)]
        out.append(JointDynamics(H=C.to_array(Hh, plant.dtype),
                                 bias=C.to_array(bias[h], plant.dtype)))
    return tuple(out)


# --------------------------------------------------------------------------------------------
# Cartesian dynamics (SPEC §2, eq. 13–14) and damped least squares
# --------------------------------------------------------------------------------------------


def safe_sqrt(x: jax.Array, eps: float = 1e-30) -> jax.Array:
    """√x with a finite gradient at 0 (the where trick keeps NaN out of the unused branch)."""
    pos = x > eps
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def dls_damping(J: jax.Array, threshold: float, k0: float,
                w: jax.Array | None = None) -> jax.Array:
    """k² of the damped least-squares inverse: 0 above the manipulability threshold w₀,
    k₀²(1 − w/w₀)² below it (Nakamura; Buss, 'Introduction to inverse kinematics with Jacobian
    transpose, pseudoinverse and damped least squares methods', 2004). w = √det(J Jᵀ), computed
    from J unless the caller has it."""
    w = manipulability(J) if w is None else w
    ratio = jnp.where(threshold > 0, w / jnp.maximum(threshold, 1e-30), 1.0)
    return jnp.where(ratio < 1.0, (k0 * (1.0 - ratio)) ** 2, 0.0)


def manipulability(J: jax.Array) -> jax.Array:
    """Yoshikawa's w = √det(J Jᵀ)."""
    return safe_sqrt(linalg.spd_det(mm(J, J.T)))


def dls_inverse(J: jax.Array, k2: jax.Array) -> jax.Array:
    """J# = Jᵀ (J Jᵀ + k² I)⁻¹ — equals J⁻¹ for square, well-conditioned J when k² = 0."""
    n = J.shape[0]
    A = mm(J, J.T) + k2 * jnp.eye(n, dtype=J.dtype)
    return linalg.spd_solve(A, J).T


class TaskDynamics(NamedTuple):
    """Cartesian dynamics H_w ẍ + (S_w + G_w) = u + f_h at the handle.

    H_w: (n, n) task inertia (J#ᵀ H J# for a square arm; Λ = (J H⁻¹ Jᵀ)⁻¹ when redundant).
    SG_w: (n,) S_w + G_w = J#ᵀ(C q̇ + G) − H_w J̇ q̇ (μ + p in operational space).
    """

    H_w: jax.Array
    SG_w: jax.Array


def task_dynamics(
    form: str, dyn: JointDynamics, J: jax.Array, Jdot_qdot: jax.Array, k2: jax.Array
) -> TaskDynamics:
    """Task-space dynamics from joint-space terms. ``form`` is static ('inverse'|'operational')."""
    if form == "inverse":
        Jp = dls_inverse(J, k2)
        H_w = mm(mm(Jp.T, dyn.H), Jp)
        SG_w = mm(Jp.T, dyn.bias) - mm(H_w, Jdot_qdot)
    elif form == "operational":
        L = linalg.cholesky_factor(dyn.H)  # one factorisation for both solves
        Hinv_Jt = linalg.factored_solve(L, J.T)  # (nv, n)
        Hinv_b = linalg.factored_solve(L, dyn.bias)
        n = J.shape[0]
        Lambda_inv = mm(J, Hinv_Jt) + k2 * jnp.eye(n, dtype=J.dtype)
        H_w = linalg.spd_inverse(Lambda_inv)  # exactly symmetric
        SG_w = mm(H_w, mm(J, Hinv_b) - Jdot_qdot)
    else:  # pragma: no cover
        raise ValueError(f"unknown dynamics form {form!r}")
    return TaskDynamics(H_w=H_w, SG_w=SG_w)


def torque_to_task(form: str, dyn: JointDynamics, J: jax.Array, k2: jax.Array,
                   H_w: jax.Array) -> jax.Array:
    """T (n, nv): the task-space force T τ that a joint torque τ adds to the handle's dynamics,
    as :func:`task_dynamics` maps the bias (J#ᵀ; Λ J H⁻¹ in operational space)."""
    if form == "inverse":
        return dls_inverse(J, k2).T
    return mm(H_w, linalg.spd_solve(dyn.H, J.T).T)


def null_space_projector(dyn: JointDynamics, J: jax.Array, H_w: jax.Array) -> jax.Array:
    """Dynamically consistent null-space projector Nᵀ = I − Jᵀ J̄ᵀ, J̄ = H⁻¹ Jᵀ Λ (Khatib 1987):
    a torque Nᵀ τ₀ produces no task-space acceleration."""
    Jbar = mm(linalg.spd_solve(dyn.H, J.T), H_w)  # (nv, n)
    nv = J.shape[1]
    return jnp.eye(nv, dtype=J.dtype) - mm(J.T, Jbar.T)


def null_space_torque(dyn: JointDynamics, J: jax.Array, H_w: jax.Array,
                      tau_0: jax.Array) -> jax.Array:
    """Nᵀ τ₀ = τ₀ − Jᵀ J̄ᵀ τ₀ with J̄ᵀ τ₀ = Λ J H⁻¹ τ₀ (:func:`null_space_projector` applied to
    one torque): one solve and three matrix-vector products instead of the (nv, nv) projector."""
    return tau_0 - mm(J.T, mm(H_w, mm(J, linalg.spd_solve(dyn.H, tau_0))))


def forward_dynamics(dyn: JointDynamics, tau: jax.Array) -> jax.Array:
    """q̈ = H⁻¹ (τ − (C q̇ + G)) with τ the total applied joint torque."""
    return linalg.spd_solve(dyn.H, tau - dyn.bias)


def euler(qpos: jax.Array, qvel: jax.Array, qacc: jax.Array, dt: float):
    """MuJoCo's semi-implicit Euler for hinge joints."""
    qvel = qvel + dt * qacc
    return qpos + dt * qvel, qvel


def mjx_model_with_masses(plant: Plant, masses: jax.Array) -> mjx.Model:
    """An MJX model whose link masses (and inertias, scaled alike) are ``masses`` (kg).

    Used by the physics-only reference path (``mjx.step``) and tests; the closed loop itself
    never needs it (see the module docstring)."""
    m = plant.mjx_model
    scale = plant.body_scale(plant.mass_scale(masses))
    return m.tree_replace(
        {
            "body_mass": m.body_mass * scale,
            "body_inertia": m.body_inertia * scale[:, None],
        }
    )
