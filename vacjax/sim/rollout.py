"""The closed loop over time and instances: :func:`vacjax.sim.step.step` under ``lax.scan``,
with the metrics folded in online, and ``vmap`` over instances (types in :mod:`vacjax.types`).

``rollout(setup, params, instance)`` returns the SPEC §7 metrics (accumulated online in the scan
carry) and, if ``setup.record_every > 0``, a decimated trajectory.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from vacjax.control import filters, options
from vacjax.plant import dynamics as plant_lib
from vacjax.sim import metrics as met
from vacjax.sim import programs
from vacjax.sim import sensing
from vacjax.sim.step import step
from vacjax.types import Instance, Params, Setup, SimState


INSTANCE_AXIS = "instances"  # the one axis of a device mesh over a batch's instances


def instance_mesh(devices=None) -> jax.sharding.Mesh:
    """A one-axis device mesh (:data:`INSTANCE_AXIS`) over ``devices``, default this process's
    local devices (under jax.distributed the others belong to other processes)."""
    devices = jax.local_devices() if devices is None else devices
    return jax.sharding.Mesh(np.asarray(devices), (INSTANCE_AXIS,))


def plant_for(setup: Setup) -> plant_lib.Plant:
    """The plant a Setup simulates (cached per model, kinematics path and float width)."""
    return plant_lib.load_plant(setup.model_spec or setup.model, kinematics=setup.kinematics)


def init_state(setup: Setup, plant: plant_lib.Plant, params: Params, inst: Instance) -> SimState:
    """State at t = 0: arm at rest at q0, admittance and surface integrators at the arm's state."""
    p = plant
    dtype = p.dtype
    qpos = inst.q0.astype(dtype)
    qvel = jnp.zeros_like(qpos)
    # spatial arm: orientation error from the initial orientation (plant.task_position)
    kin = plant_lib.initial_kinematics(p, qpos, qvel)
    z = jnp.zeros((p.n,), dtype)
    return SimState(
        qpos=qpos,
        qvel=qvel,
        qacc=jnp.zeros_like(qpos),
        x0=kin.x,
        x_c=kin.x,
        xdot_c=kin.xdot,
        K_d=options.choose(setup, params, "mode", lambda mode: params.K_c.astype(dtype)
                           if mode == "following" else z),
        xdot_s=kin.xdot,
        phi=params.phi.astype(dtype),
        filt_meas=filters.accel_filter_init(z),
        filt_s=filters.accel_filter_init(z),
        diverged=jnp.zeros((), bool),
        k=jnp.zeros((), jnp.int32),
        R0=kin.R if p.n >= 6 else None,
        st_v=z if setup.law == "super-twisting" else None,
        f_filt=z if setup.ft_filter else None,
        fidelity=sensing.fidelity_init(setup.fidelity, p.n, p.nv, dtype),
    )


def init_metrics(plant: plant_lib.Plant, setup: Setup | None = None) -> met.Accumulator:
    """An empty metrics accumulator for one instance of ``plant`` (with the coupled-system
    metrics when ``setup`` has the human or a surface)."""
    coupled = setup is not None and (setup.human or setup.wall)
    friction = setup is not None and setup.fidelity.friction
    return met.init(plant.n, int(sum(plant.spec.translational)), plant.dtype, n_joints=plant.nv,
                    coupled=coupled, friction=friction)


def with_instance_axis(carry: Any, inst: Instance) -> Any:
    """``carry`` (a pytree holding one :class:`SimState`) unchanged in value, every leaf but the
    step counter made to depend on ``inst``. Under ``vmap`` the scan's carry is then batched
    from its first batching pass: JAX otherwise batches the step once to find which carry
    leaves the batch reaches (all of them but the counter) and again with those, and the
    recording program's nested scan doubles that again: a fifth (gen3's metrics program) to
    a half (a paper recording program) of a closed loop's trace time. ``select(p, x, x)`` is
    ``x`` (XLA removes it); the counter stays shared by the batch so that what it indexes
    (delay lines, the margin's branch) stays unbatched."""
    p = jnp.isnan(inst.q0[0])

    def vary(x):
        return jax.lax.select(jnp.broadcast_to(p, jnp.shape(x)), x, x)

    def leaf(x):
        if isinstance(x, SimState):
            return jax.tree.map(vary, x._replace(k=None))._replace(k=x.k)
        return jax.tree.map(vary, x)

    return jax.tree.map(leaf, carry, is_leaf=lambda x: isinstance(x, SimState))


