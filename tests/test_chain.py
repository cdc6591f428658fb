"""The unrolled serial-chain kinematics (vacjax.plant.chain) against MJX's general pipeline."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from vacjax.plant import chain as chain_lib
from vacjax.plant import dynamics as plant_lib
from vacjax.setup import assemble, config
from vacjax.sim import rollout

MODELS = ["planar2", "gen3_planar3", "gen3"]
N_STATES = 10
TOL = 1e-12  # float64: the two pipelines differ by rounding only


def _arrays(f: chain_lib.Frames, dtype):
    return {k: chain_lib.to_array(v, dtype) for k, v in f._asdict().items()}


@pytest.mark.parametrize("name", MODELS)
def test_chain_frames_equal_mjx_pipeline(name):
    with jax.enable_x64(True):
        p = plant_lib.load_plant(name)
        assert p.chain is not None, f"{name} should be a serial hinge chain"
        fast = jax.jit(lambda q, qd: _arrays(chain_lib.frames(p.chain, q, qd), jnp.float64))
        ref = jax.jit(lambda q, qd: _arrays(plant_lib.mjx_frames(p, q, qd), jnp.float64))
        rng = np.random.default_rng(0)
        for _ in range(N_STATES):
            q = rng.uniform(-np.pi, np.pi, p.nv)
            qd = rng.uniform(-3, 3, p.nv)
            a, b = fast(q, qd), ref(q, qd)
            for key in a:
                np.testing.assert_allclose(a[key], b[key], atol=TOL, err_msg=key)


@pytest.mark.parametrize("name", ["gen3_planar3", "gen3"])
def test_state_terms_same_on_either_pipeline(name):
    with jax.enable_x64(True):
        p = plant_lib.load_plant(name)
        p_mjx = dataclasses.replace(p, chain=None)
        scales = jnp.asarray(np.random.default_rng(1).uniform(0.5, 2.0, (2, p.n_links)))
        q = jnp.linspace(-1.0, 1.2, p.nv)
        qd = jnp.linspace(0.7, -0.4, p.nv)
        (ka, da), (kb, db) = (plant_lib.state_terms(pp, q, qd, scales) for pp in (p, p_mjx))
        for x, y in zip(jax.tree.leaves((ka, da)), jax.tree.leaves((kb, db))):
            np.testing.assert_allclose(x, y, atol=1e-11)


def test_non_chain_models_use_mjx():
    """A branching tree, a ball joint or two hinges on one body is not a serial hinge chain."""
    branching = """<mujoco><worldbody>
      <body name="a"><joint type="hinge"/><geom size=".1" mass="1"/>
        <body name="b" pos="0 0 .3"><joint type="hinge"/><geom size=".1" mass="1"/></body>
        <body name="c" pos="0 .3 0"><joint type="hinge"/><geom size=".1" mass="1"/>
          <site name="handle"/></body>
      </body></worldbody></mujoco>"""
    ball = """<mujoco><worldbody><body><joint type="ball"/><geom size=".1" mass="1"/>
      <site name="handle"/></body></worldbody></mujoco>"""
    double = """<mujoco><worldbody><body><joint type="hinge"/><joint type="hinge" axis="1 0 0"/>
      <geom size=".1" mass="1"/><site name="handle"/></body></worldbody></mujoco>"""
    for xml in (branching, ball, double):
        mj = mujoco.MjModel.from_xml_string(xml)
        assert chain_lib.from_model(mj, mj.site("handle").id) is None


def test_constant_folding_drops_zero_terms():
    """A model constant 0 removes its product; constants multiply at trace time."""
    x = jnp.float32(2.0)
    assert chain_lib.mul(0.0, x) == 0.0 and isinstance(chain_lib.mul(0.0, x), float)
    assert chain_lib.mul(1.0, x) is x
    assert chain_lib.add(0.0, x) is x
    assert chain_lib.dot([0.0, 2.0], [x, 3.0]) == 6.0
    np.testing.assert_allclose(chain_lib.cross([1.0, 0.0, 0.0], [0.0, x, 0.0])[2], 2.0)


def test_kinematics_switch_is_validated():
    from vacjax.plant.models import load_mj_model

    mj = load_mj_model("gen3_planar3")
    site = mj.site("handle").id
    assert plant_lib._chain(mj, site, "gen3_planar3", "mjx") is None
    assert plant_lib._chain(mj, site, "gen3_planar3", "chain") is not None
    with pytest.raises(ValueError, match="plant.kinematics.*'fast'.*expected"):
        plant_lib._chain(mj, site, "gen3_planar3", "fast")
    ball = mujoco.MjModel.from_xml_string("""<mujoco><worldbody><body><joint type="ball"/>
      <geom size=".1" mass="1"/><site name="handle"/></body></worldbody></mujoco>""")
    with pytest.raises(ValueError, match="not a serial hinge chain"):
        plant_lib._chain(ball, ball.site("handle").id, "ball", "chain")
    with pytest.raises(config.ConfigError, match="plant.kinematics.*'fast'"):
        config.load("paper-fig7", overrides={"plant.kinematics": "fast"})
    cfg = config.load("paper-fig7", overrides={"plant.kinematics": "mjx"})
    setup = assemble.setup_from_config(cfg)
    assert rollout.plant_for(setup).chain is None


def test_barrier_is_the_identity_and_keeps_constants():
    """chain.barrier: same values, constants still Python floats (so they keep folding), and the
    identity's derivative."""
    def f(x):
        tree = ([x, 2.0 * x], {"a": 3.0, "b": jnp.sin(x)}, (0.0,))
        out = chain_lib.barrier(tree)
        assert out[1]["a"] == 3.0 and isinstance(out[1]["a"], float)
        assert out[2] == (0.0,)
        return out[0][0] + out[0][1] + out[1]["b"]

    x = jnp.float32(0.7)
    assert jax.jit(f)(x) == pytest.approx(3 * 0.7 + np.sin(0.7), rel=1e-6)
    assert jax.grad(f)(x) == pytest.approx(3 + np.cos(0.7), rel=1e-6)
    assert jax.jit(jax.vmap(f))(jnp.ones(4) * x).shape == (4,)


@pytest.mark.slow
def test_chain_and_plant_with_fusion_emitters_on(tmp_path):
    """This file's, tests/test_plant.py's and tests/test_reference.py's checks (frames against
    MJX; H, C q̇ + G, J, J̇ q̇ and the 500-step closed loop against MuJoCo C) with XLA:CPU's
    fusion emitters on, in a fresh interpreter (XLA reads XLA_FLAGS once per process)."""
    import os
    import pathlib
    import subprocess
    import sys

    from vacjax import xla_flags

    if xla_flags.statuses.get("xla_cpu_use_fusion_emitters") == "unsupported":
        pytest.skip("this jaxlib's XLA:CPU has no fusion-emitter flag (jaxlib >= 0.11)")
    root = pathlib.Path(__file__).resolve().parents[1]
    env = dict(os.environ, XLA_FLAGS="--xla_cpu_use_fusion_emitters=true",
               PYTHONPATH=os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        "-m", "not slow", str(root / "tests" / "test_chain.py"),
                        str(root / "tests" / "test_plant.py"),
                        str(root / "tests" / "test_reference.py")],
                       env=env, cwd=tmp_path, capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
