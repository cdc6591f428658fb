"""The compiled batch draw: the same instances as the per-key draw, one program per draw context."""

import jax
import numpy as np
import pytest

from conftest import PINNED_COMPILER
from vacjax.setup import config, randomize
from vacjax.sim import programs

DIST = {"true_mass_jitter": 0.1, "model_error": 1.5, "force": "perturb", "q0_jitter": 0.02,
        "ft_noise_std": [0.0, 0.3], "accel_delay": [1, 3], "friction_scale": [0.5, 1.5]}


ROUNDING = 4 * float(np.finfo(np.float32).eps)


def _draw_programs():
    return sum(1 for k in programs._CACHE if k[0] == "draw")


def _eager(cfg, dist, keys):
    d = randomize.validate(dist, cfg)
    base = randomize.nominal(cfg)
    return jax.vmap(lambda k: randomize.draw(cfg, d, k, base))(keys)


def _assert_same(a, b, rtol=0.0):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=rtol)


@pytest.mark.parametrize("scenario,dist", [
    ("paper-fig8-leading", DIST),
    ("paper-fig8-leading", {"force": "random", "model_error": 2.0}),
])
def test_compiled_batch_draw_equals_per_key_draws(scenario, dist):
    cfg = config.load(scenario)
    keys = randomize.cell_keys(7, 3, np.arange(5))
    _assert_same(randomize.draw_batch(cfg, dist, keys), _eager(cfg, dist, keys),
                 rtol=0.0 if PINNED_COMPILER else ROUNDING)


@pytest.mark.parametrize("scenario", ["paper-fig1e", "paper-fig9"])
def test_draw_compiled_at_o1_has_the_default_levels_bits(scenario):
    # draws compile at LLVM O1 for speed (DRAW_COMPILER_OPTIONS): the instances, and so every
    # committed result drawn from them, must be those of the default optimisation level
    from vacjax.setup.scenarios import paper as ps

    cfg = config.load(scenario)
    dist = ps.distribution(scenario)
    keys = randomize.cell_keys(0, 0, np.arange(16))
    d, ctx = randomize.validate(dist, cfg), randomize.context(cfg)
    default = jax.jit(jax.vmap(lambda base, s, k: randomize._draw(ctx, d, k, base, s),
                               in_axes=(None, None, 0)))
    args = (randomize.nominal(cfg), np.asarray(cfg["plant.mass_error_scale"], np.float32), keys)
    _assert_same(randomize.draw_batch(cfg, dist, keys), default(*args))


def test_prepared_draws_are_reused():
    cfgs = [config.load(s) for s in ("paper-fig1e", "paper-fig5-constant")]
    keys = randomize.cell_keys(0, 0, np.arange(3))
    randomize.prepare_draws([(c, DIST) for c in cfgs], keys)
    before = programs._CACHE.copy()
    for c in cfgs:
        randomize.draw_batch(c, DIST, keys)
    assert programs._CACHE.keys() == before.keys()


def test_configs_differing_in_gains_share_one_draw_program_and_others_do_not():
    cfg = config.load("paper-fig8-leading")
    keys = randomize.cell_keys(0, 0, np.arange(4))
    randomize.draw_batch(cfg, DIST, keys)
    n = _draw_programs()
    stiffer = cfg.replace(**{"controller.K": 123.0, "admittance.M": 3.0})
    _assert_same(randomize.draw_batch(stiffer, DIST, keys), randomize.draw_batch(cfg, DIST, keys))
    assert _draw_programs() == n
    # the model-error exponent is an argument of the program, not a stale constant
    scaled = cfg.replace(**{"plant.mass_error_scale": 0.5})
    got = randomize.draw_batch(scaled, DIST, keys)
    assert _draw_programs() == n
    # to rounding: compiled, XLA rewrites pow(exp(a), s) as exp(a·s)
    np.testing.assert_allclose(got.model_scale, _eager(scaled, DIST, keys).model_scale,
                               rtol=ROUNDING)
    assert not np.allclose(got.model_scale, randomize.draw_batch(cfg, DIST, keys).model_scale)
    # another tabulated force profile is an argument too: the same program, its own table
    gripped = config.load("paper-fig8-following")
    assert gripped["force.profile"] != cfg["force.profile"]
    _assert_same(randomize.draw_batch(gripped, DIST, keys), _eager(gripped, DIST, keys),
                 rtol=ROUNDING)  # its time warp fuses differently from the per-op one
    assert _draw_programs() == n
    # a key the draw reads (the horizon of the random family) makes a new program
    longer = cfg.replace(**{"sim.duration": 2 * cfg["sim.duration"]})
    dist = {"force": "random"}
    randomize.draw_batch(cfg, dist, keys)
    n = _draw_programs()
    # to rounding: the compiled knot times fuse differently from the per-op ones
    _assert_same(randomize.draw_batch(longer, dist, keys), _eager(longer, dist, keys),
                 rtol=ROUNDING)
    assert _draw_programs() == n + 1
