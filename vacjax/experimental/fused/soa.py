"""A jaxpr of one instance, evaluated on a block of instances laid out batch-minor.

Every per-instance array of shape ``s`` becomes a numpy object array of shape ``s`` whose
elements are jax values of shape ``(lanes,)`` — one value per instance — or ``()`` where the
value is the same for every instance (a constant, the step counter). Every primitive then acts
element by element on the lanes: a 3×3 product is nine sums of three lane-wise products. That
is the shape a GPU kernel wants (:mod:`vacjax.experimental.fused.kernel` runs it inside one Pallas kernel, a
whole horizon per block with the state on chip), and it is a plain jax program, so it also runs
and is tested on the CPU.

Arrays too large to keep element by element (a carry's histogram) stay in memory as a
:class:`Memory` — rows of a ``(size, lanes)`` ref — and are read and updated in place; the
evaluator checks that an updated array's old value is never read again.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

# Primitives that act element by element (operands of equal shape, or scalars broadcast).
ELEMENTWISE = frozenset("""
    abs acos acosh add and asin asinh atan atan2 atanh cbrt ceil clamp convert_element_type cos
    cosh div eq erf erf_inv exp exp2 expm1 floor ge gt imag integer_pow is_finite le lgamma log
    log1p logistic lt max min mul ne neg nextafter not or pow real reduce_precision rem round
    rsqrt select_n shift_left shift_right_arithmetic shift_right_logical sign sin sinh sqrt
    square sub tan tanh xor population_count bitcast_convert_type
""".split())

# Primitives that pass their operands through (data movement, or a hint to one compiler).
IDENTITY = frozenset({"optimization_barrier", "copy"})

# Primitives that call one inner jaxpr on their operands.
CALLS = {"jit": "jaxpr", "pjit": "jaxpr", "closed_call": "call_jaxpr", "core_call": "call_jaxpr",
         "custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr",
         "custom_vjp_call_jaxpr": "fun_jaxpr", "remat": "jaxpr", "checkpoint": "jaxpr"}

MAX_UNROLLED_SCAN = 256  # a scan inside the step is unrolled element by element; longer is refused


class Unsupported(NotImplementedError):
    """The step uses something the batch-minor evaluator does not handle (names it)."""


@dataclasses.dataclass
class Memory:
    """A per-instance array kept in a ``(size, lanes)`` ref instead of element by element.

    ``read(rows)`` / ``write(rows, values)`` take a lane vector of flat row indices.
    ``version`` guards the in-place update: every update makes a new Memory and retires the
    old one, whose value may then no longer be read."""

    shape: tuple[int, ...]
    dtype: Any
    read: Callable
    write: Callable
    cell: list  # [current version], shared by every Memory of one ref
    version: int = 0

    def check(self, what: str) -> None:
        if self.cell[0] != self.version:
            raise Unsupported(f"{what}: reads an in-memory array after it was updated in place")

    def updated(self) -> "Memory":
        self.check("update")
        self.cell[0] += 1
        return dataclasses.replace(self, version=self.cell[0])


@dataclasses.dataclass
class Keys:
    """A per-instance array of typed PRNG keys: ``base`` holds each key's raw words (an object
    array of shape ``keys shape + impl.key_shape``); ``impl`` is the key's PRNG."""

    base: np.ndarray
    impl: Any

    @property
    def shape(self) -> tuple[int, ...]:
        return self.base.shape[:self.base.ndim - len(self.impl.key_shape)]


def is_constant(x) -> bool:
    return isinstance(x, (np.generic, np.ndarray, int, float, bool))


def lanes_of(x) -> int | None:
    """The lane count of an element (None for a uniform one)."""
    shape = np.shape(x)
    return shape[0] if shape else None


def constant_array(value: Any) -> np.ndarray:
    """A concrete array as an object array of numpy scalars."""
    arr = np.asarray(value)
    out = np.empty(arr.shape, object)
    for idx in np.ndindex(arr.shape):
        out[idx] = arr[idx]
    return out


def from_rows(rows: list, shape: tuple[int, ...]) -> np.ndarray:
    """Elements in row-major order → an object array of ``shape``."""
    out = np.empty((len(rows),), object)
    for i, r in enumerate(rows):
        out[i] = r
    return out.reshape(shape)


def rows(x: np.ndarray) -> list:
    """An object array's elements in row-major order."""
    return list(np.asarray(x, object).reshape(-1))


# ------------------------------------------------------------------------------------------
# One primitive on elements
# ------------------------------------------------------------------------------------------


def _bind(prim, vals: list, params: dict):
    """``prim`` on one element of each operand: on numpy constants folded at trace time, else
    on lane vectors (uniform operands broadcast to the lanes)."""
    if all(is_constant(v) for v in vals):
        with jax.ensure_compile_time_eval():
            out = prim.bind(*[jnp.asarray(v) for v in vals], **params)
        return np.asarray(out)[()] if not prim.multiple_results else [np.asarray(o)[()] for o in out]
    n = max((lanes_of(v) or 0) for v in vals)
    if n:
        vals = [v if lanes_of(v) == n else jnp.broadcast_to(jnp.asarray(v), (n,)) for v in vals]
    else:
        vals = [jnp.asarray(v) for v in vals]
    if prim is lax.erf_inv_p and vals[0].dtype == jnp.float32:
        return _erf_inv32(vals[0])
    return prim.bind(*vals, **params)


