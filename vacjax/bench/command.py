"""``vacjax bench``: vacjax against the alternatives, side by side in one process.

Five ways to run the same study, each reported as controlled (or physics) steps per second =
batch × steps / run time, measured after a warm-up call and ``block_until_ready``:

* (a) physics-only MJX: ``mjx.step`` scanned over the horizon, vmapped over the batch, with the
  per-instance true link masses (``mjx.Model`` fields ``body_mass``/``body_inertia`` batched);
* (b) the full vacjax closed loop (:func:`vacjax.sim.rollout.rollout`, all-batched instances from
  :func:`vacjax.setup.randomize.draw_batch`): proposed surface, reachability gain, variable boundary
  layer, AFC with the LPF2 → PSMF filter chain, SPEC §7 metrics accumulated online — as a
  sweep runs it: on a CPU each device's rows in sub-batches of the sweep's fixed width
  (:func:`closed_loop_lanes`), elsewhere one vmap;
* (c) the same law in NumPy over MuJoCo C, one instance at a time, one process per core
  (:func:`vacjax.bench.reference.run_reference_parallel`); its rate does not depend on the batch, so it
  is measured on ``--ref-instances`` instances;
* (d) ``mujoco.batch`` (C thread pool) for plant and believed model + the law vectorised in NumPy
  (:class:`vacjax.bench.reference.BatchPeer`);
* (e) ``mujoco.batch`` physics alone, one ``step(nstep=steps)`` call (the native floor);
* (f) the same closed loop as (b) in one Pallas kernel per block of instances, the horizon on
  chip (:mod:`vacjax.experimental.fused.kernel`; on a GPU only), with its metrics' largest median relative
  difference from (b)'s.

Compile time (first call − steady call for (b); ``lower().compile()`` for (a)) and peak RSS are
reported separately, with the device, date and versions. ``--scale`` prints throughput against
batch size and horizon; ``--compile-cache`` measures first-run vs cached compile through the
persistent compilation cache in fresh processes; ``--roofline`` sets XLA's flops, bytes and
kernel count of one step against the device's measured memory bandwidth (what bounds the step).
The reference (c) and peer (d) run float64 and noise-free; ``tests/test_reference.py`` checks
they compute vacjax's trajectory.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import pathlib
import re
import resource
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np

SCENARIO = "paper-fig8-leading"
# The benchmark's law: Fig. 8b with the seed's filter chain (LPF2 → PSMF) in the AFC loop.
LAW_OVERRIDES = {"controller.filter": "lowpass_psmf"}
# gen3 (7-DoF, 6-D task): the scenario's masses are for the planar arm's 3 links.
MODEL_OVERRIDES = {
    "gen3_planar3": {},
    "gen3": {"sim.model": "gen3", "plant.true_masses": [], "plant.model_masses": []},
}
# Per-instance randomisation (every Instance field batched, noise-free so (c)/(d) can follow).
DIST = {"true_mass_jitter": 0.1, "model_error": 1.5, "force": "perturb", "q0_jitter": 0.05}
PEERS = ("a", "b", "c", "d", "e", "f")
DEFAULT_BATCHES = {"gen3_planar3": (1, 64, 1024, 4096),
                   # the 7-DoF arm's 4096 row alone takes minutes on a 2-core CPU
                   "gen3": (1, 64, 1024)}


# ------------------------------------------------------------------------------------------
# Building the benchmark's study
# ------------------------------------------------------------------------------------------


def bench_config(model: str, steps: int):
    from vacjax.setup import config as config_lib

    if model not in MODEL_OVERRIDES:
        raise config_lib.ConfigError(
            f"--model {model!r}: expected one of {sorted(MODEL_OVERRIDES)}"
        )
    over = {**LAW_OVERRIDES, **MODEL_OVERRIDES[model]}
    cfg = config_lib.load(SCENARIO, (), over)
    duration = steps * cfg["sim.dt"]
    # the metrics' transient must end inside the (possibly very short) timed horizon
    return cfg.replace(**{"sim.duration": duration,
                          "metrics.transient": min(cfg["metrics.transient"], duration / 2)})


def build(model: str, batch: int, steps: int, seed: int = 0):
    """(cfg, setup, params, batched instance) of the benchmark study."""
    from vacjax.setup import assemble
    from vacjax.setup import randomize

    cfg = bench_config(model, steps)
    setup = dataclasses.replace(assemble.setup_from_config(cfg, record_every=0), n_steps=steps)
    params = assemble.params_from_config(cfg)
    keys = randomize.cell_keys(seed, 0, np.arange(batch))
    inst = randomize.draw_batch(cfg, DIST, keys)
    return cfg, setup, params, inst


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ------------------------------------------------------------------------------------------
# (a) and (b)
# ------------------------------------------------------------------------------------------


def physics_fn(model: str, steps: int, devices: int = 0):
    """(a): jitted ``(body_scale (B, nbody), qpos0 (B, nv)) -> qpos (B, nv)`` after ``steps``
    ``mjx.step`` calls with per-instance masses; ``devices`` > 0 shards the batch over that
    many local devices, as (b) does."""
    import jax

    from vacjax.plant import dynamics as plant_lib  # first: it silences mjx's import message
    from mujoco import mjx

    p = plant_lib.load_plant(model)
    mx = p.mjx_model

    def one(scale, qpos0):
        m = mx.tree_replace({"body_mass": mx.body_mass * scale,
                             "body_inertia": mx.body_inertia * scale[:, None]})
        d = mjx.make_data(m).replace(qpos=qpos0)
        d, _ = jax.lax.scan(lambda d, _: (mjx.step(m, d), None), d, None, length=steps)
        return d.qpos

    batched = jax.vmap(one)
    if devices > 0:
        # Rows placed over the devices and partitioned by GSPMD (the rows are independent):
        # jaxlib 0.11's XLA:CPU crashes compiling mjx.step under shard_map on several devices.
        from jax.sharding import NamedSharding, PartitionSpec

        from vacjax.studies import sharding

        mesh = sharding.instance_mesh(jax.local_devices()[:devices])
        rows = NamedSharding(mesh, PartitionSpec(sharding.AXIS))
        return jax.jit(batched, in_shardings=(rows, rows), out_shardings=rows), p
    return jax.jit(batched), p


def prepare_physics(model: str, inst, steps: int):
    """Compiled (a) and its compile time: ``(run, compile_s)``, ``run()`` blocks until done."""
    import jax

    fn, p = physics_fn(model, steps, closed_loop_devices(inst))
    scale = jax.vmap(p.body_scale)(inst.true_scale.astype(p.dtype))
    q0 = inst.q0.astype(p.dtype)
    t0 = time.perf_counter()
    compiled = fn.lower(scale, q0).compile()
    compile_s = time.perf_counter() - t0
    run = lambda: jax.block_until_ready(compiled(scale, q0))  # noqa: E731
    run()  # warm-up
    return run, compile_s


def closed_loop_devices(inst) -> int:
    """Local devices (a) and (b) shard their batch over, as a sweep does: all of them where the
    batch divides evenly and there are several (``vacjax --cpu-devices 0`` gives XLA:CPU one
    per core), else 0 (one device, unsharded)."""
    import jax

    from vacjax.studies import sharding

    return sharding.even_devices(jax.tree.leaves(inst)[0].shape[0])


def closed_loop_lanes(setup, inst) -> int:
    """Lanes of (b)'s sub-batches: the fixed width a sweep of cells of this many instances runs
    on this backend (``sweep.plan.program_width``: on a CPU, a ``lax.map`` over sub-batches
    that stay in cache), or 0 where it runs each device's rows as one vmap."""
    import jax

    from vacjax.sim import rollout
    from vacjax.studies.sweep.plan import program_width

    rows = jax.tree.leaves(inst)[0].shape[0] // max(closed_loop_devices(inst), 1)
    width = program_width(jax.default_backend(), rollout.plant_for(setup).nv, rows)
    return width if width and width < rows and rows % width == 0 else 0


