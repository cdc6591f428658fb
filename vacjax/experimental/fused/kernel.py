"""The closed loop as one GPU kernel: each block of instances runs its whole horizon on chip.

XLA compiles a step of the batch into a few hundred kernels, and every kernel's operands and
results go through the GPU's memory (``vacjax bench --roofline``: 15 kB per planar
instance-step against a state of under 1 kB). Here the step of *one* instance — the same
:func:`vacjax.sim.rollout.advance` that every rollout scans — is traced to a jaxpr and evaluated
batch-minor (:mod:`vacjax.experimental.fused.soa`) inside one Pallas (Triton) kernel: each program holds the
state of ``block`` instances in registers, one lane per instance, and loops over the horizon;
only the inputs (read each step, from cache) and the histogram's one bin per step touch memory.
The metrics are then finished in XLA from the final carry, as :func:`vacjax.sim.rollout.run`
finishes them.

The evaluation order of a lane's arithmetic differs from XLA's fusion of the same step, so
results agree with :func:`vacjax.sim.rollout.batched_run` to float32 rounding, not bits
(``tests/test_fused.py``). ``interpret=True`` runs the same kernel through Pallas's
interpreter on any backend (the CPU tests); compiling it needs a GPU.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jcore

from vacjax.sim import metrics as met
from vacjax.sim import programs
from vacjax.sim import rollout
from vacjax.experimental.fused import soa
from vacjax.types import Setup

MEMORY_ELEMENTS = 64  # a carry leaf of more elements stays in device memory (the histogram)
BLOCK = 128  # instances per kernel program: one per thread of 4 warps
NUM_WARPS = 4

# Dtypes as they are packed into the kernel's row arrays (bool travels as int32).
_PACKED = {np.dtype(np.float32): np.float32, np.dtype(np.int32): np.int32,
           np.dtype(np.uint32): np.uint32, np.dtype(np.bool_): np.int32}


@dataclasses.dataclass(frozen=True)
class Leaf:
    """Where one flattened leaf lives: its dtype group and first row there (register leaves),
    or its own ``(size, lanes)`` array (``memory``); ``uniform``: the same in every lane (the
    step counter), a scalar in the kernel's loop."""

    shape: tuple[int, ...]
    dtype: np.dtype
    group: Any = None
    row: int = 0
    memory: int = -1
    uniform: bool = False

    @property
    def size(self) -> int:
        return math.prod(self.shape)


def _layout(avals, memory_ok: bool, uniform: set[int] = frozenset()):
    """Leaves → (specs, rows per group, memory count)."""
    counts: dict = {}
    specs, n_mem = [], 0
    for i, a in enumerate(avals):
        dtype = np.dtype(a.dtype)
        if dtype not in _PACKED:
            raise soa.Unsupported(f"a leaf of dtype {dtype}")
        shape, size = tuple(a.shape), math.prod(a.shape)
        if memory_ok and size > MEMORY_ELEMENTS:
            specs.append(Leaf(shape, dtype, memory=n_mem))
            n_mem += 1
            continue
        group = np.dtype(_PACKED[dtype])
        specs.append(Leaf(shape, dtype, group, counts.get(group, 0), uniform=i in uniform))
        counts[group] = counts.get(group, 0) + size
    return specs, counts, n_mem


def _lane_inputs(jaxpr: jcore.Jaxpr, lane_in: list[bool]) -> list[bool]:
    """Which outputs of ``jaxpr`` may differ between lanes, given which inputs do (a value is
    uniform when every operand of the equation that made it is)."""
    lane = {v: flag for v, flag in zip(jaxpr.invars, lane_in)}
    for v in jaxpr.constvars:
        lane[v] = False

    def is_lane(v):
        return False if isinstance(v, jcore.Literal) else lane.get(v, False)

    for eqn in jaxpr.eqns:
        flag = any(is_lane(v) for v in eqn.invars)
        for v in eqn.outvars:
            lane[v] = flag
    return [is_lane(v) for v in jaxpr.outvars]