# Giles (2010), "Approximating the erfinv function", single precision: w < 5 and w ≥ 5 branches,
# highest degree first, as XLA's float32 erf_inv evaluated them up to jax 0.11.
_ERF_INV32 = (
    (2.81022636e-08, 3.43273939e-07, -3.5233877e-06, -4.39150654e-06, 0.00021858087,
     -0.00125372503, -0.00417768164, 0.246640727, 1.50140941),
    (-0.000200214257, 0.000100950558, 0.00134934322, -0.00367342844, 0.00573950773,
     -0.0076224613, 0.00943887047, 1.00167406, 2.83297682),
)


def _erf_inv32(x: jax.Array) -> jax.Array:
    """float32 erf⁻¹ (the sensor noise's normal draws) with plain multiply-adds: from jax 0.12
    the Pallas Triton rule for erf_inv evaluates its polynomial with ``fmuladd``, which Triton
    lowering lacks. Up to jax 0.11 that rule computed this same sequence."""
    w = -jnp.log1p(x * -x)
    small = w < 5.0
    w = jnp.where(small, w - 2.5, jnp.sqrt(w) - 3.0)
    p = jnp.where(small, _ERF_INV32[0][0], _ERF_INV32[1][0])
    for lo, hi in zip(_ERF_INV32[0][1:], _ERF_INV32[1][1:]):
        p = jnp.where(small, lo, hi) + p * w
    return jnp.where(jnp.abs(x) == 1.0, jnp.inf * x, p * x)


def _elementwise(prim, args: list, params: dict, out_aval) -> np.ndarray:
    shape = tuple(out_aval.shape)
    args = [np.broadcast_to(a, shape) for a in args]
    out = np.empty(shape, object)
    for idx in np.ndindex(shape):
        out[idx] = _bind(prim, [a[idx] for a in args], params)
    return out


def _fold(fn, elems: list):
    acc = elems[0]
    for e in elems[1:]:
        acc = fn(acc, e)
    return acc


def _binary(name: str) -> Callable:
    prim = {"add": lax.add_p, "max": lax.max_p, "min": lax.min_p, "or": lax.or_p,
            "and": lax.and_p, "mul": lax.mul_p}[name]
    return lambda a, b: _bind(prim, [a, b], {})


def _reduce(op: str, x: np.ndarray, axes) -> np.ndarray:
    axes = tuple(axes)
    keep = [d for d in range(x.ndim) if d not in axes]
    moved = np.transpose(x, keep + list(axes)).reshape([x.shape[d] for d in keep] + [-1])
    out = np.empty(moved.shape[:-1], object)
    fn = _binary(op)
    for idx in np.ndindex(out.shape):
        out[idx] = _fold(fn, list(moved[idx]))
    return out


def _arg_reduce(x: np.ndarray, axes, index_dtype, largest: bool) -> np.ndarray:
    (axis,) = axes
    moved = np.moveaxis(x, axis, -1)
    out = np.empty(moved.shape[:-1], object)
    better = lax.gt_p if largest else lax.lt_p
    for idx in np.ndindex(out.shape):
        best, at = moved[idx][0], np.asarray(0, index_dtype)[()]
        for j, v in enumerate(list(moved[idx])[1:], start=1):
            take = _bind(better, [v, best], {})
            best = _bind(lax.select_n_p, [take, best, v], {})
            at = _bind(lax.select_n_p, [take, at, np.asarray(j, index_dtype)[()]], {})
        out[idx] = at
    return out


def _dot_general(lhs, rhs, dimension_numbers, preferred_element_type, **_) -> np.ndarray:
    (lc, rc), (lb, rb) = dimension_numbers
    lf = [d for d in range(lhs.ndim) if d not in lc and d not in lb]
    rf = [d for d in range(rhs.ndim) if d not in rc and d not in rb]
    L = np.transpose(lhs, list(lb) + lf + list(lc))
    R = np.transpose(rhs, list(rb) + list(rc) + rf)
    nb, nl, nc = len(lb), len(lf), len(lc)
    bshape, lshape = L.shape[:nb], L.shape[nb:nb + nl]
    cshape, rshape = L.shape[nb + nl:], R.shape[nb + nc:]
    out = np.empty(bshape + lshape + rshape, object)
    cvt = lambda v: v if preferred_element_type is None else _bind(  # noqa: E731
        lax.convert_element_type_p, [v], {"new_dtype": preferred_element_type,
                                          "weak_type": False, "sharding": None})
    for b in np.ndindex(bshape):
        for i in np.ndindex(lshape):
            for j in np.ndindex(rshape):
                terms = [_bind(lax.mul_p, [cvt(L[b + i + c]), cvt(R[b + c + j])], {})
                         for c in np.ndindex(cshape)]
                out[b + i + j] = _fold(_binary("add"), terms)
    return out


def _static_positions(shape, fn: Callable) -> np.ndarray:
    """``fn`` applied to the flat positions of an array of ``shape`` (int32): where each output
    element of a gather with constant indices comes from."""
    pos = np.arange(max(math.prod(shape), 1), dtype=np.int32)[:math.prod(shape)].reshape(shape)
    with jax.ensure_compile_time_eval():
        return np.asarray(fn(jnp.asarray(pos)))