def _first_and_warm(fn, *args):
    """``(run, compile_s, first output)`` of a jitted ``fn(*args)``: the first call (compile +
    one run) is timed and the compile time is that minus one warm run."""
    import jax

    run = lambda: jax.block_until_ready(fn(*args))  # noqa: E731
    t0 = time.perf_counter()
    out = run()
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    run()
    return run, max(first - (time.perf_counter() - t0), 0.0), out


def prepare_closed_loop(setup, params, inst):
    """Compiled (b): ``(run, compile_s, metrics)``."""
    from vacjax.sim import rollout

    axes = rollout.all_batched(inst)
    fn = rollout.batched_run(setup, None, axes, devices=closed_loop_devices(inst),
                             lanes=closed_loop_lanes(setup, inst))
    run, compile_s, out = _first_and_warm(fn, params, inst)
    return run, compile_s, out[0]


def prepare_fused(setup, params, inst):
    """Compiled (f): ``(run, compile_s, metrics)``."""
    from vacjax.experimental.fused import kernel as fused

    return _first_and_warm(fused.fused_run(setup), params, inst)


def metrics_difference(a: dict, b: dict) -> float:
    """The largest over metrics of the median relative difference between two runs' values
    (finite in both), and 1.0 where one run is finite and the other not."""
    worst = 0.0
    for k in a:
        x, y = np.asarray(a[k], np.float64), np.asarray(b[k], np.float64)
        fin = np.isfinite(x) & np.isfinite(y)
        if np.any(np.isfinite(x) != np.isfinite(y)):
            return 1.0
        if fin.any():
            worst = max(worst, float(np.median(np.abs(x - y)[fin] / (np.abs(x[fin]) + 1e-9))))
    return worst