def _uniform_carry(body: jcore.Jaxpr, init: jcore.Jaxpr, n_in: int) -> set[int]:
    """Carry leaves the same in every lane at t = 0 and after every step (a fixed point)."""
    lane = _lane_inputs(init, [True] * len(init.invars))
    while True:
        out = _lane_inputs(body, [True] * n_in + lane)
        new = [a or b for a, b in zip(lane, out)]
        if new == lane:
            return {i for i, flag in enumerate(lane) if not flag}
        lane = new


def _pack(leaves, specs, counts, lanes: int):
    """Batched leaves (lanes, *shape) → one (rows, lanes) array per dtype group."""
    parts: dict = {g: [] for g in counts}
    mems = []
    for x, s in zip(leaves, specs):
        x = jnp.broadcast_to(x, (lanes,) + s.shape) if jnp.ndim(x) == len(s.shape) else x
        flat = x.reshape(lanes, -1).T
        if s.memory >= 0:
            mems.append(flat.astype(s.dtype))
        else:
            parts[s.group].append(flat.astype(s.group))
    return [jnp.concatenate(parts[g], axis=0) for g in counts], mems


def _pack_shared(leaves, specs, counts) -> list:
    """Leaves every instance shares → one 1-D array per dtype group, padded to a power of two
    (a Triton block's length)."""
    parts: dict = {g: [] for g in counts}
    for x, s in zip(leaves, specs):
        parts[s.group].append(jnp.reshape(jnp.asarray(x), (-1,)).astype(s.group))
    out = []
    for g in counts:
        flat = jnp.concatenate(parts[g])
        n = 1 << max(int(flat.shape[0]) - 1, 0).bit_length()
        out.append(jnp.pad(flat, (0, n - flat.shape[0])))
    return out


def _unpack(groups: dict, mems: list, specs, lanes: int) -> list:
    out = []
    for s in specs:
        if s.memory >= 0:
            flat = mems[s.memory]
        else:
            flat = groups[s.group][s.row:s.row + s.size]
        x = flat.T.reshape((lanes,) + s.shape)
        out.append(x != 0 if s.dtype == np.bool_ else x.astype(s.dtype))
    return out


def _elements(ref, s: Leaf) -> np.ndarray:
    """A register leaf's rows of a packed ref → its batch-minor object array."""
    rows = []
    for r in range(s.row, s.row + s.size):
        v = ref[r, :]
        if s.uniform:
            v = jnp.max(v)
        rows.append(v != 0 if s.dtype == np.bool_ else v.astype(s.dtype))
    return soa.from_rows(rows, s.shape)


def _shared_elements(ref, s: Leaf) -> np.ndarray:
    """A leaf every instance shares (the Params of a batch that shares them) → scalars."""
    rows = [ref[r] for r in range(s.row, s.row + s.size)]
    return soa.from_rows([v != 0 if s.dtype == np.bool_ else v.astype(s.dtype) for v in rows],
                         s.shape)