def _one_indexed_dim(operand_shape, index_map, collapsed, window_shape):
    """The operand dimension a gather/scatter indexes when it indexes one, with full windows
    over every other dimension (a row of a delay line, a bin of a histogram); else None."""
    if len(index_map) != 1 or tuple(collapsed) != tuple(index_map):
        return None
    (d,) = index_map
    rest = tuple(n for i, n in enumerate(operand_shape) if i != d)
    return d if tuple(window_shape) == rest else None


def _clamp_index(i, top: int):
    """An index element as int32 in [0, top]."""
    return _bind(lax.clamp_p, [np.int32(0), _convert(i, np.int32), np.int32(top)], {})


def _clamped(i, size: int):
    """(``i`` clamped into [0, size), whether it was inside)."""
    i = _convert(i, np.int32)
    inside = _bind(lax.and_p, [_bind(lax.ge_p, [i, np.int32(0)], {}),
                               _bind(lax.lt_p, [i, np.int32(size)], {})], {})
    return _clamp_index(i, size - 1), inside


def _row_block(start, stride: int, count: int) -> list:
    """Flat rows ``start·stride + r``, r < count, of an in-memory array (``start`` a row index,
    constant or per lane)."""
    base = np.int32(start * stride) if isinstance(start, int) else _bind(
        lax.mul_p, [start, np.int32(stride)], {})
    return [_bind(lax.add_p, [base, np.int32(r)], {}) for r in range(count)]


def _gather(operand, indices, **params) -> np.ndarray:
    if not isinstance(operand, Memory) and all(is_constant(v) for v in rows(indices)):
        idx = np.asarray([np.asarray(v) for v in rows(indices)]).reshape(indices.shape)
        idx = idx.astype(np.int32) if idx.size else np.zeros(indices.shape, np.int32)
        at = _static_positions(operand.shape, lambda p: lax.gather_p.bind(
            p, jnp.asarray(idx), **{**params, "fill_value": -1}))
        flat = rows(operand)
        out = np.empty(at.shape, object)
        for k in np.ndindex(at.shape):
            out[k] = flat[at[k]] if at[k] >= 0 else np.zeros((), operand_dtype(flat))[()]
        return out
    dn = params["dimension_numbers"]
    sizes = params["slice_sizes"]
    shape = tuple(operand.shape)
    d = _one_indexed_dim(shape, dn.start_index_map, dn.collapsed_slice_dims,
                         tuple(n for i, n in enumerate(sizes) if i != dn.start_index_map[0])) \
        if len(dn.start_index_map) == 1 else None
    if d is None or indices.shape[-1:] != (1,) or dn.operand_batching_dims:
        raise Unsupported(f"gather with per-instance indices and dimension numbers {dn}")
    window = tuple(n for i, n in enumerate(shape) if i != d)
    out = _gather_rows(operand, indices, d, window, params["mode"])
    # (index dims…, window dims…) → the window at the output's offset dims
    offset = [int(o) for o in dn.offset_dims]
    order = [None] * out.ndim
    for j, o in enumerate(offset):
        order[o] = indices.ndim - 1 + j
    rest = iter(range(indices.ndim - 1))
    return np.transpose(out, [next(rest) if o is None else o for o in order])


def _gather_rows(operand, indices, d: int, window, mode) -> np.ndarray:
    """``operand`` at per-lane positions along its dimension ``d``: (index dims…, window…)."""
    shape = tuple(operand.shape)
    fill = mode == lax.GatherScatterMode.FILL_OR_DROP
    out = np.empty(indices.shape[:-1] + window, object)
    if isinstance(operand, Memory):
        if d != 0:
            raise Unsupported("gather along an inner dimension of an in-memory array")
        operand.check("gather")
        size = math.prod(window)
        for k in np.ndindex(indices.shape[:-1]):
            i, inside = _clamped(indices[k + (0,)], shape[0])
            for row, w in zip(_row_block(i, size, size), np.ndindex(window)):
                v = operand.read(row)
                out[k + w] = _masked(v, inside) if fill else v
        return out
    moved = np.moveaxis(operand, d, 0)
    for k in np.ndindex(indices.shape[:-1]):
        i, inside = _clamped(indices[k + (0,)], shape[d])
        for w in np.ndindex(window):
            v = _select_by_index(i, [moved[(j,) + w] for j in range(shape[d])])
            out[k + w] = _masked(v, inside) if fill else v
    return out


def _masked(v, keep):
    zero = np.zeros((), operand_dtype([v]))[()]
    return _bind(lax.select_n_p, [keep, zero, v], {})


def operand_dtype(flat: list):
    return np.asarray(flat[0]).dtype if is_constant(flat[0]) else flat[0].dtype


def _convert(x, dtype):
    if getattr(x, "dtype", None) == np.dtype(dtype):  # already that type: no op to emit
        return x
    return _bind(lax.convert_element_type_p, [x], {"new_dtype": np.dtype(dtype),
                                                  "weak_type": False, "sharding": None})


def _select_by_index(i, elems: list):
    """``elems[i]`` for a per-lane integer ``i`` (a select over the candidates)."""
    out = elems[0]
    for j, e in enumerate(elems[1:], start=1):
        hit = _bind(lax.eq_p, [i, np.int32(j)], {})
        out = _bind(lax.select_n_p, [hit, out, e], {})
    return out