def time_interleaved(runs: dict, repeat: int) -> dict[str, float]:
    """Best wall time of each ``runs[k]()`` over ``repeat`` rounds, the implementations taking
    turns within each round, so that drift in the machine's speed (a shared host) falls on all
    of them alike rather than on whichever ran last."""
    best = {k: float("inf") for k in runs}
    for _ in range(max(1, repeat)):
        for k, fn in runs.items():
            t0 = time.perf_counter()
            fn()
            best[k] = min(best[k], time.perf_counter() - t0)
    return best


# ------------------------------------------------------------------------------------------
# One benchmark row
# ------------------------------------------------------------------------------------------


def _progress(enabled: bool, text: str) -> None:
    if enabled:
        print(f"  [{time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)


def bench_one(model: str, batch: int, steps: int, skip: set[str], *, repeat: int = 3,
              ref_instances: int = 0, pool=None, nthread: int = 0, notes: list[str],
              progress: bool = False):
    """Measure every selected implementation at one batch size; returns the JSON row.
    ``progress``: say on stderr what is being measured (compiles of the 7-DoF arm take long)."""
    from vacjax import provenance
    from vacjax.bench import reference as ref

    say = lambda text: _progress(progress, f"batch {batch}: {text}")  # noqa: E731
    cfg, setup, params, inst = build(model, batch, steps)
    row: dict[str, Any] = {"batch": batch, "steps": steps, "model": model,
                           "device": provenance.device()}
    for key in ("physics_steps_per_s", "closed_loop_steps_per_s", "reference_steps_per_s",
                "batch_peer_steps_per_s", "batch_physics_steps_per_s"):
        row[key] = None
    runs = {}
    from vacjax import compile_progress

    what = compile_progress.describe_batch(batch, setup)
    if "a" not in skip:
        compile_progress.log(f"compiling (a) MJX physics for {what} …")
        runs["a"], row["physics_compile_s"] = prepare_physics(model, inst, steps)
        compile_progress.log(f"compiled MJX physics for {what} in {row['physics_compile_s']:.1f} s")
    if "b" not in skip:
        row["closed_loop_devices"] = max(closed_loop_devices(inst), 1)
        row["closed_loop_lanes"] = closed_loop_lanes(setup, inst) or None
        on = f" on {row['closed_loop_devices']} devices" if row["closed_loop_devices"] > 1 else ""
        if row["closed_loop_lanes"]:
            on += f" in sub-batches of {row['closed_loop_lanes']}"
        compile_progress.log(f"compiling (b) vacjax closed loop for {what}{on} …")
        runs["b"], row["compile_s"], metrics = prepare_closed_loop(setup, params, inst)
        compile_progress.log(f"compiled closed loop for {what} in {row['compile_s']:.1f} s")
        row["diverged_frac"] = float(np.mean(np.asarray(metrics["diverged"])))
    if "f" not in skip:
        from vacjax.experimental.fused import kernel as fused

        if fused.available():
            compile_progress.log(f"compiling (f) the fused kernel for {what} …")
            try:
                runs["f"], row["fused_compile_s"], fmetrics = prepare_fused(setup, params, inst)
            except Exception as e:  # a step the kernel cannot take: the other columns stand
                row["fused_error"] = f"{type(e).__name__}: {e}"[:500]
                notes.append(f"(f) at batch {batch}: {row['fused_error']}")
            else:
                compile_progress.log(
                    f"compiled the fused kernel in {row['fused_compile_s']:.1f} s")
                if "b" not in skip:
                    row["fused_metrics_rel_diff"] = metrics_difference(metrics, fmetrics)
    if runs:
        say(f"timing {', '.join(f'({k})' for k in runs)}, {repeat} rounds")
    best = time_interleaved(runs, repeat)
    if "a" in best:
        row["physics_steps_per_s"] = batch * steps / best["a"]
    if "b" in best:
        row["closed_loop_steps_per_s"] = batch * steps / best["b"]
    row["fused_steps_per_s"] = batch * steps / best["f"] if "f" in best else None
    law = ref.law_from_vacjax(setup, jax_tree_numpy(params))
    insts = ref.instances_to_numpy(inst)
    with np.errstate(all="ignore"):
        if "c" not in skip:
            say("timing (c) NumPy + MuJoCo C, one instance at a time")
            count = min(batch, ref_instances or 4 * (os.cpu_count() or 1))
            c = ref.run_reference_parallel(law, ref.take(insts, np.arange(count)), steps,
                                           pool=pool)
            row["reference_steps_per_s"] = c["steps_per_s"]
            row["reference_instances"] = count
            row["reference_processes"] = c["processes"]
        if "d" not in skip:
            say("timing (d) mujoco.batch + NumPy")
            d = ref.run_batch_peer(law, insts, steps, nthread)
            row["batch_peer_steps_per_s"] = d["steps_per_s"]
            row["batch_nthread"] = d["nthread"]
        if "e" not in skip:
            e = ref.run_batch_physics(model, insts, steps, nthread)
            row["batch_physics_steps_per_s"] = e["steps_per_s"]
            row["batch_nthread"] = e["nthread"]
    b = row["closed_loop_steps_per_s"]
    for name, key in (("ratio_physics", "physics_steps_per_s"),
                      ("ratio_reference", "reference_steps_per_s"),
                      ("ratio_batch_peer", "batch_peer_steps_per_s"),
                      ("ratio_batch_physics", "batch_physics_steps_per_s")):
        row[name] = b / row[key] if b and row[key] else None
    f = row["fused_steps_per_s"]
    row["ratio_fused"] = f / b if f and b else None
    row.setdefault("compile_s", None)
    row["peak_rss_mb"] = _rss_mb()
    return row


def human_overhead(model: str, batch: int, steps: int, repeat: int = 3) -> dict[str, Any]:
    """Cost per step of the arm-impedance human (and of the surface) against the force-curve
    profile, the benchmark's law otherwise unchanged, measured interleaved in one process:
    ``{"curve"|"human"|"human+wall": controlled steps/s, "ratio_human", "ratio_wall"}`` with
    ratio = curve rate / rate (time per step relative to the force curve)."""
    from vacjax.setup import assemble, randomize

    base = bench_config(model, steps)
    dist = {k: v for k, v in DIST.items() if not k.startswith("force")}
    human = {"force.profile": "human", "human.target": -0.1, "human.start": 0.0,
             "human.duration": steps * base["sim.dt"]}
    variants = {"curve": {}, "human": human,
                "human+wall": {**human, "env.wall": True, "env.offset": 0.05,
                               "env.normal": [1.0] + [0.0] * (sum(base.spec.translational) - 1)}}
    runs = {}
    keys = randomize.cell_keys(0, 0, np.arange(batch))
    for name, over in variants.items():
        cfg = base.replace(**over)
        setup = dataclasses.replace(assemble.setup_from_config(cfg, record_every=0),
                                    n_steps=steps)
        inst = randomize.draw_batch(cfg, dist, keys)
        runs[name], _, _ = prepare_closed_loop(setup, assemble.params_from_config(cfg), inst)
    best = time_interleaved(runs, repeat)
    out: dict[str, Any] = {k: batch * steps / v for k, v in best.items()}
    out["ratio_human"] = best["human"] / best["curve"]
    out["ratio_wall"] = best["human+wall"] / best["curve"]
    return out


def jax_tree_numpy(tree):
    import jax

    return jax.tree.map(np.asarray, tree)


def _fmt(v, digits=3):
    if v is None:
        return "—"
    if isinstance(v, float):
        if abs(v) >= 1e9:
            return f"{v / 1e9:.{digits}g}G"
        if abs(v) >= 1e6:
            return f"{v / 1e6:.{digits}g}M"
        if abs(v) >= 1e3:
            return f"{v / 1e3:.{digits}g}k"
        return f"{v:.{digits}g}"
    return str(v)


TABLE_COLUMNS = (
    ("batch", "batch"),
    ("physics_steps_per_s", "(a) mjx phys"),
    ("closed_loop_steps_per_s", "(b) vacjax"),
    ("closed_loop_lanes", "(b) lanes"),
    ("reference_steps_per_s", "(c) ref 1-by-1"),
    ("batch_peer_steps_per_s", "(d) batch+np"),
    ("batch_physics_steps_per_s", "(e) batch phys"),
    ("ratio_physics", "b/a"),
    ("ratio_reference", "b/c"),
    ("ratio_batch_peer", "b/d"),
    ("compile_s", "compile s"),
    ("fused_steps_per_s", "(f) fused"),
    ("ratio_fused", "f/b"),
    ("peak_rss_mb", "RSS MB"),
)


def format_table(rows, columns=TABLE_COLUMNS) -> str:
    head = [h for _, h in columns]
    body = [[_fmt(r.get(k)) for k, _ in columns] for r in rows]
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h)
              for i, h in enumerate(head)]
    line = lambda cells: "  ".join(c.rjust(w) for c, w in zip(cells, widths))
    return "\n".join([line(head), line(["-" * w for w in widths])] + [line(b) for b in body])