def _kernel(body_jaxpr, body_consts, shared_specs, shared_counts, in_specs, in_counts,
            carry_specs, carry_counts, n_mem, n_steps: int, block: int, hoist: bool) -> Callable:
    shared_groups = list(shared_counts)
    in_groups, carry_groups = list(in_counts), list(carry_counts)
    carry_regs = [s for s in carry_specs if s.memory < 0]

    def kernel(*refs):
        n_s, n_in, n_c = len(shared_groups), len(in_groups), len(carry_groups)
        shared_refs = dict(zip(shared_groups, refs[:n_s]))
        refs = refs[n_s:]
        in_refs = dict(zip(in_groups, refs[:n_in]))
        carry_in = dict(zip(carry_groups, refs[n_in:n_in + n_c]))
        outs = refs[n_in + n_c + n_mem:]
        carry_out = dict(zip(carry_groups, outs[:n_c]))
        mem_refs = outs[n_c:]  # aliased with their inputs: read and updated in place
        lanes = jnp.arange(block)

        def memory(s: Leaf) -> soa.Memory:
            ref = mem_refs[s.memory]
            return soa.Memory(s.shape, s.dtype, lambda r: ref[r, lanes],
                              lambda r, v: ref.__setitem__((r, lanes), v.astype(s.dtype)), [0])

        load = lambda: ([_shared_elements(shared_refs[s.group], s) for s in shared_specs]  # noqa: E731
                        + [_elements(in_refs[s.group], s) for s in in_specs])
        hoisted = load() if hoist else None

        def body(_, regs):
            inputs = hoisted if hoist else load()
            carry, it = [], iter(regs)
            for s in carry_specs:
                if s.memory >= 0:
                    carry.append(memory(s))
                else:
                    carry.append(soa.from_rows([next(it) for _ in range(s.size)], s.shape))
            new = soa.eval_jaxpr(body_jaxpr, body_consts, inputs + carry)
            out = []
            for a, s, old in zip(new, carry_specs, carry):
                if s.memory >= 0:
                    # the step's new value of an in-memory leaf must be that leaf, updated
                    if not (isinstance(a, soa.Memory) and a.cell is old.cell):
                        raise soa.Unsupported("an in-memory carry leaf is replaced, not updated")
                    continue
                for e in soa.rows(a):
                    e = jnp.asarray(e, s.dtype)
                    out.append(e if s.uniform else jnp.broadcast_to(e, (block,)))
            return out

        init = [jnp.asarray(e) for s in carry_regs
                for e in soa.rows(_elements(carry_in[s.group], s))]
        final = jax.lax.fori_loop(0, n_steps, body, init)
        it = iter(final)
        for s in carry_regs:
            ref = carry_out[s.group]
            for r in range(s.row, s.row + s.size):
                e = next(it)
                ref[r, :] = jnp.broadcast_to(e, (block,)).astype(s.group)

    return kernel


def available() -> bool:
    """Whether the kernel can be compiled here (a GPU backend; elsewhere ``interpret=True``)."""
    return jax.default_backend() == "gpu"


def fused_run(setup: Setup, *, block: int = BLOCK, num_warps: int = NUM_WARPS,
              interpret: bool = False, metric_names: tuple[str, ...] | None = None,
              params_batched: bool = False, hoist: bool = False) -> Callable:
    """``fn(params, inst) -> metrics`` of a batch (``inst`` batched on every leaf, ``params``
    shared unless ``params_batched``), the horizon of every ``block`` instances in one kernel
    program. ``hoist``: load the inputs once before the loop (held in registers) instead of
    every step (from cache). Jitted and cached per arguments."""
    for name, value in (("block", block), ("num_warps", num_warps)):
        if not isinstance(value, int) or value < 1 or value & (value - 1):
            raise ValueError(f"fused_run {name}={value!r}: expected a power of two "
                             "(a Triton block's length, warps per program)")
    unknown = set(metric_names or ()) - set(met.METRIC_NAMES)
    if unknown:
        raise ValueError(f"fused_run metric_names: unknown {sorted(unknown)}; expected names "
                         f"of vacjax.METRIC_NAMES")
    key = ("fused", setup, block, num_warps, interpret, metric_names, params_batched, hoist)
    return programs.cached(key, lambda: jax.jit(_build(setup, block, num_warps, interpret,
                                                       metric_names, params_batched, hoist)))


