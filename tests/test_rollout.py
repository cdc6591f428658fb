"""The closed loop's scan under vmap: its carry is batched from the first batching pass."""

from __future__ import annotations

import jax
import numpy as np

from vacjax.setup import assemble, config
from vacjax.sim import rollout
from vacjax.types import SimState

B = 3


def _carry_and_batch(scenario):
    cfg = config.load(scenario, overrides={"sim.duration": 0.01})
    setup = assemble.setup_from_config(cfg)
    params = assemble.params_from_config(cfg)
    inst = assemble.instance_from_config(cfg)
    plant = rollout.plant_for(setup)
    batch = assemble.repeat_rows(inst, B)

    def carry(i):
        return (rollout.init_state(setup, plant, params, i), rollout.init_metrics(plant, setup))

    return carry, inst, batch


def test_with_instance_axis_keeps_values_and_batches_all_but_the_step_counter():
    carry, inst, batch = _carry_and_batch("paper-fig14")
    plain = carry(inst)
    hinted = jax.jit(rollout.with_instance_axis)(plain, inst)
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(hinted)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert a.dtype == b.dtype

    # Inside vmap a leaf the batch reaches is a tracer; one it does not is a plain array.
    def which_batched(hint):
        seen = []

        def f(i):
            c = carry(i)
            c = rollout.with_instance_axis(c, i) if hint else c
            seen.append(jax.tree.map(lambda x: isinstance(x, jax.core.Tracer), c))
            return 0.0

        jax.vmap(f)(batch)
        return seen[0]

    plain_b, hinted_b = which_batched(False), which_batched(True)
    state_b, metrics_b = hinted_b
    assert isinstance(state_b, SimState)
    assert not state_b.k, "the step counter must stay shared by the batch"
    others = jax.tree.leaves(state_b._replace(k=None)) + jax.tree.leaves(metrics_b)
    assert all(others)
    # without the hint some of the initial carry is the same for every instance
    assert not all(jax.tree.leaves(plain_b[1]))


def test_sub_batches_share_the_unbatched_fields_and_keep_each_lanes_bits():
    """``lanes`` splits only the batched fields: 8 instances on 4 lanes, with one Params shared
    by all, equal the plain 4-instance program on each half bit for bit (the bench's closed loop
    and a sweep's fixed-width program run this way)."""
    from vacjax.bench import command as bench

    _, setup, params, inst = bench.build("gen3_planar3", 8, 20)
    axes = rollout.all_batched(inst)
    on_lanes = rollout.batched_run(setup, None, axes, lanes=4, metrics_only=True)(params, inst)
    plain = rollout.batched_run(setup, None, axes, metrics_only=True)
    halves = [plain(params, jax.tree.map(lambda x, s=s: x[s], inst))
              for s in (slice(0, 4), slice(4, 8))]
    assert set(on_lanes) == set(halves[0])
    for k, v in on_lanes.items():
        want = np.concatenate([np.asarray(h[k]) for h in halves])
        assert np.asarray(v).shape == want.shape and np.asarray(v).tobytes() == want.tobytes(), k
    assert np.isfinite(np.asarray(on_lanes["vel_rmse"])).all()