# ------------------------------------------------------------------------------------------
# Scale curves
# ------------------------------------------------------------------------------------------


def scale_curves(model: str, batches, horizons, scale_batch: int, scale_steps: int,
                 skip: set[str], repeat: int, nthread: int):
    """Throughput of (a), (b) and (e) against batch (at ``scale_steps``) and against the horizon
    (at ``scale_batch``). ``ns_per_step`` = 1e9 / steps_per_s: flat where cost grows linearly."""
    curves = {"batch": [], "horizon": []}
    sk = set(skip) | {"c", "d"}
    for B in batches:
        row = bench_one(model, B, scale_steps, sk, repeat=repeat, nthread=nthread, notes=[])
        row["ns_per_step"] = 1e9 / row["closed_loop_steps_per_s"] if row[
            "closed_loop_steps_per_s"] else None
        curves["batch"].append(row)
        print(format_table([row], SCALE_COLUMNS).splitlines()[-1] if len(curves["batch"]) > 1
              else format_table([row], SCALE_COLUMNS), flush=True)
    for i, n in enumerate(horizons):
        row = bench_one(model, scale_batch, n, sk, repeat=repeat, nthread=nthread, notes=[])
        row["ns_per_step"] = 1e9 / row["closed_loop_steps_per_s"] if row[
            "closed_loop_steps_per_s"] else None
        curves["horizon"].append(row)
        print(format_table([row], HORIZON_COLUMNS) if i == 0
              else format_table([row], HORIZON_COLUMNS).splitlines()[-1], flush=True)
    return curves