def _scatter(prim_name, operand, indices, updates, *, dimension_numbers, mode, **_):
    """``scatter``/``scatter-add`` at per-instance indices into one indexed dimension: each
    update lands on the element its lane's index names (a select per candidate), or, in
    memory, is read, combined and written back at that row."""
    dn = dimension_numbers
    shape = tuple(operand.shape)
    batch = indices.shape[:-1]
    # the updates as (scatter dims…, window dims…)
    wd = tuple(int(d) for d in dn.update_window_dims)
    updates = np.transpose(updates, [d for d in range(updates.ndim) if d not in wd] + list(wd))
    window = tuple(updates.shape[len(batch):])
    d = _one_indexed_dim(shape, dn.scatter_dims_to_operand_dims, dn.inserted_window_dims,
                         window) if indices.shape[-1:] == (1,) else None
    if d is None or dn.operand_batching_dims or updates.shape[:len(batch)] != batch:
        raise Unsupported(f"{prim_name} with dimension numbers {dn}")
    combine = {"scatter-add": lax.add_p, "scatter_add": lax.add_p, "scatter": None}[prim_name]
    drop = mode == lax.GatherScatterMode.FILL_OR_DROP
    if isinstance(operand, Memory):
        if d != 0:
            raise Unsupported(f"{prim_name} along an inner dimension of an in-memory array")
        size = math.prod(window)
        for k in np.ndindex(batch):
            operand.check(prim_name)
            i, inside = _clamped(indices[k + (0,)], shape[0])
            for row, w in zip(_row_block(i, size, size), np.ndindex(window)):
                old = operand.read(row)
                new = updates[k + w] if combine is None else _bind(combine, [old, updates[k + w]],
                                                                   {})
                operand.write(row, _bind(lax.select_n_p, [inside, old, new], {}) if drop else new)
            operand = operand.updated()
        return operand
    out = np.moveaxis(np.array(operand, object), d, 0)
    for k in np.ndindex(batch):
        i, inside = _clamped(indices[k + (0,)], shape[d])
        for j in range(shape[d]):
            hit = _bind(lax.eq_p, [i, np.int32(j)], {})
            if drop:
                hit = _bind(lax.and_p, [inside, hit], {})
            for w in np.ndindex(window):
                old = out[(j,) + w]
                new = updates[k + w] if combine is None else _bind(combine, [old, updates[k + w]],
                                                                   {})
                out[(j,) + w] = _bind(lax.select_n_p, [hit, old, new], {})
    return np.moveaxis(out, 0, d)


def _starts(starts, shape, sizes) -> list:
    """Dynamic-slice offsets clamped as XLA clamps them (the window inside the array)."""
    return [int(np.clip(int(s), 0, d - n)) if is_constant(s) else _clamp_index(s, d - n)
            for s, d, n in zip(starts, shape, sizes)]


def _dynamic_slice(operand, *starts, slice_sizes):
    sizes = tuple(slice_sizes)
    if isinstance(operand, Memory):
        return _memory_window(operand, starts, sizes)
    out = np.array(operand, object)
    for d, s in enumerate(_starts(starts, operand.shape, sizes)):
        moved = np.moveaxis(out, d, 0)
        if isinstance(s, int):
            out = np.moveaxis(moved[s:s + sizes[d]], 0, d)
            continue
        cut = np.empty((sizes[d],) + moved.shape[1:], object)
        for j in range(sizes[d]):
            at = _bind(lax.add_p, [s, np.int32(j)], {})
            for w in np.ndindex(moved.shape[1:]):
                cut[(j,) + w] = _select_by_index(at, [moved[(m,) + w]
                                                      for m in range(moved.shape[0])])
        out = np.moveaxis(cut, 0, d)
    return out


def _window_rows(operand: Memory, starts, sizes):
    """Flat rows of a window of an in-memory array that starts at a (per-lane) row."""
    shape = operand.shape
    if tuple(sizes[1:]) != tuple(shape[1:]):
        raise Unsupported("a dynamic window of an in-memory array narrower than its rows")
    return _row_block(_starts(starts, shape, sizes)[0], math.prod(shape[1:]), math.prod(sizes))


def _memory_window(operand: Memory, starts, sizes):
    operand.check("dynamic_slice")
    return from_rows([operand.read(r) for r in _window_rows(operand, starts, sizes)], sizes)


def _dynamic_update_slice(operand, update, *starts):
    if isinstance(operand, Memory):
        operand.check("dynamic_update_slice")
        for r, v in zip(_window_rows(operand, starts, update.shape), rows(update)):
            operand.write(r, v)
        return operand.updated()
    begin = _starts(starts, operand.shape, update.shape)
    out = np.array(operand, object)
    if all(isinstance(b, int) for b in begin):
        out[tuple(slice(b, b + n) for b, n in zip(begin, update.shape))] = update
        return out
    for p in np.ndindex(operand.shape):
        val = out[p]
        for u in np.ndindex(update.shape):
            hit = None
            for b, ud, pd in zip(begin, u, p):
                if isinstance(b, int):
                    if b + ud != pd:
                        hit = False
                        break
                    continue
                h = _bind(lax.eq_p, [_bind(lax.add_p, [b, np.int32(ud)], {}), np.int32(pd)], {})
                hit = h if hit is None else _bind(lax.and_p, [hit, h], {})
            if hit is False:
                continue
            val = update[u] if hit is None else _bind(lax.select_n_p, [hit, val, update[u]], {})
        out[p] = val
    return out


def _broadcast_in_dim(x, shape, broadcast_dimensions, **_):
    expanded = [1] * len(shape)
    for src, dst in enumerate(broadcast_dimensions):
        expanded[dst] = x.shape[src]
    return np.array(np.broadcast_to(np.reshape(x, expanded), tuple(shape)), object)