def init_carry(setup: Setup, plant: plant_lib.Plant, params: Params, inst: Instance):
    """The scan's carry at t = 0: ``(state, metrics accumulator)`` of one instance, varying
    with it from vmap's first pass (:func:`with_instance_axis`)."""
    return with_instance_axis((init_state(setup, plant, params, inst),
                               init_metrics(plant, setup)), inst)


def advance(setup: Setup, plant: plant_lib.Plant, params: Params, inst: Instance, carry):
    """One closed-loop step of one instance: ``(state, metrics accumulator)`` → the same after
    the step, and the step's :class:`Record` — the body of every rollout's scan."""
    state, acc = carry
    state, rec, terms = step(setup, plant, params, inst, state)
    return (state, met.update(acc, rec, terms, setup, plant, params)), rec


def _scan_steps(setup, plant, params, inst, carry, n_steps, record):
    def body(c, _):
        c, rec = advance(setup, plant, params, inst, c)
        return c, (rec if record else None)

    return jax.lax.scan(body, carry, None, length=n_steps)


def run(setup: Setup, params: Params, inst: Instance,
        plant: plant_lib.Plant | None = None) -> tuple[dict, dict | None, SimState]:
    """Simulate one instance: (metrics, decimated trajectory as a dict of :class:`Record`
    fields or None, final state). Pure; jit/vmap/grad it freely (see :func:`rollout` for the
    compiled, batched entry point). ``plant`` defaults to :func:`plant_for` ``(setup)``."""
    plant = plant_for(setup) if plant is None else plant
    carry = init_carry(setup, plant, params, inst)
    dec = setup.record_every
    if dec > 0:
        n_outer, rem = divmod(setup.n_steps, dec)

        def outer(c, _):
            c, recs = _scan_steps(setup, plant, params, inst, c, dec, True)
            return c, jax.tree.map(lambda a: a[0], recs)

        carry, traj = jax.lax.scan(outer, carry, None, length=n_outer)
        traj = {k: v for k, v in traj._asdict().items() if v is not None}  # unused signals
        if rem:
            carry, _ = _scan_steps(setup, plant, params, inst, carry, rem, False)
    else:
        carry, _ = _scan_steps(setup, plant, params, inst, carry, setup.n_steps, False)
        traj = None
    state, acc = carry
    out = met.finalize(acc, state.diverged, setup.dt)
    return out, traj, state


def batch_axes(tree: Any, batched: set[str]) -> Any:
    """An ``in_axes`` pytree for a Params/Instance: 0 for the named fields, None elsewhere."""
    return type(tree)(
        **{
            f.name: jax.tree.map(lambda _: 0 if f.name in batched else None, getattr(tree, f.name))
            for f in dataclasses.fields(tree)
        }
    )


def all_batched(tree: Any) -> Any:
    """``in_axes`` of a pytree whose every field has a leading batch axis."""
    return batch_axes(tree, {f.name for f in dataclasses.fields(tree)})


