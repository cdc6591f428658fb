"""The benchmark's NumPy/MuJoCo-C implementations compute vacjax's trajectory.

(b) vacjax (float64), (c) the one-at-a-time reference over ``mj_step1``/``mj_step2`` and (d) the
``mujoco.batch`` peer run the same control law; on a noise-free instance they must agree to
float64 round-off, so the benchmark compares like with like.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

import vacjax  # noqa: F401  (quiet mjx import)
from vacjax.setup import assemble
from vacjax.bench import command as bench
from vacjax.sim import forces
from vacjax.setup import randomize
from vacjax.sim import rollout
from vacjax.bench import reference as ref

# vacjax (MJX) and MuJoCo C run the same float64 algorithms (CRB, RNE, site Jacobians; the law is
# the same arithmetic); only summation order differs. Measured agreement over 500 steps is
# ~1e-18 rad; 1e-9 rad leaves room for a changed summation order amplified by the loop, and is
# still 1e-7 of the joint motion in the window (checked below), so a wrong term cannot hide.
TOL_Q = 1e-9  # rad
TOL_FORCE = 1e-12  # N: f_h(t) of the profile, the same formula in NumPy
N_STEPS = 500  # 0.5 s: the push ramps from 0 to ~-5 N; AFC and the variable layer are active
MIN_MOTION = 1e-3  # rad: the window must move the arm, or agreement would prove little


def _study(model: str, mode: str, batch: int, steps: int = N_STEPS):
    """(setup, params, batched instance) of the benchmark's law (float64 when called under x64)."""
    over = {}
    if mode == "following":
        over = {"sim.mode": "following", "force.profile": "following-grip",
                "reference.amplitude": 0.05, "reference.freq": [0.25, 0.0, 0.0]}
    cfg = bench.bench_config(model, steps)
    cfg = cfg.replace(**over, **{"sim.duration": steps * cfg["sim.dt"]}) if over else cfg
    setup = dataclasses.replace(assemble.setup_from_config(cfg, record_every=1), n_steps=steps)
    params = assemble.params_from_config(cfg)
    inst = randomize.draw_batch(cfg, bench.DIST, randomize.cell_keys(3, 0, np.arange(batch)))
    return setup, params, inst


def _vacjax_q(setup, params, inst):
    """Recorded joint angles (B, n_steps, nv) of vacjax's rollout."""
    _, traj = rollout.rollout(setup, params, inst, inst_axes=rollout.all_batched(inst))
    return np.asarray(traj["q"])


@pytest.fixture(scope="module")
def leading():
    """Two randomised gen3_planar3 instances, float64, through vacjax (one compile)."""
    with jax.enable_x64(True):
        setup, params, inst = _study("gen3_planar3", "leading", 2)
        q = _vacjax_q(setup, params, inst)
        law = ref.law_from_vacjax(setup, params)
        insts = ref.instances_to_numpy(inst)
    return law, insts, q


def test_reference_matches_vacjax(leading):
    law, insts, q_b = leading
    for i in range(2):
        _, q_c, _ = ref.run_reference(law, ref.take(insts, i), N_STEPS, record=True)
        assert np.abs(q_b[i] - q_b[i, 0]).max() > MIN_MOTION
        np.testing.assert_allclose(q_c, q_b[i], rtol=0, atol=TOL_Q)


@pytest.mark.skipif(not ref.batch_available(), reason="mujoco.batch not in this mujoco build")
def test_batch_peer_matches_vacjax(leading):
    law, insts, q_b = leading
    q_d, _ = ref.BatchPeer(law, insts, nthread=2).run(N_STEPS, record=True)
    np.testing.assert_allclose(np.swapaxes(q_d, 0, 1), q_b, rtol=0, atol=TOL_Q)


def test_agreement_is_sensitive_to_the_law(leading):
    """A different AFC gain in the reference moves its trajectory far outside TOL_Q: the test
    above would catch a law that drifted from vacjax's."""
    law, insts, q_b = leading
    p = dict(law.p, Q=law.p["Q"] * 0.5)
    other = dataclasses.replace(law, p=p)
    _, q_c, _ = ref.run_reference(other, ref.take(insts, 0), N_STEPS, record=True)
    assert np.abs(q_c - q_b[0]).max() > 1e3 * TOL_Q


@pytest.mark.parametrize("model,mode", [("gen3_planar3", "following"), ("gen3", "leading")])
def test_reference_and_batch_peer_agree(model, mode):
    """(c) and (d) agree without vacjax (cheap): following-mode stiffness and reference, and the
    7-DoF arm's operational-space dynamics and null-space posture torque."""
    if not ref.batch_available():
        pytest.skip("mujoco.batch not in this mujoco build")
    with jax.enable_x64(True):
        setup, params, inst = _study(model, mode, 2, steps=200)
        law = ref.law_from_vacjax(setup, params)
        insts = ref.instances_to_numpy(inst)
    q_d, _ = ref.BatchPeer(law, insts, nthread=1).run(200, record=True)
    for i in range(2):
        _, q_c, _ = ref.run_reference(law, ref.take(insts, i), 200, record=True)
        np.testing.assert_allclose(q_d[:, i], q_c, rtol=0, atol=TOL_Q)


@pytest.mark.slow
@pytest.mark.parametrize("model,mode", [("gen3_planar3", "following"), ("gen3", "leading")])
def test_reference_matches_vacjax_other_laws(model, mode):
    with jax.enable_x64(True):
        setup, params, inst = _study(model, mode, 1)
        q_b = _vacjax_q(setup, params, inst)[0]
        law = ref.law_from_vacjax(setup, params)
        insts = ref.instances_to_numpy(inst)
    _, q_c, _ = ref.run_reference(law, ref.take(insts, 0), N_STEPS, record=True)
    np.testing.assert_allclose(q_c, q_b, rtol=0, atol=TOL_Q)


def test_force_profile_matches_vacjax():
    """NumPy f_h(t) (batched and one instance) equals vacjax.forces.evaluate."""
    with jax.enable_x64(True):
        _, _, inst = _study("gen3_planar3", "leading", 4, steps=100)
        insts = ref.instances_to_numpy(inst)
        for t in (0.0, 0.3, 0.5, 2.5, 2.75, 7.9, 20.0):
            want = np.asarray(jax.vmap(forces.evaluate, (0, None))(inst.profile, t))
            want = want * insts["force_scale"][:, None]
            np.testing.assert_allclose(ref.force(insts, t), want, rtol=0, atol=TOL_FORCE)
            np.testing.assert_allclose(ref.force(ref.take(insts, 1), t), want[1], rtol=0,
                                       atol=TOL_FORCE)


def test_parallel_reference_counts_every_step(leading):
    law, insts, _ = leading
    out = ref.run_reference_parallel(law, insts, 20, processes=1)
    assert out["steps"] == 2 * 20 and out["processes"] == 1 and out["steps_per_s"] > 0


def test_noisy_setup_is_refused():
    with jax.enable_x64(True):
        setup, params, _ = _study("gen3_planar3", "leading", 1, steps=10)
    with pytest.raises(ValueError, match="noise"):
        ref.law_from_vacjax(dataclasses.replace(setup, noisy=True), params)
