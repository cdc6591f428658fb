"""The plan of a sweep: cells → compiled Setup groups → chunks, the fixed-width program lanes
that keep an instance's bits independent of the chunk size, and how many chunks one call runs."""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Sequence

import numpy as np

from vacjax.control import options

from .layout import Layout
from .memory import available_memory_mb, bytes_per_instance
from .spec import Spec, SweepError, cell_configs


MAX_AUTO_CHUNK = 2048
# On XLA:CPU the float rounding of an instance depends on the width of the vmapped program and
# on the instance's lane in it (the same 16 draws shifted by one lane change 15/15 values at
# ~1e-6 relative), so the program is a fixed-width vmap of W lanes, mapped (lax.map) over as
# many sub-batches as a chunk needs, and instance i always runs in lane i mod W: its bits depend
# on (seed, cell, i) and W, never on the chunk size (a lax.map over n sub-batches reproduces
# the plain width-W program on each, measured). Other backends run one sub-batch of the whole
# chunk (lane = position in the chunk).
# W is where the width-W program's cost per instance-step stops falling, by the most joints of
# the sweep's arms, and no wider than the CPU's default call (AUTO_BATCH), which an
# auto-sized chunk (up to MAX_AUTO_CHUNK) fills without padding. This project's 2-core x86-64
# CPU, M closed-loop steps/s of `vacjax bench`'s law, the widths compiled in one process and
# timed in turn (best of 5; 2026-12-18):
# gen3_planar3 (4096 rows, 1000 steps) 64 lanes 1.51, 256: 2.27, 1024: 2.28, one vmap of all
# 4096 2.43 — below ~256 lanes the step's few hundred kernels cost more to launch than to run;
# the 7-DoF gen3 (1024 rows, 200 steps) 128: 0.30, 256: 0.32, 512: 0.27, one vmap 0.19 — wider
# sub-batches' intermediates leave the cache. A slot holds whole sub-batches, so a cell of
# fewer instances than W would be padded: W is then the largest power of two within the
# spec's instances (a 64-instance gen3 study runs on 64 lanes).
PROGRAM_WIDTH: dict[str, tuple[tuple[int | None, int], ...]] = {
    "cpu": ((3, 1024), (None, 256)),  # (most joints, lanes), None: any number
}
MIN_PROGRAM_BATCH = 2


def program_width(backend: str, joints: int, instances: int) -> int | None:
    """Lanes of the fixed-width program on ``backend`` for arms of up to ``joints`` joints and
    ``instances`` instances per cell (:data:`PROGRAM_WIDTH`, at most the largest power of two
    within ``instances``), or None where the backend runs each chunk as one sub-batch."""
    for most, lanes in PROGRAM_WIDTH.get(backend, ()):
        if most is None or joints <= most:
            within = 1 << (max(instances, 1).bit_length() - 1)
            return max(min(lanes, within), MIN_PROGRAM_BATCH)
    return None


# Instances per device and call when --batch is not given: on a CPU the cost per instance-step
# stops falling at ~256 and is flat to 16 384; a GPU is launch-bound below ~16 384 and fills
# from 65 536 (docs/performance.md, the two scale tables). The memory budget caps both.
AUTO_BATCH = {"cpu": 1024, "gpu": 65536}