SCALE_COLUMNS = (
    ("batch", "batch"), ("steps", "steps"),
    ("physics_steps_per_s", "(a) mjx phys"), ("closed_loop_steps_per_s", "(b) vacjax"),
    ("batch_physics_steps_per_s", "(e) batch phys"), ("ratio_physics", "b/a"),
    ("ns_per_step", "ns/step (b)"), ("compile_s", "compile s"), ("peak_rss_mb", "RSS MB"),
)
HORIZON_COLUMNS = (("steps", "steps"),) + tuple(c for c in SCALE_COLUMNS if c[0] != "steps")


# ------------------------------------------------------------------------------------------
# What bounds the step: XLA's cost of one step against the device's memory bandwidth
# ------------------------------------------------------------------------------------------

SECTOR_BYTES = 32  # smallest memory transaction of a GPU (a CPU moves 64-byte lines)


# HLO instructions that launch no kernel of their own (views, constants and the program's plumbing)
_NO_KERNEL = frozenset({"parameter", "constant", "tuple", "get-tuple-element", "bitcast",
                        "after-all", "partition-id", "replica-id", "opt-barrier"})


def kernel_count(hlo_text: str) -> int:
    """Kernels one run of a compiled program launches, from its optimised HLO text: the entry
    computation's instructions that do work (a fusion is one kernel), with what a ``call``
    holds, a ``while`` loop's body and condition once and each ``conditional`` branch as if
    taken. On a GPU each is a launch of its own, so the count times a launch's few
    microseconds is what launching alone costs one step of the batch."""
    bodies: dict[str, list[str]] = {}
    name = None
    for line in hlo_text.splitlines():
        if line.startswith(" "):
            if name is not None and " = " in line:
                bodies[name].append(line)
        elif line.startswith("}"):
            name = None
        elif head := re.match(r"(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$", line):
            name = "ENTRY" if line.startswith("ENTRY") else head.group(1)
            bodies[name] = []

    def count(comp: str, seen: frozenset) -> int:
        n = 0
        for line in bodies.get(comp, []):
            rhs = line.split(" = ", 1)[1]
            op = re.search(r"(?:^|[\s}])([a-z][a-z0-9\-]*)\(", rhs)
            op = op.group(1) if op else ""
            if op in ("while", "conditional", "call"):
                called = re.findall(r"(?:body|condition|to_apply|true_computation|"
                                    r"false_computation)=%?([\w.\-]+)", rhs)
                called += re.findall(r"%([\w.\-]+)", rhs.split("branch_computations=", 1)[1]
                                     .split("}", 1)[0]) if "branch_computations=" in rhs else []
                n += sum(count(c, seen | {comp}) for c in called if c not in seen)
            elif op and op not in _NO_KERNEL:
                n += 1
        return n

    return count("ENTRY", frozenset())


