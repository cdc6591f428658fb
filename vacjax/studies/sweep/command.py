"""The ``vacjax sweep`` and ``vacjax verify`` commands: their options, the cells chosen by
``--cells``/``--where``, jax.distributed set-up, and the checks made before any work."""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
from typing import Sequence

from vacjax import xla_flags

from .dry_run import describe
from .metadata import _open_attrs, describe_husk, spec_of_store
from .plan import make_plan
from .run import run_sweep
from .spec import Spec, SweepError, cell_index_tuple, load_spec
from .store import _check_disk
from .verify import verify_store


def _select_cells(spec: Spec, cells: str | None, where: Sequence[str]) -> list[int] | None:
    out = None
    if cells:
        try:
            out = [int(c) for c in cells.split(",") if c.strip()]
        except ValueError:
            raise SweepError(f"--cells {cells!r}: expected comma-separated cell indices") from None
        wrong = [c for c in out if not 0 <= c < spec.n_cells]
        if wrong or not out:
            raise SweepError(f"--cells {cells!r}: expected cell indices in [0, {spec.n_cells})"
                             + (f" ({wrong[0]} is not one)" if wrong else ""))
    if where:
        conds = []
        for w in where:
            if "=" not in w:
                raise SweepError(f"--where {w!r}: expected AXIS=VALUE")
            k, v = (s.strip() for s in w.split("=", 1))
            axes = {a.name: a for a in spec.axes}
            if k not in axes:
                raise SweepError(f"--where {w!r}: {k!r} is not an axis; expected one of {list(axes)}")
            a = axes[k]
            matches = [i for i, x in enumerate(a.values)
                       if str(x) == v or (not a.categorical and _isclose(x, v))]
            if not matches:
                raise SweepError(f"--where {w!r}: {v!r} is not a value of {k}; expected one of "
                                 f"{list(a.values)}")
            conds.append((spec.axes.index(a), matches[0]))
        sel = [c for c in range(spec.n_cells)
               if all(cell_index_tuple(spec, c)[ax] == i for ax, i in conds)]
        out = sel if out is None else [c for c in out if c in sel]
    return out


def _isclose(x, v: str) -> bool:
    try:
        return math.isclose(float(x), float(v), rel_tol=1e-9)
    except ValueError:
        return False


def idle_cores() -> bool:
    """Whether this sweep runs on one XLA:CPU device of several cores with no device count of
    the user's own (``--cpu-devices``, ``XLA_FLAGS``, ``JAX_NUM_CPU_DEVICES``)."""
    import jax

    chosen = xla_flags.devices_status is not None or xla_flags.user_sets_device_count()
    return (not chosen and jax.default_backend() == "cpu" and jax.local_device_count() == 1
            and xla_flags.host_cores() > 1)


def init_distributed(args) -> tuple[int, int]:
    """jax.distributed (multi-controller JAX) from the flags, or auto-detected (SLURM …)."""
    import jax

    if args.coordinator or args.num_processes:
        jax.distributed.initialize(coordinator_address=args.coordinator,
                                   num_processes=args.num_processes, process_id=args.process_id)
    elif args.distributed:
        jax.distributed.initialize()
    else:
        return 0, 1
    # jax.devices()[0] belongs to process 0: arrays made without a device (mjx.make_data …)
    # must land on one of this process's own devices.
    jax.config.update("jax_default_device", jax.local_devices()[0])
    return jax.process_index(), jax.process_count()


def register(sub) -> None:
    p = sub.add_parser("sweep", help="Monte-Carlo sweep over a grid → resumable Zarr store")
    p.add_argument("spec", help="sweep spec TOML (see sweeps/)")
    p.add_argument("--out", required=False, help="Zarr store directory (created or resumed)")
    p.add_argument("--dry-run", action="store_true",
                   help="print the grid, instance count, time and memory estimates; run nothing")
    p.add_argument("--chunk", type=int, default=None,
                   help="instances per stored chunk, the unit of resume (default: sized from "
                        "memory, at most sweep.instances)")
    p.add_argument("--batch", type=int, default=None,
                   help="instances per device and call; a call spans the cells that share a "
                        "compiled program (default: 1024 on a CPU, 65 536 on a GPU, capped by "
                        "the memory budget)")
    p.add_argument("--no-calibrate", action="store_true",
                   help="--dry-run without the short timing run of one call")
    p.add_argument("--memory-budget", type=float, default=None, metavar="MB",
                   help="working memory per chunk used to size chunks (default: a quarter of "
                        "the free memory of the device — MemAvailable on a CPU, the allocator's "
                        "free bytes on a GPU)")
    p.add_argument("--instances", type=int, default=None, help="override sweep.instances")
    p.add_argument("--config", action="append", default=[], metavar="FILE",
                   help="TOML layered over the spec's [config], e.g. a tuned gains.toml "
                        "(part of the spec: changes its hash)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a base config key (part of the spec: changes its hash)")
    p.add_argument("--cells", default=None, help="only these flat cell indices (comma-separated)")
    p.add_argument("--where", action="append", default=[], metavar="AXIS=VALUE",
                   help="only cells with this axis value (repeatable)")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    p.add_argument("--distributed", action="store_true",
                   help="jax.distributed.initialize() with cluster auto-detection (SLURM, …)")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="jax.distributed coordinator address (process 0's host)")
    p.add_argument("--num-processes", type=int, default=None)
    p.add_argument("--process-id", type=int, default=None)
    p.add_argument("--force-resume", action="store_true",
                   help="resume a store written under another fingerprint (versions, device, "
                        "dynamics path …), mixing differently computed chunks knowingly")
    p.add_argument("--fail-after-chunks", type=int, default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=main)

    v = sub.add_parser("verify", help="check every chunk of a sweep store against its checksums")
    v.add_argument("store", help="sweep Zarr store")
    v.add_argument("--repair", action="store_true",
                   help="recompute damaged and missing chunks (the spec is read from the store)")
    v.add_argument("--force-resume", action="store_true",
                   help="repair even where the store was made under another fingerprint")
    v.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    v.set_defaults(func=main_verify)


