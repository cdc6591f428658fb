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