def _iota(dtype, shape, dimension, **_):
    idx = np.arange(shape[dimension], dtype=dtype)
    expanded = [1] * len(shape)
    expanded[dimension] = shape[dimension]
    return constant_array(np.broadcast_to(idx.reshape(expanded), tuple(shape)))


def _cumulative(op: str, x, axis, reverse):
    fn = _binary(op)
    moved = np.moveaxis(np.array(x, object), axis, -1)
    out = np.empty(moved.shape, object)
    for idx in np.ndindex(moved.shape[:-1]):
        seq = list(moved[idx])[::-1] if reverse else list(moved[idx])
        acc, res = None, []
        for v in seq:
            acc = v if acc is None else fn(acc, v)
            res.append(acc)
        out[idx] = res[::-1] if reverse else res
    return np.moveaxis(out, -1, axis)


def _pad(x, value, padding_config):
    out = x
    for axis, (lo, hi, interior) in enumerate(padding_config):
        if lo < 0 or hi < 0:
            raise Unsupported("pad with negative padding")
        parts = []
        moved = np.moveaxis(out, axis, 0)
        fill = np.empty((1,) + moved.shape[1:], object)
        fill.fill(value)
        for i in range(moved.shape[0]):
            parts.append(moved[i:i + 1])
            if i < moved.shape[0] - 1:
                parts.extend([fill] * interior)
        parts = [fill] * lo + parts + [fill] * hi
        out = np.moveaxis(np.concatenate(parts, axis=0), 0, axis)
    return out


def _platform_index(platforms, **_):
    """Which branch of ``lax.platform_dependent`` runs: the GPU's, else the default."""
    for i, group in enumerate(platforms):
        if group is not None and any(p in ("cuda", "rocm", "gpu") for p in group):
            return np.int32(i)
    return np.int32(len(platforms) - 1 if platforms and platforms[-1] is None else len(platforms))


# ------------------------------------------------------------------------------------------
# The evaluator
# ------------------------------------------------------------------------------------------


def as_array(x) -> np.ndarray | Memory | Keys:
    """An operand as the evaluator holds it: object arrays, memory and keys as they are, a
    lone lane vector as a 0-d array of it, anything else as a constant."""
    if isinstance(x, (Memory, Keys)) or (isinstance(x, np.ndarray) and x.dtype == object):
        return x
    if is_constant(x):
        return constant_array(x)
    return from_rows([x], ())


def eval_jaxpr(jaxpr: jcore.Jaxpr, consts: list, args: list) -> list:
    """Evaluate ``jaxpr`` on batch-minor operands (object arrays or :class:`Memory`)."""
    env: dict = {}

    def read(v):
        if isinstance(v, jcore.Literal):
            return constant_array(np.asarray(v.val, v.aval.dtype))
        x = env[v]
        if isinstance(x, Memory):
            x.check(str(v))
        return x

    for v, x in zip(jaxpr.constvars, consts):  # a closed jaxpr's constants: concrete arrays
        env[v] = x if isinstance(x, np.ndarray) and x.dtype == object else constant_array(x)
    for v, x in zip(jaxpr.invars, args):
        env[v] = as_array(x)
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        outs = apply(eqn, ins)
        for v, o in zip(eqn.outvars, outs):
            if not isinstance(v, jcore.DropVar):
                env[v] = o
    return [read(v) for v in jaxpr.outvars]


def _closed(j) -> tuple[jcore.Jaxpr, list]:
    return (j.jaxpr, list(j.consts)) if isinstance(j, jcore.ClosedJaxpr) else (j, [])


def _folded(eqn, ins: list) -> list:
    """An equation on constants only (index tables, MJX's model data), evaluated at trace time."""
    arrays = [np.asarray([np.asarray(e) for e in rows(x)]).reshape(x.shape).astype(v.aval.dtype)
              if x.size else np.zeros(x.shape, v.aval.dtype) for x, v in zip(ins, eqn.invars)]
    with jax.ensure_compile_time_eval():
        out = eqn.primitive.bind(*[jnp.asarray(a) for a in arrays], **eqn.params)
    outs = out if eqn.primitive.multiple_results else [out]
    return [constant_array(np.asarray(o)) for o in outs]


def _no_memory(name: str, ins: list) -> None:
    if any(isinstance(x, Memory) for x in ins):
        raise Unsupported(f"{name} on an in-memory array")


