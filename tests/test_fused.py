"""The batch-minor evaluator (vacjax.experimental.fused.soa) and the fused closed-loop kernel
(vacjax.experimental.fused.kernel, through Pallas's interpreter on the CPU) against vmap and the XLA
rollout. Experimental: the default run lowers one planar kernel; everything else is ``-m slow``."""

from __future__ import annotations

import contextlib
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vacjax.experimental.fused import kernel as fused, soa
from vacjax.sim import rollout
from vacjax.bench import command as bench

# float32 arithmetic in another order than XLA's fusion: relative agreement of smooth metrics
RTOL_F32 = 1e-3
ATOL_F32 = 1e-6
# The chatter metrics amplify float32 rounding (the sliding law switches on a sign): the XLA
# rollout of gen3 at 8 × 60 steps on 2 lanes and as one vmap differs by 4.8 % in chatter_hf.
CHATTER = ("chatter_hf", "chatter_tv")
RTOL_CHATTER = 0.1
LANES = 5
ROUNDING = 4 * float(np.finfo(np.float32).eps)  # one operation-by-operation float32 evaluation
ERF_INV_RTOL = 1e-5  # Giles' single-precision erf⁻¹ against float64 (measured 5.6e-6)


def _random(shape, seed, dtype=jnp.float32):
    return jax.random.normal(jax.random.key(seed), (LANES,) + shape, dtype)


def _agree(a, b, rtol=1e-5, atol=1e-6):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype
        if x.dtype.kind == "f":
            np.testing.assert_allclose(y, x, rtol=rtol, atol=atol)
        else:
            np.testing.assert_array_equal(y, x)


def _index(b, n):
    """A per-lane index in [0, n) from a random lane value."""
    return jnp.clip(jnp.round(b[0] * 2).astype(jnp.int32), 0, n - 1)


CASES = {
    "matrix products": (lambda a, b: (a @ b, a.T @ b[:, 0], jnp.einsum("ij,jk->ik", b, a)),
                        [(3, 3), (3, 3)]),
    "reductions": (lambda a: (a.sum(0), a.max(), jnp.argmax(a[0]), jnp.cumsum(a, 1),
                              jnp.any(a > 1.0)), [(4, 3)]),
    "structure": (lambda a: (jnp.concatenate([a, a[::-1]]), jnp.pad(a, (1, 2)),
                             jnp.stack([a, 2 * a], 1).reshape(-1), jnp.flip(a), a[1:3]), [(4,)]),
    "transcendentals": (lambda a: (jnp.arctan2(a, 1.0 + a * a), jnp.tanh(a), jnp.exp(-a * a),
                                   jnp.sign(a) * jnp.sqrt(jnp.abs(a)), jnp.floor(a) % 2.0),
                        [(3,)]),
    "select and where": (lambda a, b: (jnp.where(a > b, a, b), jnp.clip(a, -0.5, 0.5),
                                       jnp.isfinite(a / b)), [(3,), (3,)]),
    "per-lane gather": (lambda a, b: a[jnp.clip(jnp.round(b[0] * 2).astype(jnp.int32), 0, 5)],
                        [(6,), (1,)]),
    "per-lane scatter": (lambda a, b: a.at[jnp.clip(jnp.round(b[0] * 2).astype(jnp.int32), 0,
                                                    5)].add(b[0]), [(6,), (1,)]),
    "per-lane column": (lambda a, b: (a[:, _index(b, 4)], a.at[:, _index(b, 4)].set(b[1:]),
                                      a.at[_index(b, 3)].add(1.0)), [(3, 4), (4,)]),
    "per-lane cond": (lambda a: jax.lax.cond(a[0] > 0.0, lambda x: x * 2.0, lambda x: -x, a),
                      [(3,)]),
    "scan inside": (lambda a: jax.lax.fori_loop(0, 5, lambda i, x: x @ x / 3.0 + i, a), [(2, 2)]),
    "closed-over constants": (lambda a: jnp.arange(9.0).reshape(3, 3) @ a + jnp.ones(3), [(3,)]),
    "scan over rows": (lambda a: jax.lax.scan(lambda c, x: (c + x, c * x), 0.0, a, reverse=True),
                       [(4,)]),
    "dynamic slice": (lambda a, b: jax.lax.dynamic_slice(
        a, (jnp.clip(jnp.round(b[0] * 2).astype(jnp.int32), 0, 6),), (2,)), [(8,), (1,)]),
    # jax >= 0.11 has an `empty` primitive (MJX's make_data allocates with it); every entry set
    "filled empty": (lambda a: jnp.empty((3, 2)).at[:, 0].set(a).at[:, 1].set(-a), [(3,)]),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(CASES))