def batched_run(setup, params_axes: Any = None, inst_axes: Any = None, *, devices: int = 0,
                metrics_only: bool = False, lanes: int = 0,
                metric_names: tuple[str, ...] | None = None) -> Callable:
    """``fn(params, inst) -> (metrics, trajectory)`` (or metrics alone), jitted and cached.

    ``params_axes``/``inst_axes``: ``in_axes`` pytrees (:func:`batch_axes`);
    both None runs one instance. ``devices`` > 0 splits the batch over that many local devices
    with ``shard_map``: each device runs the same vmapped program on its own slice, so an
    instance's bits do not depend on how many devices share the work (an SPMD-partitioned
    ``jit`` would re-fuse the batch and change the float rounding). ``lanes`` > 0 runs each
    device's rows as ``lax.map`` over sub-batches of that many lanes (the unbatched fields
    shared by all): on XLA:CPU an instance's rounding depends on its lane and on the vmap's
    width, so a fixed width makes its bits independent of how many rows a call holds, and a
    sub-batch whose intermediates stay in cache runs faster than one wide vmap (the 7-DoF arm
    1.3–1.7× at 1024 rows on 256 lanes, docs/performance.md). ``metric_names``: return
    only these metrics; the accumulators nothing returned depends on are then dead code that
    XLA removes from the loop (a sweep of three metrics runs ~1.5× faster on the CPU); the kept
    metrics agree with the full program's to float32 rounding (the smaller loop fuses
    differently), and one program's bits stay its own."""
    key = ("run", setup, programs.AxesKey(params_axes), programs.AxesKey(inst_axes), devices,
           metrics_only, lanes, metric_names)

    def one(params, inst):
        metrics, traj, _ = run(setup, params, inst)
        if metric_names is not None:
            metrics = {k: metrics[k] for k in metric_names}
        return metrics if metrics_only else (metrics, traj)

    def build():
        if params_axes is None and inst_axes is None:
            return jax.jit(one)
        batched = jax.vmap(one, in_axes=(params_axes, inst_axes))
        if lanes > 0:
            batched = _in_sub_batches(batched, (params_axes, inst_axes), lanes)
        if devices <= 0:
            return jax.jit(batched)
        from jax.sharding import PartitionSpec as P

        # Load (and cache) the MJX model eagerly on a device of this process: under
        # jax.distributed, jax.devices()[0] may belong to another process.
        with jax.default_device(jax.local_devices()[0]):
            plant_for(setup)
        mesh = instance_mesh(jax.local_devices()[:devices])
        rows = P(INSTANCE_AXIS)
        split = lambda axes: jax.tree.map(lambda a: P() if a is None else rows, axes,
                                          is_leaf=lambda x: x is None)
        # check_vma=False: the scan carry starts from replicated Params and becomes
        # per-instance after one step; no collective is involved, so nothing to check.
        fn = jax.shard_map(batched, mesh=mesh, in_specs=(split(params_axes), split(inst_axes)),
                           out_specs=rows, check_vma=False)
        return jax.jit(fn)

    return programs.cached(key, build)


def _in_sub_batches(vmapped: Callable, axes: Any, lanes: int) -> Callable:
    """``vmapped(*args)`` over rows → ``lax.map`` of it over (rows / lanes, lanes) sub-batches,
    in order. ``axes``: the ``in_axes`` of ``args`` (0 or None per leaf, or None for a whole
    subtree); the unbatched leaves are passed to every sub-batch as they are."""
    mark = lambda a, x: jax.tree.map(lambda _: a is not None, x)  # noqa: E731

    def fn(*args):
        leaves, tree = jax.tree.flatten(args)
        rows = jax.tree.leaves(jax.tree.map(mark, axes, args, is_leaf=lambda a: a is None))
        rows_at = [i for i, r in enumerate(rows) if r]
        subs = [leaves[i].reshape((-1, lanes) + leaves[i].shape[1:]) for i in rows_at]

        def one(sub):
            full = list(leaves)
            for i, x in zip(rows_at, sub):
                full[i] = x
            return vmapped(*jax.tree.unflatten(tree, full))

        out = jax.lax.map(one, subs)
        return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), out)

    return fn


def rollout(
    setup: Setup,
    params: Params,
    inst: Instance,
    params_axes: Any = None,
    inst_axes: Any = None,
):
    """Compiled rollout. With ``params_axes``/``inst_axes`` (``in_axes`` pytrees, see
    :func:`batch_axes`) it is vmapped over the leading axis of the batched fields. The compiled
    program is cached per (setup, axes) so repeated calls never retrace."""
    return batched_run(setup, params_axes, inst_axes)(params, inst)