def step_cost(model: str, batch: int = 64) -> dict[str, float]:
    """XLA's cost analysis of one closed-loop step of the benchmark's law, per instance: the
    scan's body (:func:`vacjax.sim.rollout.advance`) compiled as a program of its own, its
    carry read from and written to device memory as in the loop. ``flops``,
    ``transcendentals``, ``bytes_accessed`` (what the compiled program's kernels read and write,
    the intermediates between them included) and ``state_bytes``: the traffic no implementation
    avoids — the carry without its histogram read and written once, and one histogram bin's
    sector each way (the per-instance draws and a row's parameters that a step reads come on
    top). ``kernels``: what one step of the whole batch launches (:func:`kernel_count`). A
    branch of the step (the AFC margin's sample every tenth step) counts as taken; a backend
    without a cost analysis gives zeros."""
    import jax

    from vacjax import compile_progress
    from vacjax.sim import metrics as met
    from vacjax.sim import rollout
    from vacjax.studies.sweep import memory

    cfg, setup, params, inst = build(model, batch, 2)
    plant = rollout.plant_for(setup)
    axes = rollout.all_batched(inst)
    state, acc = jax.jit(jax.vmap(lambda i: rollout.init_carry(setup, plant, params, i),
                                  in_axes=(axes,)))(inst)
    k = state.k[0]  # the step counter is shared by the batch, as in the loop

    def one(k, p, i, carry):
        s, a = carry
        (s, a), _ = rollout.advance(setup, plant, p, i, (s._replace(k=k), a))
        return s._replace(k=None), a

    # the carry donated, so that the histogram is updated in place as in the loop
    fn = jax.jit(jax.vmap(one, in_axes=(None, None, axes, 0)), donate_argnums=3)
    compiled = compile_progress.compile_program(
        fn, k, params, inst, (state._replace(k=None), acc), key=("step-cost", setup),
        what=f"one closed-loop step ({model}, batch {batch})")
    cost = compiled.cost_analysis() or {}  # None or [] where the backend has none
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    kernels = kernel_count(compiled.as_text())
    carry = memory.carry_bytes(setup, cfg)
    hist = met.HIST_BINS * np.dtype(plant.dtype).itemsize
    draws = sum(x.nbytes for x in jax.tree.leaves(inst)) / batch
    return {"model": model, "batch": batch,
            # what each step touches across the batch (the histogram one bin per instance)
            "working_set_bytes": float(batch * (carry - hist + draws)),
            "flops": float(cost.get("flops", 0.0)) / batch,
            "transcendentals": float(cost.get("transcendentals", 0.0)) / batch,
            "bytes_accessed": float(cost.get("bytes accessed", 0.0)) / batch,
            "kernels": float(kernels),
            "carry_bytes": float(carry), "histogram_bytes": float(hist),
            "state_bytes": 2.0 * (carry - hist) + 2.0 * SECTOR_BYTES}