def apply(eqn, ins: list) -> list:
    """One equation on batch-minor operands → its outputs."""
    name, p = eqn.primitive.name, eqn.params
    if name in IDENTITY:
        return ins
    if ins and all(isinstance(x, np.ndarray) and all(is_constant(e) for e in rows(x))
                   for x in ins) and not name.startswith("random_"):
        return _folded(eqn, ins)
    if name == "threefry2x32":
        return _threefry_eqn(ins)
    if name == "iota_2x32_shape":  # a uint64 iota of ``shape`` as (high, low) uint32 words
        count = np.arange(math.prod(p["shape"]), dtype=np.uint64).reshape(p["shape"])
        return [constant_array((count >> np.uint64(32)).astype(np.uint32)),
                constant_array((count & np.uint64(0xFFFFFFFF)).astype(np.uint32))]
    if name.startswith("random_") or any(isinstance(x, Keys) for x in ins) and name not in CALLS:
        return _keys_apply(eqn, ins)
    if name in CALLS:
        if CALLS[name] not in p:
            raise Unsupported(f"primitive {name} without its {CALLS[name]!r}")
        inner, consts = _closed(p[CALLS[name]])
        return eval_jaxpr(inner, consts, ins)
    if name in ELEMENTWISE:
        _no_memory(name, ins)
        return [_elementwise(eqn.primitive, ins, p, eqn.outvars[0].aval)]
    if name in ("scatter-add", "scatter_add", "scatter"):
        _no_memory(name, ins[1:])
        return [_scatter(name, *ins, **p)]
    if name == "gather":
        _no_memory(name, ins[1:])
        return [_gather(*ins, **p)]
    if name == "dynamic_slice":
        _no_memory(name, ins[1:])
        return [_dynamic_slice(ins[0], *[x[()] for x in ins[1:]], slice_sizes=p["slice_sizes"])]
    if name == "dynamic_update_slice":
        _no_memory(name, ins[1:])
        return [_dynamic_update_slice(ins[0], ins[1], *[x[()] for x in ins[2:]])]
    _no_memory(name, ins)
    if name == "slice":
        strides = p["strides"] or (1,) * len(p["start_indices"])
        x = ins[0][tuple(slice(s, l, st) for s, l, st in zip(p["start_indices"],
                                                             p["limit_indices"], strides))]
        return [np.array(x, object)]
    if name == "squeeze":
        return [np.squeeze(ins[0], axis=tuple(p["dimensions"]))]
    if name == "reshape":
        return [np.reshape(ins[0], tuple(p["new_sizes"]))]
    if name == "expand_dims":
        return [np.expand_dims(ins[0], tuple(p["dimensions"]))]
    if name == "broadcast_in_dim":
        return [_broadcast_in_dim(ins[0], **p)]
    if name == "transpose":
        return [np.transpose(ins[0], tuple(p["permutation"]))]
    if name == "rev":
        return [np.flip(ins[0], axis=tuple(p["dimensions"]))]
    if name == "concatenate":
        return [np.concatenate(ins, axis=p["dimension"])]
    if name == "stack":
        return [np.stack(ins, axis=p["axis"])]
    if name == "split":
        edges = np.cumsum(p["sizes"])[:-1]
        return list(np.split(ins[0], edges, axis=p["axis"]))
    if name == "unstack":
        return _unstack(ins[0], p["axis"])
    if name == "pad":
        return [_pad(ins[0], ins[1][()], p["padding_config"])]
    if name == "iota":
        return [_iota(**p)]
    if name == "empty":  # uninitialised (jax >= 0.11): any contents will do, zeros are XLA's
        return [constant_array(np.zeros(p["shape"], p["dtype"]))]
    if name in ("reduce_sum", "reduce_max", "reduce_min", "reduce_or", "reduce_and",
                "reduce_prod"):
        op = {"reduce_sum": "add", "reduce_max": "max", "reduce_min": "min",
              "reduce_or": "or", "reduce_and": "and", "reduce_prod": "mul"}[name]
        return [_reduce(op, ins[0], p["axes"])]
    if name in ("argmax", "argmin"):
        return [_arg_reduce(ins[0], p["axes"], p["index_dtype"], name == "argmax")]
    if name in ("cumsum", "cummax", "cummin", "cumprod"):
        op = {"cumsum": "add", "cummax": "max", "cummin": "min", "cumprod": "mul"}[name]
        return [_cumulative(op, ins[0], p["axis"], p["reverse"])]
    if name == "dot_general":
        return [_dot_general(*ins, **p)]
    if name == "platform_index":
        return [constant_array(_platform_index(**p))]
    if name == "tile":
        return [np.tile(ins[0], tuple(p["reps"]))]
    if name == "cond":
        return _cond(ins[0][()], ins[1:], p["branches"])
    if name == "scan":
        return _scan(ins, **p)
    raise Unsupported(f"primitive {name}")


HANDLED = frozenset({
    "scatter-add", "scatter_add", "scatter", "slice", "squeeze", "reshape", "expand_dims",
    "broadcast_in_dim", "transpose", "rev", "concatenate", "stack", "split", "unstack", "pad",
    "iota", "empty", "reduce_sum", "reduce_max", "reduce_min", "reduce_or", "reduce_and",
    "reduce_prod", "argmax", "argmin", "cumsum", "cummax", "cummin", "cumprod", "dot_general",
    "gather", "dynamic_slice", "dynamic_update_slice", "platform_index", "cond", "scan",
    "threefry2x32", "random_wrap", "random_unwrap", "random_split", "random_fold_in",
    "random_bits", "iota_2x32_shape", "tile",
}) | ELEMENTWISE | IDENTITY | frozenset(CALLS)


def unsupported(jaxpr: jcore.Jaxpr) -> set[str]:
    """The primitives of ``jaxpr`` (and of the jaxprs inside it) this evaluator lacks. An
    equation on constants alone is folded at trace time whatever its primitive (MJX sorts its
    model's index tables), so a primitive listed here may still run."""
    missing = set()
    for eqn in jaxpr.eqns:
        if eqn.primitive.name not in HANDLED:
            missing.add(eqn.primitive.name)
        for v in eqn.params.values():
            for j in (v if isinstance(v, (tuple, list)) else [v]):
                if isinstance(j, (jcore.ClosedJaxpr, jcore.Jaxpr)):
                    missing |= unsupported(_closed(j)[0])
    return missing