def test_the_batch_minor_evaluator_equals_vmap(case):
    fn, shapes = CASES[case]
    args = [_random(s, i) for i, s in enumerate(shapes)]
    _agree(jax.vmap(fn)(*args), soa.vmap(fn)(*args))


@pytest.mark.slow
def test_prng_keys_give_jax_random_s_bits():
    def draw(raw, message):
        key = jax.random.wrap_key_data(raw)
        a, b = jax.random.split(jax.random.fold_in(key, message))
        return jax.random.bits(a, (3,)), jax.random.normal(b, (2,)), jax.random.key_data(a)

    raw = jax.vmap(lambda i: jax.random.key_data(jax.random.fold_in(jax.random.key(3), i)))(
        jnp.arange(LANES))
    message = jnp.arange(LANES, dtype=jnp.uint32) * 7
    (bits, normal, data), (bits_, normal_, data_) = (jax.vmap(draw)(raw, message),
                                                     soa.vmap(draw)(raw, message))
    _agree((bits, data), (bits_, data_), rtol=0.0, atol=0.0)
    # the normals' erf⁻¹ is evaluated operation by operation here, fused in a kernel
    _agree(normal, normal_, rtol=ROUNDING, atol=0.0)


@pytest.mark.slow
def test_the_evaluator_s_float32_erf_inv():
    """The float32 erf⁻¹ the kernel computes (Giles' polynomial in plain multiply-adds): within
    its accuracy of scipy's float64 erfinv over (−1, 1), infinite at ±1, and XLA's own bits up to
    jax 0.11 (jax 0.12 brought another polynomial)."""
    from scipy.special import erfinv

    x = jnp.concatenate([jnp.linspace(-1.0, 1.0, 20001, dtype=jnp.float32),
                         jnp.array([-0.99999994, 0.99999994, 1e-30, -1e-30], jnp.float32)])
    ours = np.asarray(jax.jit(soa._erf_inv32)(x))
    ref = erfinv(np.asarray(x, np.float64))
    finite = np.isfinite(ref)
    np.testing.assert_array_equal(ours[~finite], ref[~finite])
    np.testing.assert_allclose(ours[finite], ref[finite], rtol=ERF_INV_RTOL, atol=0.0)
    if jax.__version_info__ < (0, 12):
        np.testing.assert_array_equal(ours, jax.jit(jax.lax.erf_inv)(x))


@pytest.mark.slow
def test_an_in_memory_array_is_updated_in_place_and_its_old_value_is_refused():
    cell = {"a": jnp.zeros((8, LANES))}
    lanes = jnp.arange(LANES)

    def write(r, v):
        cell["a"] = cell["a"].at[r, lanes].set(v)

    mem = soa.Memory((8,), jnp.float32, lambda r: cell["a"][r, lanes], write, [0])
    closed = jax.make_jaxpr(lambda h, i: h.at[i].add(1.0))(jnp.zeros(8), jnp.zeros((1,),
                                                                                jnp.int32))
    index = np.empty((1,), object)
    index[0] = jnp.arange(LANES, dtype=jnp.int32) % 8
    (new,) = soa.eval_jaxpr(closed.jaxpr, closed.consts, [mem, index])
    assert isinstance(new, soa.Memory)
    np.testing.assert_array_equal(np.asarray(cell["a"]).T, np.eye(8)[np.arange(LANES) % 8])
    with pytest.raises(soa.Unsupported, match="after it was updated"):
        soa.eval_jaxpr(closed.jaxpr, closed.consts, [mem, index])


@pytest.mark.slow
def test_an_unsupported_primitive_is_named():
    fn = lambda a: jax.lax.while_loop(lambda x: x[0] < 3.0, lambda x: x + 1.0, a)  # noqa: E731
    with pytest.raises(soa.Unsupported, match="while"):
        soa.vmap(fn)(_random((2,), 0))


