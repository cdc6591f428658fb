"""The MJX plant against MuJoCo C (float64), per-instance masses, and the Cartesian dynamics."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import vacjax  # noqa: F401  (quiet mjx import)
from vacjax.plant import dynamics as plant_lib
from vacjax.plant.models import MODEL_SPECS, link_bodies, load_mj_model

# MJX and MuJoCo C run the same algorithms (CRB, RNE, site Jacobians) in float64; what remains is
# summation order, so agreement is to a few ulps of the largest term.
TOL_MASS_MATRIX = 1e-10  # kg·m², relative to max |H|
TOL_BIAS = 1e-9  # N·m
TOL_JACOBIAN = 1e-11  # m/rad
TOL_JDOT = 1e-9  # m/s² at |q̇| ≤ 2 rad/s
TOL_VMAP = 1e-13  # batched vs one-at-a-time in float64: summation order only
N_STATES = 20
MODELS = ("planar2", "gen3_planar3", "gen3")


def _mj_with_masses(name: str, masses: np.ndarray) -> mujoco.MjModel:
    """A MuJoCo C model *compiled* from the MJCF with the link masses (and inertias) scaled.

    Each compiled link is a fusion of MJCF bodies (fusestatic): every MJCF body is scaled by the
    factor of the moving body it fuses into (its nearest ancestor-or-self with a joint), so the
    lumped mass scales by that factor and its centre of mass stays put."""
    spec = mujoco.MjSpec.from_file(str(vacjax.plant.models.model_path(name)))
    m0 = load_mj_model(name)
    factor = {m0.body(b).name: masses[i] / m0.body_mass[b] for i, b in enumerate(link_bodies(m0))}
    for body in spec.bodies:
        link = body
        while link is not None and link.name != "world" and len(link.joints) == 0:
            link = link.parent
        s = factor.get(link.name, 1.0) if link is not None else 1.0
        body.mass = body.mass * s
        body.inertia = np.asarray(body.inertia) * s
    return spec.compile()


def _mj_terms(m: mujoco.MjModel, q: np.ndarray, qd: np.ndarray, rows):
    d = mujoco.MjData(m)
    d.qpos[:] = q
    d.qvel[:] = qd
    mujoco.mj_forward(m, d)
    H = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, H)
    site = m.site("handle").id
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, jacr, site)
    jdp, jdr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacDot(m, d, jdp, jdr, d.site_xpos[site], m.site_bodyid[site])
    J = np.vstack([jacp, jacr])[list(rows)]
    Jd = np.vstack([jdp, jdr])[list(rows)]
    return H, d.qfrc_bias.copy(), J, Jd @ qd


@pytest.fixture(scope="module", params=MODELS)
def model64(request):
    name = request.param
    with jax.enable_x64(True):
        p = plant_lib.load_plant(name)
        fn = jax.jit(lambda q, qd, s: plant_lib.state_terms(p, q, qd, s))
        yield name, p, fn


def test_mjx_matches_mujoco_c_at_random_states(model64):
    name, p, fn = model64
    rng = np.random.default_rng(0)
    m = load_mj_model(name)
    rows = MODEL_SPECS[name].rows
    with jax.enable_x64(True):
        for _ in range(N_STATES):
            q = rng.uniform(-np.pi, np.pi, m.nv)
            qd = rng.uniform(-2, 2, m.nv)
            kin, (dyn,) = fn(q, qd, jnp.ones((1, p.n_links)))
            H, bias, J, Jdq = _mj_terms(m, q, qd, rows)
            np.testing.assert_allclose(dyn.H, H, atol=TOL_MASS_MATRIX * np.abs(H).max())
            np.testing.assert_allclose(dyn.bias, bias, atol=TOL_BIAS)
            np.testing.assert_allclose(kin.J, J, atol=TOL_JACOBIAN)
            np.testing.assert_allclose(kin.Jdot_qdot, Jdq, atol=TOL_JDOT)
            np.testing.assert_allclose(kin.xdot, J @ qd, atol=TOL_JACOBIAN)


def test_per_instance_masses_match_compiled_models_and_loop(model64):
    """cinert scaling (the only way masses enter) equals MuJoCo C models compiled with those
    masses, for plant and believed model alike; a vmapped batch equals a loop."""
    name, p, fn = model64
    rng = np.random.default_rng(1)
    m0 = load_mj_model(name)
    rows = MODEL_SPECS[name].rows
    B = 4
    masses = p.nominal_masses * rng.uniform(0.3, 3.0, (B, 2, p.n_links))  # true, believed
    q = rng.uniform(-np.pi, np.pi, (B, m0.nv))
    qd = rng.uniform(-2, 2, (B, m0.nv))
    with jax.enable_x64(True):
        scales = masses / p.nominal_masses
        batched = jax.jit(jax.vmap(lambda a, b, c: plant_lib.state_terms(p, a, b, c)[1]))
        dyn_true, dyn_hat = batched(q, qd, scales)
        for i in range(B):
            loop_true, loop_hat = fn(q[i], qd[i], scales[i])[1]
            for which, (dyn_b, dyn_l) in enumerate(((dyn_true, loop_true), (dyn_hat, loop_hat))):
                # vmap and a single call may fuse differently: equal to the last few ulps.
                np.testing.assert_allclose(dyn_b.H[i], dyn_l.H, rtol=TOL_VMAP, atol=TOL_VMAP)
                np.testing.assert_allclose(dyn_b.bias[i], dyn_l.bias, rtol=TOL_VMAP, atol=TOL_VMAP)
                mj = _mj_with_masses(name, masses[i, which])
                H, bias, _, _ = _mj_terms(mj, q[i], qd[i], rows)
                np.testing.assert_allclose(dyn_l.H, H, atol=TOL_MASS_MATRIX * np.abs(H).max())
                np.testing.assert_allclose(dyn_l.bias, bias, atol=TOL_BIAS * 10)


def test_step_equals_mjx_step_with_same_torque():
    """The closed loop's own integrator (stages the law needs + semi-implicit Euler) equals
    mjx.step with ctrl = τ and qfrc_applied = Jᵀ f_h on a model carrying the true masses."""
    from mujoco import mjx

    with jax.enable_x64(True):
        p = plant_lib.load_plant("gen3_planar3")
        masses = jnp.array([9.3, 2.7, 6.0])
        mx = plant_lib.mjx_model_with_masses(p, masses)
        rng = np.random.default_rng(2)
        q = jnp.asarray(rng.uniform(-1, 1, p.nv))
        qd = jnp.asarray(rng.uniform(-1, 1, p.nv))
        tau = jnp.asarray(rng.uniform(-20, 20, p.nv))
        f_h = jnp.array([-5.0, 2.0, 0.1])

        @jax.jit
        def ours(q, qd):
            kin, (dyn,) = plant_lib.state_terms(p, q, qd, p.mass_scale(masses)[None])
            qacc = plant_lib.forward_dynamics(dyn, tau + kin.J.T @ f_h)
            return plant_lib.euler(q, qd, qacc, 1e-3), kin.J

        (q1, qd1), J = ours(q, qd)
        d = mjx.make_data(mx).replace(qpos=q, qvel=qd, ctrl=tau, qfrc_applied=J.T @ f_h)
        d1 = jax.jit(mjx.step)(mx, d)
        np.testing.assert_allclose(q1, d1.qpos, atol=1e-12)
        np.testing.assert_allclose(qd1, d1.qvel, atol=1e-10)


def test_planar3_geometry_and_singularity():
    """Moving axes ∥ world z, handle in one horizontal plane, lumped masses, J singular at
    joint_4 = 0 with a finite damped inverse there."""
    with jax.enable_x64(True):
        p = plant_lib.load_plant("gen3_planar3")
        np.testing.assert_allclose(p.nominal_masses, [3.70, 1.61, 1.75], atol=0.01)
        fn = jax.jit(lambda q: plant_lib.state_terms(p, q, jnp.zeros(3), jnp.ones((1, 3))))

        @jax.jit
        def axes_and_site(q):
            f = plant_lib.frames(p, q, jnp.zeros(3))
            return jnp.stack([jnp.stack(c[:3]) for c in f.cdof]), jnp.stack(f.site_pos)

        rng = np.random.default_rng(3)
        heights = []
        for q in rng.uniform(-np.pi, np.pi, (N_STATES, 3)):
            axes, site = axes_and_site(q)  # joint axes in the world (angular part of cdof)
            np.testing.assert_allclose(np.abs(axes[:, 2]), 1.0, atol=1e-12)
            heights.append(float(site[2]))
        assert np.ptp(heights) < 1e-12
        kin, (dyn,) = fn(jnp.array([0.3, 0.0, -0.4]))
        assert abs(np.linalg.det(kin.J)) < 1e-9
        k2 = plant_lib.dls_damping(kin.J, 0.01, 0.05)
        assert k2 > 0
        Jp = plant_lib.dls_inverse(kin.J, k2)
        td = plant_lib.task_dynamics("inverse", dyn, kin.J, kin.Jdot_qdot, k2)
        assert np.all(np.isfinite(Jp)) and np.all(np.isfinite(td.H_w))
        # away from the singularity the damping is off and J# = J⁻¹
        kin, _ = fn(jnp.array([0.3, 1.2, -0.4]))
        assert plant_lib.dls_damping(kin.J, 0.01, 0.05) == 0
        np.testing.assert_allclose(plant_lib.dls_inverse(kin.J, 0.0), np.linalg.inv(kin.J), atol=1e-10)


def test_square_operational_form_equals_inverse_form():
    """For a square, non-singular J, Λ = (J H⁻¹ Jᵀ)⁻¹ equals J⁻ᵀ H J⁻¹ (one implementation
    serves planar and redundant arms)."""
    with jax.enable_x64(True):
        p = plant_lib.load_plant("gen3_planar3")
        kin, (dyn,) = plant_lib.state_terms(
            p, jnp.array([0.2, 1.0, 0.5]), jnp.array([0.3, -0.2, 0.4]), jnp.ones((1, 3))
        )
        a = plant_lib.task_dynamics("inverse", dyn, kin.J, kin.Jdot_qdot, 0.0)
        b = plant_lib.task_dynamics("operational", dyn, kin.J, kin.Jdot_qdot, 0.0)
        np.testing.assert_allclose(a.H_w, b.H_w, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(a.SG_w, b.SG_w, rtol=1e-9, atol=1e-10)


def _dot_precisions(jaxpr, out):
    """The ``precision`` of every ``dot_general`` in ``jaxpr`` and its sub-jaxprs (scan, cond,
    while, pjit bodies)."""
    from jax.extend import core

    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            out.append(eqn.params.get("precision"))
        for value in eqn.params.values():
            for sub in value if isinstance(value, (list, tuple)) else (value,):
                if isinstance(sub, core.ClosedJaxpr):
                    _dot_precisions(sub.jaxpr, out)
                elif isinstance(sub, core.Jaxpr):
                    _dot_precisions(sub, out)
    return out


def test_every_matrix_product_of_the_closed_loop_asks_for_full_float32():
    """At XLA's default precision a GPU may run float32 dots in TF32 (10-bit mantissa); XLA:CPU
    never does, so a CPU test cannot see the difference in the numbers. The traced closed loop
    of every shipped scenario, and of the 7-DoF arm under each law, must therefore ask for
    HIGHEST in every dot it has (the 7-DoF arm's orientation products are dots, and MJX's
    kinematics has many)."""
    from vacjax.setup import assemble, config
    from vacjax.setup.scenarios import list_scenarios
    from vacjax.sim import rollout

    runs = [(name, {}) for name, _ in list_scenarios()]
    runs += [("gen3-spatial-leading", {"controller.law": law})
             for law in ("admittance-ct", "super-twisting")]
    runs += [(name, {"plant.kinematics": "mjx"})  # MJX's general pipeline (any tree of joints)
             for name in ("paper-fig8-leading", "gen3-spatial-leading")]
    seen = 0
    for name, extra in runs:
        cfg = config.load(name, overrides={"sim.duration": 0.01, **extra})
        setup, params, inst = assemble.from_config(cfg)
        jaxpr = jax.make_jaxpr(lambda p, i: rollout.run(setup, p, i)[:2])(params, inst)
        for precision in _dot_precisions(jaxpr.jaxpr, []):
            assert precision is not None and all(
                p == jax.lax.Precision.HIGHEST for p in precision), (name, extra, precision)
            seen += 1
    assert seen > 8  # the 7-DoF arm's two orientation products per gen3 run, and MJX's