# ------------------------------------------------------------------------------------------
# Typed PRNG keys
# ------------------------------------------------------------------------------------------

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def threefry2x32(k1, k2, x1, x2):
    """Threefry-2x32 with 20 rounds (Salmon et al. 2011), as ``jax.random``'s threefry PRNG
    computes it, on uint32 elements."""
    u32 = lambda v: np.uint32(v)  # noqa: E731
    add = lambda a, b: _bind(lax.add_p, [a, b], {})  # noqa: E731
    xor = lambda a, b: _bind(lax.xor_p, [a, b], {})  # noqa: E731

    def rotl(v, r):
        return _bind(lax.or_p, [_bind(lax.shift_left_p, [v, u32(r)], {}),
                                _bind(lax.shift_right_logical_p, [v, u32(32 - r)], {})], {})

    ks = [k1, k2, xor(xor(k1, k2), u32(0x1BD11BDA))]
    x = [add(x1, ks[0]), add(x2, ks[1])]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x[0] = add(x[0], x[1])
            x[1] = xor(x[0], rotl(x[1], r))
        x[0] = add(x[0], ks[(i + 1) % 3])
        x[1] = add(add(x[1], ks[(i + 2) % 3]), u32(i + 1))
    return x


def _threefry_eqn(ins) -> list:
    shape = np.broadcast_shapes(*[x.shape for x in ins])
    ins = [np.broadcast_to(x, shape) for x in ins]
    outs = [np.empty(shape, object), np.empty(shape, object)]
    for idx in np.ndindex(shape):
        a, b = threefry2x32(*[x[idx] for x in ins])
        outs[0][idx], outs[1][idx] = a, b
    return outs


_KEY_FNS: dict = {}


def _key_fn(name: str, impl, fn: Callable, avals: tuple) -> tuple[jcore.Jaxpr, list]:
    """The jaxpr of ``fn`` (one key's raw words → raw words or bits), cached."""
    key = (name, impl, avals)
    if key not in _KEY_FNS:
        closed = jax.make_jaxpr(fn)(*[jax.ShapeDtypeStruct(s, d) for s, d in avals])
        _KEY_FNS[key] = (closed.jaxpr, list(closed.consts))
    return _KEY_FNS[key]


def _per_key(keys: Keys, name: str, fn: Callable, extra=(), out_key: bool = True):
    """``fn(raw key, *extra element)`` for every key of ``keys``; its outputs stacked."""
    impl = keys.impl
    kshape = tuple(impl.key_shape)
    results = {}
    for idx in np.ndindex(keys.shape):
        extras = [np.asarray(x, object)[idx] for x in extra]
        avals = ((kshape, np.dtype(np.uint32)),) + tuple(
            ((), np.dtype(operand_dtype([e]))) for e in extras)
        jaxpr, consts = _key_fn(name, impl, fn, avals)
        (results[idx],) = eval_jaxpr(jaxpr, consts, [keys.base[idx]] + [
            from_rows([e], ()) for e in extras])
    first = next(iter(results.values()))
    out = np.empty(keys.shape + first.shape, object)
    for idx, r in results.items():
        out[idx] = r
    return Keys(out, impl) if out_key else out


def _unstack(x: np.ndarray, axis: int) -> list:
    """``lax.unstack`` (jax >= 0.11 splits arrays and PRNG keys into their rows with it)."""
    return [np.array(np.squeeze(part, axis), object) for part in np.split(x, x.shape[axis], axis)]


def _keys_apply(eqn, ins: list) -> list:
    name, p = eqn.primitive.name, eqn.params
    if name == "random_wrap":
        return [Keys(np.array(ins[0], object), p["impl"])]
    if name == "random_unwrap":
        return [ins[0].base]
    if name == "random_split":
        shape = tuple(p["shape"])
        return [_per_key(ins[0], f"split{shape}", lambda k: ins[0].impl.split(k, shape))]
    if name == "random_fold_in":
        keys, msgs = ins
        msgs = np.broadcast_to(msgs, keys.shape)
        return [_per_key(keys, "fold_in", lambda k, m: keys.impl.fold_in(k, m), (msgs,))]
    if name == "random_bits":
        width, shape = p["bit_width"], tuple(p["shape"])
        return [_per_key(ins[0], f"bits{width}{shape}",
                         lambda k: ins[0].impl.random_bits(k, width, shape), out_key=False)]
    keys = ins[0]
    if not isinstance(keys, Keys) or any(isinstance(x, Keys) for x in ins[1:]):
        raise Unsupported(f"{name} on PRNG keys")
    trail = len(keys.impl.key_shape)
    kshape = tuple(keys.impl.key_shape)
    base = keys.base
    if name == "unstack":
        return [Keys(part, keys.impl) for part in _unstack(base, p["axis"])]
    if name == "slice":
        strides = p["strides"] or (1,) * len(p["start_indices"])
        out = base[tuple(slice(s, l, st) for s, l, st in zip(p["start_indices"],
                                                             p["limit_indices"], strides))]
    elif name == "squeeze":
        out = np.squeeze(base, axis=tuple(p["dimensions"]))
    elif name == "reshape":
        out = np.reshape(base, tuple(p["new_sizes"]) + kshape)
    elif name == "broadcast_in_dim":
        rank = len(p["shape"])
        out = _broadcast_in_dim(base, tuple(p["shape"]) + kshape, tuple(
            p["broadcast_dimensions"]) + tuple(range(rank, rank + trail)))
    else:
        raise Unsupported(f"{name} on PRNG keys")
    return [Keys(np.array(out, object), keys.impl)]