@pytest.mark.slow
def test_the_step_counter_is_uniform_and_the_state_is_not():
    _, setup, params, inst = bench.build("gen3_planar3", 2, 4)
    plant = rollout.plant_for(setup)
    i1 = jax.tree.map(lambda x: x[0], inst)
    init = lambda p, i: rollout.init_carry(setup, plant, p, i)  # noqa: E731
    carry = init(params, i1)
    body = jax.make_jaxpr(lambda p, i, c: rollout.advance(setup, plant, p, i, c)[0])(
        params, i1, carry)
    n_in = len(jax.tree.leaves((params, i1)))
    uniform = fused._uniform_carry(body.jaxpr, jax.make_jaxpr(init)(params, i1).jaxpr, n_in)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(carry)[0]]
    assert [paths[i] for i in sorted(uniform)] == ["[0].k"]


@pytest.fixture(scope="module")
def planar_batch():
    _, setup, params, inst = bench.build("gen3_planar3", 12, 150)
    ref = rollout.batched_run(setup, None, rollout.all_batched(inst), metrics_only=True)(
        params, inst)
    return setup, params, inst, ref


def _metrics_agree(ref, out):
    assert sorted(out) == sorted(ref)
    for k in ref:
        r, s = np.asarray(ref[k]), np.asarray(out[k])
        if r.dtype.kind == "f":
            np.testing.assert_allclose(s, r, rtol=RTOL_CHATTER if k in CHATTER else RTOL_F32,
                                       atol=ATOL_F32, equal_nan=True, err_msg=k)
        else:
            np.testing.assert_array_equal(s, r, err_msg=k)


@pytest.mark.slow
def test_the_fused_kernel_equals_the_xla_rollout(planar_batch):
    """Batch 12 in blocks of 8: two programs, the second padded."""
    setup, params, inst, ref = planar_batch
    out = fused.fused_run(setup, block=8, interpret=True)(params, inst)
    _metrics_agree(ref, out)
    assert np.asarray(out["diverged"]).sum() == 0


@pytest.mark.slow
def test_the_fused_kernel_takes_a_row_of_params_per_instance(planar_batch):
    setup, params, inst, _ = planar_batch
    gains = jnp.linspace(0.5, 2.0, 12)
    rows = jax.tree.map(lambda x: jnp.broadcast_to(x, (12,) + jnp.shape(x)), params)
    rows = dataclasses.replace(rows, K_c=rows.K_c * gains[:, None])
    axes = rollout.batch_axes(params, {f.name for f in dataclasses.fields(params)})
    ref = rollout.batched_run(setup, axes, rollout.all_batched(inst), metrics_only=True)(
        rows, inst)
    out = fused.fused_run(setup, block=8, interpret=True, params_batched=True)(rows, inst)
    _metrics_agree(ref, out)
    assert np.ptp(np.asarray(out["vel_rmse"])) > 0


def _scenario(name: str, lanes: int, steps: int, dist=None):
    """A built-in scenario cut to ``steps`` (its metrics' transient to a sixth of them)."""
    from vacjax.setup import assemble, config, randomize

    cfg = config.load(name, (), {})
    cfg = cfg.replace(**{"sim.duration": steps * cfg["sim.dt"],
                         "metrics.transient": steps * cfg["sim.dt"] / 6})
    setup = dataclasses.replace(assemble.setup_from_config(cfg, record_every=0), n_steps=steps)
    inst = randomize.draw_batch(cfg, dist or {}, randomize.cell_keys(0, 0, np.arange(lanes)))
    return setup, assemble.params_from_config(cfg), inst


@pytest.mark.slow
def test_every_built_in_scenario_s_step_is_covered():
    from vacjax.setup import scenarios

    for name, _ in scenarios.list_scenarios():
        setup, params, inst = _scenario(name, 1, 2)
        plant = rollout.plant_for(setup)
        i1 = jax.tree.map(lambda x: x[0], inst)
        carry = rollout.init_carry(setup, plant, params, i1)
        body = jax.make_jaxpr(lambda p, i, c: rollout.advance(setup, plant, p, i, c)[0])(
            params, i1, carry)
        assert soa.unsupported(body.jaxpr) == set(), name


@pytest.mark.slow
def test_the_fused_kernel_draws_the_sensor_noise_the_rollout_draws():
    """paper-fig9 with the experiment's randomisation: F/T and accelerometer noise of
    ~0.1 N and m/s² from typed PRNG keys (a wrong bit moves the metrics by tens of per cent)."""
    from vacjax.setup.scenarios import paper

    setup, params, inst = _scenario("paper-fig9", 8, 300, paper.distribution("paper-fig9"))
    assert float(np.min(np.asarray(inst.ft_noise_std)[:, 0])) > 0.0
    ref = rollout.batched_run(setup, None, rollout.all_batched(inst), metrics_only=True)(
        params, inst)
    _metrics_agree(ref, fused.fused_run(setup, block=8, interpret=True)(params, inst))