def main_verify(args) -> int:
    store = pathlib.Path(args.store)
    ver = verify_store(store)
    print(f"{store}: {ver.summary()}")
    if args.repair and (not ver.ok or ver.missing):
        from . import manifest
        from .layout import Layout

        rec = manifest.recorded_attrs(store)
        grid = Layout.from_attrs(rec) if rec else None
        # metadata and coordinates first, from the manifest: the spec is read from them
        for fix in manifest.restore(store, grid and (grid.n_cells, grid.chunks_per_cell)):
            print(f"{store}: {fix}")
        spec = spec_of_store(store)
        info = run_sweep(spec, store, progress=not args.no_progress,
                         force_resume=args.force_resume)
        ver = verify_store(store)
        print(f"{store}: recomputed {info['chunks_written']} chunk(s); {ver.summary()}")
    if not ver.ok:
        print(f"{store}: damaged; `vacjax verify {store} --repair` (or rerunning the sweep) "
              f"recomputes the damaged chunks", file=sys.stderr)
        return 1
    return 0


def check_flags(args) -> None:
    """The numeric flags of ``vacjax sweep``, before the spec is read."""
    for flag, value, low in (("--num-processes", args.num_processes, 1),
                             ("--batch", args.batch, 1)):  # --instances: as sweep.instances
        if value is not None and value < low:
            raise SweepError(f"{flag} {value}: expected an integer >= {low}")
    if args.memory_budget is not None and not args.memory_budget > 0:
        raise SweepError(f"--memory-budget {args.memory_budget}: expected a positive number of "
                         f"MB")
    if args.process_id is not None:
        if args.num_processes is None:
            raise SweepError(f"--process-id {args.process_id}: expected --num-processes with it")
        if not 0 <= args.process_id < args.num_processes:
            raise SweepError(f"--process-id {args.process_id}: expected an index in [0, "
                             f"--num-processes = {args.num_processes})")


def main(args) -> int:
    check_flags(args)
    spec = load_spec(args.spec, overrides=args.set, instances=args.instances,
                     config_files=args.config)
    cells = _select_cells(spec, args.cells, args.where)
    if args.dry_run:
        plan = make_plan(spec, chunk=args.chunk, memory_mb=args.memory_budget, batch=args.batch)
        print(describe(plan, calibrate=not args.no_calibrate))
        if cells is not None:
            print(f"selected cells: {cells}")
        return 0
    if not args.out:
        raise SweepError("--out STORE is required (unless --dry-run)")
    from vacjax import outputs

    store = outputs.check_dir(args.out)
    outputs.check_lock_file(store)
    if args.chunk is not None and args.chunk < 0:
        raise SweepError(f"--chunk {args.chunk}: expected a positive number of instances per "
                         f"chunk (0 or omitted: sized from the memory budget)")
    if not (args.coordinator or args.num_processes or args.distributed):
        # memory, chunk and disk checks before the banner (under jax.distributed no backend
        # may start before initialize: run_sweep makes the same checks there)
        if store.is_dir() and any(store.iterdir()) and describe_husk(store):
            raise SweepError(f"--out {str(store)!r}: {describe_husk(store)}; refusing to "
                             f"overwrite it (choose another --out)")
        existing = _open_attrs(store) if store.is_dir() else None
        resume_chunk = (int(existing["chunk"]) if existing and "chunk" in existing
                        and not spec.chunk else None)
        _check_disk(store, make_plan(spec, chunk=args.chunk or resume_chunk,
                                     memory_mb=args.memory_budget, batch=args.batch))
    pid, nproc = init_distributed(args)
    from vacjax import provenance

    print(f"vacjax sweep {spec.name}: {spec.n_cells} cells × {spec.instances} instances on "
          f"{provenance.device()} (process {pid}/{nproc}) → {args.out}", file=sys.stderr)
    if nproc == 1 and idle_cores():
        print(f"  one XLA:CPU device of {xla_flags.host_cores()} cores: `vacjax --cpu-devices 0 "
              "sweep …` runs one device per core (~2× on two cores; a store is resumed under "
              "the device count it was begun with)", file=sys.stderr)
    info = run_sweep(spec, args.out, chunk=args.chunk, memory_mb=args.memory_budget,
                     batch=args.batch, cells=cells,
                     fail_after_chunks=args.fail_after_chunks, progress=not args.no_progress,
                     process_index=pid, process_count=nproc, force_resume=args.force_resume)
    print(f"wrote {info['chunks_written']} chunk(s), skipped {info['chunks_skipped']} done; "
          f"{info['instances_computed']} instances in {info['wall_s']:.1f} s "
          f"({info['instances_per_s']:.1f} instances/s incl. compile, "
          f"{info['instance_steps_per_s']:.3g} instance-steps/s with the "
          f"{info['compile_s']:.1f} s of compile excluded; chunk {info['chunk']}, {info['calls']} call(s) of {info['batch']} per "
          f"device, "
          f"{info['n_devices']} device(s), {info['programs']} program(s))", file=sys.stderr)
    return 0