@dataclasses.dataclass
class Plan:
    spec: Spec
    configs: list
    setups: list  # one Setup per group
    group_of_cell: np.ndarray  # (n_cells,) group index
    chunk: int  # instances per chunk: the unit of storage, checksums and completion markers
    n_devices: int
    units: int = 1  # chunks per device and call: a call spans cells of one Setup group
    fixed_width: int | None = None  # lanes of the fixed-width program (program_width), if any

    @property
    def call_batch(self) -> int:
        """Instances per device and call (``units`` padded chunks, possibly of several cells)."""
        return self.units * self.program_batch

    @property
    def chunks_per_cell(self) -> int:
        return math.ceil(self.spec.instances / self.chunk)

    @property
    def width(self) -> int:
        """Lane period of a chunk's slot: the fixed width where the backend has one (instance i
        in lane i mod width), else the chunk itself."""
        return self.fixed_width or max(self.chunk, MIN_PROGRAM_BATCH)

    @property
    def lanes(self) -> int:
        """Lanes of the compiled vmap: the fixed width where the backend has one (the call is
        mapped over sub-batches of it, so bits never depend on the call), else the whole call
        (a GPU wants every instance of the call in one launch)."""
        return self.fixed_width or self.call_batch

    @functools.cached_property
    def sub_batches(self) -> int:
        """Sub-batches of ``width`` lanes per chunk slot: the most that any chunk of a cell
        spans (chunk j starts in lane j·chunk mod width; the starts repeat with a period of
        width / gcd(chunk, width) chunks, and the last chunk may be short)."""
        w, c, n = self.width, self.chunk, self.chunks_per_cell
        js = set(range(min(n, w // math.gcd(c, w)))) | {n - 1}
        return max(math.ceil((j * c % w + len(self.block(j))) / w) for j in js)

    @property
    def program_batch(self) -> int:
        """Rows of one chunk's slot in a call."""
        return self.width * self.sub_batches

    @property
    def layout(self) -> "Layout":
        return Layout(tuple(self.spec.metrics), self.spec.shape, self.spec.instances, self.chunk)

    def jobs(self) -> list[tuple[int, int]]:
        """(cell, block) of every chunk, grouped by Setup so each program compiles once."""
        order = sorted(range(self.spec.n_cells), key=lambda c: (self.group_of_cell[c], c))
        return [(c, j) for c in order for j in range(self.chunks_per_cell)]

    def calls(self, todo: Sequence[tuple[int, int]]) -> list[list[tuple[int, int]]]:
        """``todo`` chunks packed into calls of up to ``n_devices × units`` chunks of one Setup
        group (consecutive in ``todo``, so in cell order within a group)."""
        out: list[list[tuple[int, int]]] = []
        per = self.n_devices * self.units
        for job in todo:
            g = self.group_of_cell[job[0]]
            if out and len(out[-1]) < per and self.group_of_cell[out[-1][0][0]] == g:
                out[-1].append(job)
            else:
                out.append([job])
        return out

    def block(self, j: int) -> np.ndarray:
        return np.arange(j * self.chunk, min((j + 1) * self.chunk, self.spec.instances))


def trace_options(spec: Spec) -> bool:
    """Whether the sweep's cells that differ only in the law options share one program
    (``[sweep] trace_options``; auto: where the backend is launch-bound, not on the CPU)."""
    from vacjax.studies import sharding

    if spec.trace_options == "auto":
        return sharding.launch_bound()
    return spec.trace_options == "on"


def make_plan(spec: Spec, chunk: int | None = None, memory_mb: float | None = None,
              n_devices: int | None = None, batch: int | None = None) -> Plan:
    """Cells → Setup groups → chunks, and how many chunks one device runs per call.

    ``chunk`` (instances per stored chunk; 0/None: sized from memory, at most ``instances``)
    fixes the storage and the unit of resume. ``batch`` (instances per device and call;
    None: from the device kind — :data:`AUTO_BATCH` — and the memory budget) packs that many
    chunks' worth of instances, of any cells that share a compiled program, into one call, so
    a GPU runs ≥ 65 536 instances per launch even when each cell has only a few hundred."""
    import jax

    from vacjax.setup import assemble
    from vacjax.setup import randomize

    configs = cell_configs(spec)
    trace = trace_options(spec)
    groups: dict = {}
    setups, group_of_cell = [], np.zeros(spec.n_cells, int)
    for cell, cfg in enumerate(configs):
        s = assemble.setup_from_config(cfg, record_every=0)
        s = dataclasses.replace(s, fidelity=randomize.fidelity_setup(cfg, spec.random))
        noisy = randomize.is_noisy(cfg, spec.random)
        key = dataclasses.replace(s, noisy=False)
        if trace:  # cells that differ only in the law options: one program, options traced
            key = options.shape_key(key)
        if key not in groups:
            groups[key] = len(setups)
            setups.append(s)
        g = groups[key]
        if trace and setups[g] != s:
            quiet = [dataclasses.replace(x, noisy=False) for x in (setups[g], s)]
            setups[g] = dataclasses.replace(options.merged(quiet), noisy=setups[g].noisy)
        group_of_cell[cell] = g
        if noisy:  # std-0 noise adds exactly zero: one noisy program serves the group
            setups[g] = dataclasses.replace(setups[g], noisy=True)
    n_dev = n_devices or jax.local_device_count()
    if chunk is not None and (isinstance(chunk, bool) or chunk < 0):
        raise SweepError(f"--chunk {chunk}: expected a positive number of instances per chunk "
                         f"(0 or omitted: sized from the memory budget)")
    if memory_mb is not None and not (math.isfinite(memory_mb) and memory_mb > 0):
        raise SweepError(f"--memory-budget {memory_mb}: expected a positive number of MB")
    from vacjax.sim import rollout

    width = program_width(jax.default_backend(),
                          max(rollout.plant_for(s).nv for s in setups), spec.instances)
    c = chunk or spec.chunk
    if c:
        pad = 2 * (width or 0)  # a slot of whole sub-batches
        need = bytes_per_instance(setups[0], configs[0]) * (c + pad) / 2**20
        have = available_memory_mb(fraction=1.0)
        if need > have:
            raise SweepError(
                f"chunk {c}: needs ≈ {need:.0f} MB of working memory per device, more than the "
                f"≈ {have:.0f} MB available; choose a smaller --chunk (or 0: sized from memory)")
    if not c:
        memory_mb = available_memory_mb() if memory_mb is None else memory_mb
        bpi = max(bytes_per_instance(setups[0], configs[0]), 1)
        c = int(memory_mb * 2**20 // bpi)
        # CPU throughput is flat beyond ~2k instances (bench --scale); a GPU wants 64k+
        cap = MAX_AUTO_CHUNK if jax.default_backend() == "cpu" else 1 << 18
        c = max(MIN_PROGRAM_BATCH, min(c, cap, spec.instances))
    plan = Plan(spec, configs, setups, group_of_cell, c, n_dev, fixed_width=width)
    if batch is not None and (isinstance(batch, bool) or batch < 1):
        raise SweepError(f"--batch {batch}: expected a positive number of instances per device "
                         f"and call (omit it: sized from the device and its memory)")
    pb = plan.program_batch
    if batch is None:
        memory_mb = available_memory_mb() if memory_mb is None else memory_mb
        bpi = max(bytes_per_instance(setups[0], configs[0]), 1)
        target = min(AUTO_BATCH.get(jax.default_backend(), AUTO_BATCH["gpu"]),
                     int(memory_mb * 2**20 // bpi))
    else:
        target = batch
    # no more chunks per call than the largest group can fill on every device; on lanes, as
    # many per device whatever the device count: each device then runs the one-device loop over
    # sub-batches (XLA compiles a loop by its trip count, which can move a metric's last bit)
    group_chunks = max(int(np.sum(group_of_cell == g)) for g in range(len(setups)))
    fill = math.ceil(group_chunks * plan.chunks_per_cell / (1 if width else n_dev))
    plan.units = max(1, min(math.ceil(target / pb) if batch else target // pb, fill))
    if batch is not None:
        need = bytes_per_instance(setups[0], configs[0]) * plan.call_batch / 2**20
        have = available_memory_mb(fraction=1.0)
        if need > have:
            raise SweepError(
                f"--batch {batch}: needs ≈ {need:.0f} MB of working memory per device, more "
                f"than the ≈ {have:.0f} MB available; choose a smaller --batch")
    return plan