def _triton_calls(setup, params, inst) -> int:
    """Triton calls in the kernel's program lowered for cuda (lowering runs on any host, and
    fails where a primitive of the kernel has no Triton rule)."""
    from jax import export

    with _h100_target():
        exported = export.export(
            fused.fused_run(setup), platforms=["cuda"],
            disabled_checks=[export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")],
        )(params, inst)
    return exported.mlir_module().count("xla.gpu.triton")


@contextlib.contextmanager
def _h100_target():
    """Lower for an H100 on a host without a GPU. jax <= 0.10 lowers without asking for a
    target; later versions ask the device, or an abstract mesh, which would also move the
    evaluator's constant folding off this host, so the lookup itself answers H100 here."""
    from jax._src.pallas.triton import pallas_call_registration

    info = getattr(pallas_call_registration, "gpu_info_lib", None)
    if info is None:
        yield
        return
    lookup = info.get_gpu_info
    h100 = info.get_gpu_info_from_version(info.GpuVersion.H100)
    info.get_gpu_info = lambda: h100
    try:
        yield
    finally:
        info.get_gpu_info = lookup


# the default run's smoke test: one kernel lowered for a GPU (the planar step); the rest is slow
@pytest.mark.parametrize("model", ["gen3_planar3", pytest.param("gen3", marks=pytest.mark.slow)])
def test_the_fused_kernel_lowers_to_one_triton_call_for_a_gpu(model):
    _, setup, params, inst = bench.build(model, 256, 20)
    assert _triton_calls(setup, params, inst) == 1


@pytest.mark.slow
def test_a_noisy_scenario_s_kernel_lowers_for_a_gpu():
    from vacjax.setup.scenarios import paper

    setup, params, inst = _scenario("paper-fig9", 256, 20, paper.distribution("paper-fig9"))
    assert _triton_calls(setup, params, inst) == 1


@pytest.mark.slow
def test_the_7_dof_fused_kernel_equals_the_xla_rollout():
    """gen3: the 6-D task, its 6×6 AFC margin every tenth step (one branch of a switch)."""
    _, setup, params, inst = bench.build("gen3", 8, 60)
    ref = rollout.batched_run(setup, None, rollout.all_batched(inst), metrics_only=True)(
        params, inst)
    _metrics_agree(ref, fused.fused_run(setup, block=8, interpret=True)(params, inst))


@pytest.mark.slow
def test_the_fused_kernel_runs_mjx_s_kinematics():
    """plant.kinematics = "mjx": MJX's pipeline (its index tables folded at trace time)."""
    from vacjax.setup import assemble, config, randomize

    cfg = config.load("paper-fig8-leading", (), {"plant.kinematics": "mjx"})
    cfg = cfg.replace(**{"sim.duration": 0.2, "metrics.transient": 0.03})
    setup = dataclasses.replace(assemble.setup_from_config(cfg, record_every=0), n_steps=200)
    params = assemble.params_from_config(cfg)
    inst = randomize.draw_batch(cfg, {"true_mass_jitter": 0.1},
                                randomize.cell_keys(0, 0, np.arange(8)))
    ref = rollout.batched_run(setup, None, rollout.all_batched(inst), metrics_only=True)(
        params, inst)
    _metrics_agree(ref, fused.fused_run(setup, block=8, interpret=True)(params, inst))


@pytest.mark.slow
def test_bad_kernel_arguments_are_named(planar_batch):
    setup = planar_batch[0]
    with pytest.raises(ValueError, match=r"block=100: expected a power of two"):
        fused.fused_run(setup, block=100)
    with pytest.raises(ValueError, match=r"unknown \['vel_rms'\]"):
        fused.fused_run(setup, metric_names=("vel_rms",))


@pytest.mark.slow
def test_the_fused_kernel_returns_the_metrics_asked_for(planar_batch):
    setup, params, inst, ref = planar_batch
    out = fused.fused_run(setup, block=8, interpret=True, metric_names=("vel_rmse",
                                                                       "diverged"))(params, inst)
    assert sorted(out) == ["diverged", "vel_rmse"]
    np.testing.assert_allclose(out["vel_rmse"], ref["vel_rmse"], rtol=RTOL_F32)