def memory_bandwidth(nbytes: int | None = None, repeat: int = 5) -> float:
    """Bytes/s the default device moves through ``y = x + 1`` over a float32 array (read once,
    written once; 1 GiB on an accelerator, 256 MiB on the CPU), best of ``repeat`` — the
    ceiling a memory-bound step is measured against."""
    import jax
    import jax.numpy as jnp

    if nbytes is None:
        nbytes = (1 << 28) if jax.default_backend() == "cpu" else (1 << 30)
    x = jnp.arange(nbytes // 4, dtype=jnp.float32)  # not zeros: nothing for the device to skip
    f = jax.jit(lambda a: a + 1.0)
    jax.block_until_ready(f(x))
    best = float("inf")
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        jax.block_until_ready(f(x))
        best = min(best, time.perf_counter() - t0)
    return 2.0 * x.size * 4 / best


def roofline(model: str, batch: int, steps: int, repeat: int = 3,
             progress: bool = False) -> dict[str, Any]:
    """:func:`step_cost` at ``batch``, the device's :func:`memory_bandwidth` and the measured
    closed loop (b) at ``batch``, with the ceilings they imply: bandwidth / bytes per
    instance-step for XLA's traffic and for the state's own."""
    cost = step_cost(model, batch)
    bw = memory_bandwidth()
    row = bench_one(model, batch, steps, {"a", "c", "d", "e"}, repeat=repeat, notes=[],
                    progress=progress)
    rate = row["closed_loop_steps_per_s"]
    return {**cost, "steps": steps, "bandwidth_bytes_per_s": bw,
            "closed_loop_steps_per_s": rate, "compile_s": row["compile_s"],
            "ceiling_xla_traffic_steps_per_s": (bw / cost["bytes_accessed"]
                                                if cost["bytes_accessed"] > 0 else None),
            "ceiling_state_traffic_steps_per_s": bw / cost["state_bytes"],
            # one step of the whole batch, and what it leaves each kernel launch
            "step_s": batch / rate, "step_s_per_kernel": batch / rate / max(cost["kernels"], 1),
            "achieved_flops_per_s": rate * cost["flops"],
            "achieved_xla_bytes_per_s": rate * cost["bytes_accessed"]}


def format_roofline(r: dict[str, Any]) -> str:
    si = lambda v: re.sub(r"([kMG])$", r" \1", _fmt(None if v is None else float(v)))  # noqa: E731
    cost = (f"one closed-loop step of {r['model']} (XLA's cost analysis, per instance): "
            f"{r['flops']:.0f} flop, {r['transcendentals']:.0f} transcendentals, "
            f"{r['bytes_accessed']:.0f} B accessed by its {r['kernels']:.0f} kernels; state floor "
            f"{r['state_bytes']:.0f} B (carry {r['carry_bytes'] - r['histogram_bytes']:.0f} B "
            "read and written + one histogram bin)")
    memory = (f"memory bandwidth (y = x + 1): {r['bandwidth_bytes_per_s'] / 1e9:.1f} GB/s; the "
              "batch's working set (carry without histogram + draws): "
              f"{r['working_set_bytes'] / 2**20:.1f} MiB")
    share = 100 * r["achieved_xla_bytes_per_s"] / r["bandwidth_bytes_per_s"]
    measured = (f"(b) at batch {r['batch']}, {r['steps']} steps: "
                f"{si(r['closed_loop_steps_per_s'])} steps/s = "
                f"{r['achieved_flops_per_s'] / 1e9:.1f} GFLOP/s, "
                f"{r['achieved_xla_bytes_per_s'] / 1e9:.1f} GB/s of the kernels' traffic "
                f"({share:.0f} % of the bandwidth); one step of the batch "
                f"{r['step_s'] * 1e6:.0f} µs, {r['step_s_per_kernel'] * 1e6:.2f} µs per kernel")
    ceilings = (f"ceilings at this bandwidth: {si(r['ceiling_xla_traffic_steps_per_s'])} steps/s "
                f"with the kernels' traffic, {si(r['ceiling_state_traffic_steps_per_s'])} with "
                "the state's alone")
    return "\n".join([cost, memory, measured, ceilings])


# ------------------------------------------------------------------------------------------
# Persistent compilation cache: first run vs cached
# ------------------------------------------------------------------------------------------


def compile_cache_times(model: str, batch: int, steps: int) -> dict[str, Any]:
    """Run ``vacjax bench`` for (b) alone twice in fresh processes sharing a new, empty cache
    directory: the first compiles, the second loads from the persistent cache."""
    out: dict[str, Any] = {"model": model, "batch": batch, "steps": steps}
    with tempfile.TemporaryDirectory(prefix="vacjax-cache-") as cache:
        for label in ("first_run", "cached"):
            js = pathlib.Path(cache) / f"{label}.json"
            cmd = [sys.executable, "-m", "vacjax.cli", "--cache-dir", str(pathlib.Path(cache) / "jax"),
                   "bench", "--model", model, "--batch", str(batch), "--steps", str(steps),
                   "--skip", "a,c,d,e", "--repeat", "1", "--json", str(js), "--quiet"]
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
            wall = time.perf_counter() - t0
            row = json.loads(js.read_text())["results"][0]
            out[f"{label}_compile_s"] = row["compile_s"]
            out[f"{label}_process_s"] = wall
        entries = list((pathlib.Path(cache) / "jax").glob("*"))
        out["cache_entries"] = len(entries)
    return out


# ------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------


def _int_list(text: str, flag: str) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        vals = []
    if not vals or any(v < 1 for v in vals):
        raise argparse.ArgumentTypeError(
            f"{flag} {text!r}: expected comma-separated positive integers, e.g. 1,64,1024")
    return vals


def _skip(text: str) -> set[str]:
    vals = {v.strip() for v in text.split(",") if v.strip()}
    bad = vals - set(PEERS)
    if bad:
        raise argparse.ArgumentTypeError(
            f"--skip {text!r}: unknown {sorted(bad)}; expected a comma-separated subset of "
            f"{','.join(PEERS)}")
    return vals


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmark vacjax against MJX physics, NumPy+MuJoCo C "
                                     "references and mujoco.batch")
    p.add_argument("--model", default="gen3_planar3", choices=sorted(MODEL_OVERRIDES))
    p.add_argument("--batch", default=None, type=lambda s: _int_list(s, "--batch"),
                   help="batch sizes, e.g. 1,64,1024,4096 (default: "
                        + "; ".join(f"{m}: {','.join(map(str, b))}"
                                    for m, b in DEFAULT_BATCHES.items()) + ")")
    p.add_argument("--steps", type=int, default=1000, help="horizon in 1-ms steps")
    p.add_argument("--json", default=None, metavar="FILE", help="write the results as JSON")
    p.add_argument("--skip", default="", type=_skip,
                   help="implementations to skip: a (mjx physics), b (vacjax), c (reference), "
                        "d (mujoco.batch + NumPy), e (mujoco.batch physics), f (fused kernel, GPU "
                        "only)")
    p.add_argument("--repeat", type=int, default=3, help="timing rounds, (a) and (b) taking turns in each; best of each reported")
    p.add_argument("--ref-instances", type=int, default=0,
                   help="instances (c) runs (default 4 per core; its rate is batch-independent)")
    p.add_argument("--nthread", type=int, default=0, help="mujoco.batch threads (0: all cores)")
    p.add_argument("--scale", action="store_true",
                   help="print throughput against batch size and horizon instead")
    p.add_argument("--max-batch", type=int, default=16384, help="largest batch of --scale")
    p.add_argument("--scale-steps", type=int, default=200, help="horizon of the batch curve")
    p.add_argument("--scale-batch", type=int, default=1024, help="batch of the horizon curve")
    p.add_argument("--horizons", default="100,300,1000,3000",
                   type=lambda s: _int_list(s, "--horizons"), help="horizons of the curve")
    p.add_argument("--compile-cache", action="store_true",
                   help="also measure first-run vs cached compile time (fresh processes)")
    p.add_argument("--human", action="store_true",
                   help="time the arm-impedance human and the surface against the force curve "
                        "(per-step cost ratio) instead")
    p.add_argument("--roofline", action="store_true",
                   help="what bounds the step: XLA's flops and bytes per instance-step and "
                        "kernels per step against the device's memory bandwidth and (b) at the "
                        "largest --batch instead")
    p.add_argument("--quiet", action="store_true", help="no table on stdout")
    p.set_defaults(func=main)