def _build(setup, block, num_warps, interpret, metric_names, params_batched, hoist):
    from jax.experimental import pallas as pl

    plant = rollout.plant_for(setup)
    one = lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype)  # noqa: E731

    def fn(params, inst):
        lanes = jax.tree.leaves(inst)[0].shape[0]
        p1 = jax.tree.map(one, params) if params_batched else jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)), params)
        i1 = jax.tree.map(one, inst)
        init1 = lambda p, i: rollout.init_carry(setup, plant, p, i)  # noqa: E731
        init_j, carry1 = jax.make_jaxpr(init1, return_shape=True)(p1, i1)
        body = jax.make_jaxpr(lambda p, i, c: rollout.advance(setup, plant, p, i, c)[0])(
            p1, i1, carry1)
        in_avals = [v.aval for v in body.jaxpr.invars]
        n_in = len(jax.tree.leaves((p1, i1)))
        n_shared = 0 if params_batched else len(jax.tree.leaves(p1))
        carry_avals = in_avals[n_in:]
        uniform = _uniform_carry(body.jaxpr, init_j.jaxpr, n_in)
        # shared Params are scalars in the kernel: what depends on them alone is computed once
        # per program, not per lane
        shared_specs, shared_counts, _ = _layout(in_avals[:n_shared], memory_ok=False)
        in_specs, in_counts, _ = _layout(in_avals[n_shared:n_in], memory_ok=False)
        carry_specs, carry_counts, n_mem = _layout(carry_avals, True, uniform)

        carry = jax.vmap(init1, in_axes=(0 if params_batched else None, 0))(params, inst)
        carry_leaves, carry_tree = jax.tree.flatten(carry)
        padded = -(-lanes // block) * block
        pad = lambda x: jnp.concatenate(  # noqa: E731
            [x, jnp.repeat(x[-1:], padded - lanes, axis=0)]) if padded > lanes else x
        leaves = jax.tree.leaves((params, inst))
        shared_arrays = _pack_shared(leaves[:n_shared], shared_specs, shared_counts)
        in_leaves = [jnp.broadcast_to(x, (lanes,) + s.shape) for x, s in
                     zip(leaves[n_shared:], in_specs)]
        in_arrays, _ = _pack([pad(x) for x in in_leaves], in_specs, in_counts, padded)
        c_arrays, mem_arrays = _pack([pad(x) for x in carry_leaves], carry_specs, carry_counts,
                                     padded)

        spec = lambda rows: pl.BlockSpec((rows, block), lambda b: (0, b))  # noqa: E731
        whole = lambda n: pl.BlockSpec((n,), lambda b: (0,))  # noqa: E731
        n_inputs = len(shared_arrays) + len(in_arrays) + len(c_arrays)
        kernel = _kernel(body.jaxpr, body.consts, shared_specs, shared_counts, in_specs,
                         in_counts, carry_specs, carry_counts, n_mem, setup.n_steps, block,
                         hoist)
        from jax.experimental.pallas import triton as plt

        outs = pl.pallas_call(
            kernel,
            out_shape=[jax.ShapeDtypeStruct(a.shape, a.dtype) for a in c_arrays + mem_arrays],
            grid=(padded // block,),
            in_specs=[whole(a.shape[0]) for a in shared_arrays]
            + [spec(a.shape[0]) for a in in_arrays + c_arrays + mem_arrays],
            out_specs=[spec(a.shape[0]) for a in c_arrays + mem_arrays],
            input_output_aliases={n_inputs + j: len(c_arrays) + j
                                  for j in range(len(mem_arrays))},
            interpret=interpret,
            compiler_params=plt.CompilerParams(num_warps=num_warps, num_stages=1),
            name="vacjax_closed_loop",
        )(*shared_arrays, *in_arrays, *c_arrays, *mem_arrays)
        groups = dict(zip(carry_counts, outs[:len(c_arrays)]))
        final = _unpack(groups, list(outs[len(c_arrays):]), carry_specs, padded)
        state, acc = jax.tree.unflatten(carry_tree, [x[:lanes] for x in final])
        out = jax.vmap(lambda a, d: met.finalize(a, d, setup.dt))(acc, state.diverged)
        return out if metric_names is None else {k: out[k] for k in metric_names}

    return fn