def _cond(index, operands: list, branches) -> list:
    """``lax.cond``/``switch``: a constant index picks its branch; otherwise every branch is
    evaluated and each output element selected per lane (a lane's branch may differ from its
    neighbour's)."""
    if is_constant(index):
        inner, consts = _closed(branches[int(np.clip(int(index), 0, len(branches) - 1))])
        return eval_jaxpr(inner, consts, operands)
    if any(isinstance(x, (Memory, Keys)) for x in operands):
        raise Unsupported("cond with a traced branch index over in-memory arrays or PRNG keys")
    if lanes_of(index) is None:
        return _uniform_switch(index, operands, branches)
    outs = [eval_jaxpr(*_closed(b), operands) for b in branches]
    index = _clamp_index(index, len(branches) - 1)
    if len(branches) == 2:
        index = _bind(lax.ne_p, [index, np.int32(0)], {})
    result = []
    for per_branch in zip(*outs):
        shape = per_branch[0].shape
        out = np.empty(shape, object)
        for idx in np.ndindex(shape):
            out[idx] = _bind(lax.select_n_p, [index] + [b[idx] for b in per_branch], {})
        result.append(out)
    return result


def _uniform_switch(index, operands: list, branches) -> list:
    """A branch index the same in every lane (from the step counter): ``lax.switch`` runs the
    one branch, its operands and results passed as flat lists of elements."""
    shapes = [x.shape for x in operands]
    elems = [e for x in operands for e in rows(x)]
    lanes = next((lanes_of(e) for e in elems if lanes_of(e)), None)
    out_avals = [v.aval for v in _closed(branches[0])[0].outvars]

    def run(branch):
        inner, consts = _closed(branch)

        def fn(*flat):
            it = iter(flat)
            args = [from_rows([next(it) for _ in range(math.prod(sh))], sh) for sh in shapes]
            outs = eval_jaxpr(inner, consts, args)
            shape = (lanes,) if lanes else ()
            return [jnp.broadcast_to(jnp.asarray(e, a.dtype), shape)
                    for o, a in zip(outs, out_avals) for e in rows(o)]

        return fn

    index = _clamp_index(index, len(branches) - 1)
    flat = lax.switch(index, [run(b) for b in branches], *[jnp.asarray(e) for e in elems])
    it = iter(flat)
    return [from_rows([next(it) for _ in range(math.prod(a.shape))], tuple(a.shape))
            for a in out_avals]


def _scan_counts(params) -> tuple[int, int]:
    """(constants, carries) of a scan equation: jax <= 0.10 names the counts, later ones
    give flat trees of (consts, carry, xs)."""
    if "num_consts" in params:
        return params["num_consts"], params["num_carry"]
    consts, carry, _ = params["ft_in"].unpack()
    return len(list(consts)), len(list(carry))


def _scan(ins, *, jaxpr, length, reverse, **params):
    num_consts, num_carry = _scan_counts(params)
    if length > MAX_UNROLLED_SCAN:
        raise Unsupported(f"scan of length {length} inside the step (at most "
                          f"{MAX_UNROLLED_SCAN} are unrolled)")
    inner, consts0 = _closed(jaxpr)
    consts, carry, xs = ins[:num_consts], ins[num_consts:num_consts + num_carry], \
        ins[num_consts + num_carry:]
    ys = []
    order = range(length - 1, -1, -1) if reverse else range(length)
    for i in order:
        out = eval_jaxpr(inner, consts0, consts + carry + [x[i, ...] for x in xs])
        carry, y = out[:num_carry], out[num_carry:]
        ys.append(y)
    if reverse:
        ys = ys[::-1]
    stacked = [np.stack([y[j] for y in ys]) if ys else None for j in range(len(ys[0]) if ys else 0)]
    return list(carry) + stacked


def vmap(fn: Callable) -> Callable:
    """``jax.vmap(fn)`` computed batch-minor: ``fn`` of one instance traced once, evaluated
    element by element on lane vectors (every argument batched on its leading axis). The
    reference the tests hold this evaluator to, and a way to run one instance's code where
    only elementwise operations are to be had."""

    def batched(*args):
        leaves, tree = jax.tree.flatten(args)
        lanes = leaves[0].shape[0]
        one = [jax.ShapeDtypeStruct(x.shape[1:], x.dtype) for x in leaves]
        closed = jax.make_jaxpr(lambda *xs: fn(*jax.tree.unflatten(tree, xs)))(*one)
        ins = []
        for x in leaves:
            arr = np.empty(x.shape[1:], object)
            for idx in np.ndindex(arr.shape):
                arr[idx] = x[(slice(None),) + idx]
            ins.append(arr)
        outs = eval_jaxpr(closed.jaxpr, closed.consts, ins)
        flat = []
        for o, v in zip(outs, closed.jaxpr.outvars):
            elems = [jnp.broadcast_to(jnp.asarray(e, v.aval.dtype), (lanes,)) for e in rows(o)]
            stacked = jnp.stack(elems, -1) if elems else jnp.zeros((lanes, 0), v.aval.dtype)
            flat.append(stacked.reshape((lanes,) + tuple(v.aval.shape)))
        return jax.tree.unflatten(jax.tree.structure(jax.eval_shape(fn, *jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), args))), flat)

    return batched