def main(args) -> int:
    from vacjax import provenance
    from vacjax.bench import reference as ref

    provenance.quiet_mujoco_warnings()
    if args.steps < 2:
        print(f"vacjax bench: --steps {args.steps}: expected an integer >= 2", file=sys.stderr)
        return 2
    if args.json:
        target = pathlib.Path(args.json)
        if target.parent and not target.parent.exists():
            print(f"vacjax bench: --json {args.json!r}: directory {str(target.parent)!r} does "
                  "not exist", file=sys.stderr)
            return 2
        from vacjax import outputs

        outputs.check_file(target, (".json",), "--json")
    for flag, value, low in (("--repeat", args.repeat, 1), ("--ref-instances", args.ref_instances, 0),
                             ("--nthread", args.nthread, 0), ("--max-batch", args.max_batch, 1),
                             ("--scale-steps", args.scale_steps, 2),
                             ("--scale-batch", args.scale_batch, 1)):
        if value < low:
            from vacjax.setup.config import ConfigError

            raise ConfigError(f"{flag} {value}: expected an integer >= {low}")
    skip = set(args.skip)
    notes: list[str] = []
    if not ref.batch_available():
        gone = {"d", "e"} - skip
        if gone:
            notes.append("mujoco.batch is not available in this mujoco build: (d) and (e) skipped")
        skip |= {"d", "e"}
    bench_config(args.model, args.steps)  # validate before any work
    if args.batch is None:
        args.batch = list(DEFAULT_BATCHES[args.model])
    doc: dict[str, Any] = {
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "model": args.model, "scenario": SCENARIO, "overrides": LAW_OVERRIDES,
        "random": DIST, "steps": args.steps, "cpu_count": os.cpu_count(),
        **provenance.provenance(), "notes": notes,
    }
    header = (f"vacjax bench: {args.model}, {SCENARIO} + filter lowpass_psmf, {args.steps} steps, "
              f"device {doc['device']}, {doc['date']}")
    if not args.quiet:
        print(header, flush=True)
        for n in notes:
            print(f"  note: {n}")

    def write():
        if args.json:
            from vacjax import outputs

            outputs.atomic_write_bytes(args.json, (json.dumps(doc, indent=2) + "\n").encode())

    if args.human:
        doc["human"] = []
        for b in args.batch:
            row = {"batch": b, **human_overhead(args.model, b, args.steps, args.repeat)}
            doc["human"].append(row)
            if not args.quiet:
                print(f"  batch {b:6d}: force curve {row['curve']:.3g}, human {row['human']:.3g}, "
                      f"human+wall {row['human+wall']:.3g} steps/s; time per step x"
                      f"{row['ratio_human']:.3f} (human), x{row['ratio_wall']:.3f} (human+wall)",
                      flush=True)
        write()
        return 0

    if args.roofline:
        doc["roofline"] = roofline(args.model, max(args.batch), args.steps, args.repeat,
                                   progress=not args.quiet)
        write()
        if not args.quiet:
            print(format_roofline(doc["roofline"]), flush=True)
        return 0

    if args.scale:
        batches, B = [], 1
        while B <= args.max_batch:
            batches.append(B)
            B *= 4
        if batches[-1] != args.max_batch:
            batches.append(args.max_batch)
        doc["scale"] = scale_curves(args.model, batches, args.horizons, args.scale_batch,
                                    args.scale_steps, skip, args.repeat, args.nthread)
        write()
        return 0

    pool = None
    processes = min(os.cpu_count() or 1, args.ref_instances or os.cpu_count() or 1)
    if "c" not in skip and processes > 1:
        pool = ref.make_pool(processes)  # started once, outside every timing
    rows = []
    doc["results"] = rows
    try:
        for B in args.batch:
            row = bench_one(args.model, B, args.steps, skip, repeat=args.repeat,
                            ref_instances=args.ref_instances, pool=pool, nthread=args.nthread,
                            notes=notes, progress=not args.quiet)
            rows.append(row)
            write()  # keep what is measured if a later batch fails
            if not args.quiet:
                print(format_table([row]) if len(rows) == 1
                      else format_table([row]).splitlines()[-1], flush=True)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    if args.compile_cache:
        cc = compile_cache_times(args.model, args.batch[0], args.steps)
        doc["compile_cache"] = cc
        write()
        if not args.quiet:
            print(f"persistent compilation cache ({args.model}, batch {cc['batch']}): first run "
                  f"{cc['first_run_compile_s']:.1f} s, cached {cc['cached_compile_s']:.1f} s "
                  f"(process {cc['first_run_process_s']:.1f} s vs {cc['cached_process_s']:.1f} s)")
    return 0
