"""Running a sweep into its store: under the store's lock, resumed from the verified chunks,
the next call launched while the current one's chunks are written with their markers, this
process's share under jax.distributed."""

from __future__ import annotations

import os
import pathlib
import sys
import time
from typing import Sequence

import numpy as np

from vacjax import compile_progress

from .evaluate import collect_units, dispatch_units
from .fingerprints import fingerprint, fingerprint_id
from .markers import DONE_DIR, _marker, _write_marker, chunk_digest, done_chunks
from .metadata import _open_attrs, _open_group
from .plan import Plan, make_plan
from .spec import Spec, SweepError
from .store import _check_disk, check_store, create_store, repair_layout
from .verify import verify_store


FAIL_ENV = "VACJAX_SWEEP_FAIL_AFTER_CHUNKS"


def _write_chunk(group, plan: Plan, cell: int, block: int, values: dict) -> dict[str, str]:
    """Write one chunk of every metric; returns their checksums (of the bytes written)."""
    where = plan.layout.region(cell, block)
    digests = {}
    for m, v in values.items():
        v = np.asarray(v, group[m].dtype)  # float32, or int8 for the 0/1 flags
        group[m][where] = v
        digests[m] = chunk_digest(v)
    return digests


def _wait_for_store(store: pathlib.Path, plan: Plan, timeout_s: float = 600.0) -> None:
    """Non-zero processes wait until process 0 has created (or checked) the store."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if (store / ".zmetadata").exists() and (store / DONE_DIR).is_dir():
            attrs = _open_attrs(store)
            if attrs and attrs.get("spec_hash") == plan.spec.spec_hash():
                return
            if attrs and "spec_hash" in attrs:
                check_store(store, plan)  # raises the mismatch message
        time.sleep(0.2)
    raise SweepError(f"--out {str(store)!r}: process 0 did not create the store in {timeout_s} s")


def run_sweep(
    spec: Spec,
    store: str | os.PathLike,
    *,
    chunk: int | None = None,
    memory_mb: float | None = None,
    batch: int | None = None,
    cells: Sequence[int] | None = None,
    fail_after_chunks: int | None = None,
    progress: bool = True,
    process_index: int = 0,
    process_count: int = 1,
    force_resume: bool = False,
    log=None,
) -> dict:
    """Run (or resume) a sweep into ``store``. Returns a dict of timings and counts.

    Process 0 holds the store's exclusive lock for the whole run (a second writer fails at
    once with the holder's PID); the store is created atomically; on resume every marked chunk
    is verified against its checksums and damaged or missing ones are recomputed.

    ``cells``: restrict to these flat cell indices (the rest stay NaN and unmarked).
    ``fail_after_chunks``: raise after that many chunks were written (tests of resume).
    ``process_index/process_count``: this process's share of the chunks (jax.distributed;
    the other processes write their own chunks under process 0's lock).
    ``force_resume``: resume a store made under another fingerprint.
    """
    import contextlib

    from vacjax import outputs

    log = sys.stderr if log is None else log
    store = outputs.check_dir(store)
    if fail_after_chunks is None and os.environ.get(FAIL_ENV):
        fail_after_chunks = int(os.environ[FAIL_ENV])
    if cells is not None:
        for c in cells:
            if not 0 <= c < spec.n_cells:
                raise SweepError(f"--cells {c}: expected a cell index in [0, {spec.n_cells})")
    lock = (outputs.exclusive(store, "sweep store", log=log) if process_index == 0
            else contextlib.nullcontext())
    with lock:
        if process_index == 0:
            outputs.remove_leftovers(store)
        return _run_locked(spec, store, chunk, memory_mb, cells, fail_after_chunks, progress,
                           process_index, process_count, force_resume, log, batch)


def _run_locked(spec, store, chunk, memory_mb, cells, fail_after_chunks, progress,
                process_index, process_count, force_resume, log, batch=None) -> dict:
    from tqdm import tqdm

    existing_chunk = None
    if store.exists():
        attrs = _open_attrs(store)
        if attrs and "chunk" in attrs and not (chunk or spec.chunk):
            existing_chunk = int(attrs["chunk"])  # resume with the store's chunk size
        if attrs and "batch" in attrs and batch is None:
            batch = int(attrs["batch"])  # … and its call batch (part of its bits)
    plan = make_plan(spec, chunk=chunk or existing_chunk, memory_mb=memory_mb, batch=batch)
    _check_disk(store, plan)
    fp = fingerprint(plan)
    fid = fingerprint_id(fp)
    t_verify = 0.0
    if process_index == 0:
        if store.is_dir():  # metadata as created, before it is compared with this spec
            from . import manifest

            for fix in manifest.restore(store):
                print(f"vacjax sweep: repaired {str(store)!r}: {fix}", file=log)
        if not check_store(store, plan, fp, force_resume, log=log):
            create_store(store, plan, fp)
            done = set()
        else:
            t1 = time.perf_counter()
            for fix in repair_layout(store, plan):
                print(f"vacjax sweep: repaired {str(store)!r}: {fix}", file=log)
            ver = verify_store(store, plan.layout)
            for j in ver.damaged:
                _marker(store, *j).unlink(missing_ok=True)
            if ver.damaged:
                print(f"vacjax sweep: {ver.summary()}; recomputing the damaged chunks", file=log)
            done = ver.good
            t_verify = time.perf_counter() - t1
    else:
        _wait_for_store(store, plan)
        done = done_chunks(store)  # process 0 verified them
    group = _open_group(store, "r+")
    wanted = set(cells) if cells is not None else None
    jobs = [j for j in plan.jobs() if wanted is None or j[0] in wanted]
    mine = [j for k, j in enumerate(jobs) if k % process_count == process_index]
    todo = [j for j in mine if j not in done]
    total = sum(len(plan.block(b)) for _, b in mine)
    skipped = total - sum(len(plan.block(b)) for _, b in todo)
    t0 = time.perf_counter()
    n_written = 0
    t_io = 0.0
    bar = tqdm(total=total, initial=skipped, unit="inst", desc=f"sweep {spec.name}",
               disable=not progress, dynamic_ncols=True, smoothing=0.1, file=sys.stderr)
    t_compute = 0.0
    steps = 0
    compile0 = compile_progress.compile_seconds()
    calls = plan.calls(todo)
    try:
        # call k + 1 is drawn and launched before call k's metrics are awaited and written
        t1 = time.perf_counter()
        launched = dispatch_units(plan, calls[0]) if calls else None
        t_compute += time.perf_counter() - t1
        for k, units in enumerate(calls):
            g = int(plan.group_of_cell[units[0][0]])
            t1 = time.perf_counter()
            failed = None
            try:
                following = dispatch_units(plan, calls[k + 1]) if k + 1 < len(calls) else None
            except BaseException as e:  # write this call's results before giving up
                following, failed = None, e
            results = collect_units(plan, launched)
            launched = following
            t_compute += time.perf_counter() - t1
            steps += sum(len(plan.block(b)) for _, b in units) * plan.setups[g].n_steps
            for (cell, block), values in zip(units, results):
                t1 = time.perf_counter()
                digests = _write_chunk(group, plan, cell, block, values)
                _write_marker(store, cell, block, digests, process_index, fid)
                t_io += time.perf_counter() - t1
                n_written += 1
                bar.update(len(plan.block(block)))
                if fail_after_chunks is not None and n_written >= fail_after_chunks:
                    raise RuntimeError(f"injected failure after {n_written} chunks ({FAIL_ENV})")
            if failed is not None:
                raise failed
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    t_compile = compile_progress.compile_seconds() - compile0
    t_run = t_compute - t_compile
    computed = total - skipped
    return {"store": str(store), "chunks_written": n_written, "chunks_skipped": len(mine) - len(todo),
            "instances_computed": computed, "wall_s": wall,
            "instances_per_s": computed / wall if wall > 0 else float("nan"),
            "chunk": plan.chunk, "n_devices": plan.n_devices, "programs": len(plan.setups),
            "batch": plan.call_batch, "calls": len(plan.calls(todo)), "compute_s": t_compute,
            "compile_s": t_compile,
            "instance_steps_per_s": steps / t_run if steps and t_run > 0 else float("nan"),
            "verify_s": t_verify, "write_s": t_io}
