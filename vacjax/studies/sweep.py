"""``vacjax sweep``: Monte-Carlo studies over a grid of configurations, stored as a resumable
Zarr store — spec parsing, the plan (cells → compiled Setup groups → chunks), the sharded
evaluation and the store. The spec format and how a grid maps onto compiled programs are in
docs/sweep.md; every spec key with its default and units in docs/config.md.

Bit-reproducibility: an instance's inputs depend on ``(seed, cell, index)`` only, and its
lane in the fixed-width program is ``index mod PROGRAM_WIDTH`` (on the CPU), so its bits do
not depend on the chunk size, the cell's other instances or ``--cells``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import pathlib
import sys
import time
import tomllib
from typing import Any, Mapping, Sequence

import numpy as np

from vacjax import cf, compile_progress
from vacjax.setup import config as config_lib
from vacjax.sim import metrics as met
from vacjax.setup import schema
from vacjax.setup.config import ConfigError
from vacjax.setup.schema import Field

SPEC_SECTIONS = ("sweep", "config", "random", "axes")
# The [sweep] table as schema fields (listed by ``vacjax config --list`` and docs/config.md).
SWEEP_FIELDS: dict[str, Field] = {
    "scenario": Field("str", None, "base scenario", optional=True),
    "instances": Field("int", 64, "Monte-Carlo instances per grid cell", min=1),
    "seed": Field("int", 0, "seed: instance i of cell c draws from (seed, c, i)", min=0),
    "chunk": Field("int", 0, "instances per vmapped chunk (0: sized from --memory-budget)",
                   min=0),
    "metrics": Field("strs", (), "metrics stored (empty: all; diverged is always kept)",
                     choices=met.METRIC_NAMES + met.ROW_METRIC_NAMES),
    "description": Field("str", "", "free text stored with the results"),
    "name": Field("str", None, "study name (default: the spec file's stem)", optional=True),
}
SWEEP_KEYS = tuple(SWEEP_FIELDS)
DONE_DIR = "_done"
FLAG_METRICS = ("diverged", "limit_cycle")  # 0/1 per instance: stored as int8 (CF flag)
FAIL_ENV = "VACJAX_SWEEP_FAIL_AFTER_CHUNKS"
DEFAULT_MEMORY_MB = 1024
MAX_AUTO_CHUNK = 2048
# On XLA:CPU the float rounding of an instance depends on the width of the vmapped program and
# on the instance's lane in it (the same 16 draws shifted by one lane change 15/15 values at
# ~1e-6 relative), so the program is a fixed-width vmap of PROGRAM_WIDTH lanes, mapped
# (lax.map) over as many sub-batches as a chunk needs, and instance i always runs in lane
# i mod PROGRAM_WIDTH: its bits depend on (seed, cell, i) and the width, never on the chunk
# size (a lax.map over n sub-batches reproduces the plain width-W program on each, measured).
# Other backends run one sub-batch of the whole chunk (lane = position in the chunk).
PROGRAM_WIDTH = {"cpu": 16}
MIN_PROGRAM_BATCH = 2
# Instances per device and call when --batch is not given: on a CPU the cost per instance-step
# stops falling at ~256 and is flat to 16 384 (README, CPU scale); a GPU is launch-bound below
# ~16 384 and fills from 65 536 (README, H100 scale). The memory budget caps both.
AUTO_BATCH = {"cpu": 1024, "gpu": 65536}

# Rough closed-loop throughput (instance-steps per second) measured on the 2-core CPU of the
# development machine, batch 256–1024: used only for the --dry-run time estimate.
RATE_HINT = {"gen3_planar3": 2.0e5, "planar2": 3.0e5, "gen3": 4.0e4}
COMPILE_HINT_S = 25.0
# Working memory of one instance inside the compiled step, as a multiple of its scan carry
# (the step's temporaries: two models' mass matrices, Jacobians, task dynamics, filters).
WORKSPACE_FACTOR = 24


class SweepError(ConfigError):
    """A sweep spec or store is unusable (subclass of ConfigError: the CLI prints it cleanly)."""


# --------------------------------------------------------------------------------------------
# Spec
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Axis:
    """One grid axis. ``key`` is the config key (None for a variant axis); ``values`` are the
    coordinate values (floats or strings); ``overrides[i]`` is the flat config of value i."""

    name: str
    key: str | None
    values: tuple
    overrides: tuple[dict, ...]

    @property
    def categorical(self) -> bool:
        return any(isinstance(v, str) for v in self.values)


@dataclasses.dataclass(frozen=True)
class Spec:
    name: str
    description: str
    scenario: str | None
    instances: int
    seed: int
    chunk: int  # 0: auto
    metrics: tuple[str, ...]
    config: dict
    random: dict
    axes: tuple[Axis, ...]
    source: str = ""  # the TOML text it was read from (provenance)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(a.values) for a in self.axes)

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.shape, dtype=int))

    def resolved(self) -> dict:
        """Everything that determines the results, as plain JSON-able data."""
        return {
            "name": self.name,
            "scenario": self.scenario,
            "instances": self.instances,
            "seed": self.seed,
            "metrics": list(self.metrics),
            "config": _plain(self.config),
            "random": _plain(self.random),
            "axes": [
                {"name": a.name, "key": a.key, "values": list(a.values),
                 "overrides": [_plain(o) for o in a.overrides]}
                for a in self.axes
            ],
        }

    def spec_hash(self) -> str:
        """Identity of the spec by its content: everything in :meth:`resolved` except the
        name (a renamed spec file still resumes its store)."""
        content = {k: v for k, v in self.resolved().items() if k != "name"}
        text = json.dumps(content, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def legacy_spec_hash(self) -> str:
        """The hash older stores carry (it included the spec's file name)."""
        text = json.dumps(self.resolved(), sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @classmethod
    def from_resolved(cls, d: Mapping[str, Any], description: str = "", source: str = "",
                      chunk: int = 0) -> "Spec":
        """The spec a store was made from, rebuilt from its ``spec_json`` attribute (for
        ``vacjax verify --repair``); its :meth:`spec_hash` equals the store's."""
        axes = tuple(Axis(a["name"], a["key"], tuple(a["values"]),
                          tuple(dict(o) for o in a["overrides"])) for a in d["axes"])
        return cls(name=d["name"], description=description, scenario=d["scenario"],
                   instances=int(d["instances"]), seed=int(d["seed"]), chunk=chunk,
                   metrics=tuple(d["metrics"]), config=dict(d["config"]),
                   random=dict(d["random"]), axes=axes, source=source)


def _plain(v):
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def _flat_axes(tree: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """``[axes]`` entries in order; unquoted dotted keys (``controller.phi = [...]``) arrive as
    nested tables and are flattened back to ``controller.phi``."""
    out = []
    for k, v in tree.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.extend(_flat_axes(v, prefix=f"{name}."))
        else:
            out.append((name, v))
    return out


def _coord_value(key: str, v: Any):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return float(v)
    if isinstance(v, str):
        return v
    return json.dumps(v)  # a list value: labelled by its text


def _parse_axis(name: str, values: Any) -> Axis:
    """One ``[axes]`` entry → :class:`Axis` (values of each cell checked later, when every
    cell's config is resolved)."""
    where = f"axes.{name}"
    if not isinstance(values, list) or not values:
        raise SweepError(f"{where} = {values!r}: expected a list of values" if values != [] else
                         f"{where} = []: empty axis; expected at least one value")
    if all(isinstance(v, Mapping) for v in values):  # variant axis
        labels, overrides = [], []
        for i, v in enumerate(values):
            v = dict(v)
            label = v.pop("label", None)
            if not isinstance(label, str) or not label:
                raise SweepError(f"{where}[{i}] = {values[i]!r}: a variant needs a label = \"...\"")
            if not v:
                raise SweepError(f"{where}[{i}] ({label!r}): a variant needs at least one key")
            # quoted "controller.phi" keys stay flat; nested tables come from unquoted ones
            flat = dict(_flat_axes(config_lib.flatten(v)))
            for k, x in flat.items():
                if k not in config_lib.SCHEMA:
                    raise SweepError(str(schema.unknown_key(
                        f"{where}[{i}].{k}", x, config_lib.SCHEMA, what="configuration key",
                        docs=config_lib.SCHEMA, key=k, listing=False)))
            labels.append(label)
            overrides.append(flat)
        axis = Axis(name, None, tuple(labels), tuple(overrides))
    elif any(isinstance(v, Mapping) for v in values):
        raise SweepError(f"{where}: mixes tables and plain values; expected one kind")
    else:
        if name not in config_lib.SCHEMA:
            hint = schema.suggest(name, config_lib.SCHEMA, config_lib.SCHEMA)
            raise SweepError(
                f"{where} = {values!r}: {name!r} is not a configuration key{hint} (a variant "
                f"axis takes a list of tables with a label)"
            )
        coords = tuple(_coord_value(name, v) for v in values)
        if len({type(c) for c in coords}) > 1:
            raise SweepError(f"{where} = {values!r}: mixes numbers and strings")
        axis = Axis(name, name, coords, tuple({name: v} for v in values))
    if len(set(axis.values)) != len(axis.values):
        raise SweepError(f"{where} = {list(axis.values)!r}: duplicate values")
    return axis


def parse_spec(tree: Mapping[str, Any], source: str = "", name: str = "sweep",
               overrides: Sequence[str] = ()) -> Spec:
    """Validate a parsed sweep TOML (every cell's config and distribution included) before any
    work; raises :class:`SweepError` naming the key, the value and what was expected."""
    try:
        for k in tree:
            if k not in SPEC_SECTIONS:
                raise SweepError(f"[{k}]: unknown section of a sweep spec"
                                 f"{schema.suggest(k, SPEC_SECTIONS)}; expected "
                                 f"{list(SPEC_SECTIONS)}")
        sw = schema.check_table("sweep", dict(tree.get("sweep", {})), SWEEP_FIELDS)
    except SweepError:
        raise
    except ConfigError as e:
        raise SweepError(str(e)) from None
    instances, seed, chunk = sw["instances"], sw["seed"], sw["chunk"]
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise SweepError(f"sweep.seed = {seed!r}: expected an integer in [0, 2**63)")
    metrics = tuple(sw["metrics"] or met.METRIC_NAMES + met.ROW_METRIC_NAMES)
    if "diverged" not in metrics:  # heatmaps mark diverged cells: always keep the flag
        metrics = metrics + ("diverged",)
    scenario = sw.get("scenario")
    base = config_lib.flatten(dict(tree.get("config", {})))
    for text in overrides:
        k, v = config_lib.parse_override(text)
        base[k] = v
    if "seed" in base:
        raise SweepError("config.seed: set the seed in [sweep] (seed = ...), not in [config]")
    dist = dict(tree.get("random", {}))
    axes_tree = tree.get("axes", {})
    if not isinstance(axes_tree, Mapping):
        raise SweepError(f"axes = {axes_tree!r}: expected a table of axes")
    axes = tuple(_parse_axis(n, v) for n, v in _flat_axes(axes_tree))
    names = [a.name for a in axes]
    if len(set(names)) != len(names):
        raise SweepError(f"axes: duplicate axis names {names}")
    spec = Spec(
        name=str(sw["name"] or name), description=sw["description"],
        scenario=scenario, instances=instances, seed=seed, chunk=chunk, metrics=metrics,
        config=base, random=dist, axes=axes, source=source,
    )
    configs = cell_configs(spec)  # validates every cell's config and distribution now
    if not sw["metrics"]:  # all the metrics the cells define (no column that is NaN by design)
        coupled = any(c["force.profile"] == "human" or c["env.wall"] for c in configs)
        spec = dataclasses.replace(spec, metrics=tuple(
            m for m in spec.metrics
            if m in met.applicable(coupled) or m in met.ROW_METRIC_NAMES))
    return spec


def load_spec(path: str | os.PathLike, overrides: Sequence[str] = (),
              instances: int | None = None, config_files: Sequence[str] = ()) -> Spec:
    """Read and validate a sweep spec. ``config_files`` (e.g. a tuned ``gains.toml``) are layered
    over the spec's ``[config]`` — and become part of the spec (its text and hash)."""
    path = pathlib.Path(path)
    if not path.exists():
        raise SweepError(f"sweep spec {str(path)!r}: file not found")
    text = path.read_text()
    try:
        tree = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"sweep spec {str(path)!r}: not valid TOML ({e})") from None
    for f in config_files:
        layer = config_lib.load_toml(f)  # flat section.key mapping; raises ConfigError
        tree["config"] = {**config_lib.flatten(dict(tree.get("config", {}))), **layer}
        text += f"\n# --config {f}\n" + pathlib.Path(f).read_text()
    if instances is not None:
        tree.setdefault("sweep", {})["instances"] = instances
    return parse_spec(tree, source=text, name=path.stem, overrides=overrides)


def cell_index_tuple(spec: Spec, cell: int) -> tuple[int, ...]:
    return tuple(int(i) for i in np.unravel_index(cell, spec.shape)) if spec.axes else ()


def cell_overrides(spec: Spec, cell: int) -> dict:
    flat = dict(spec.config)
    for axis, i in zip(spec.axes, cell_index_tuple(spec, cell)):
        flat.update(axis.overrides[i])
    return flat


def cell_configs(spec: Spec) -> list:
    """Resolved :class:`Config` of every cell (flat index order, C order over the axes), with
    the distribution validated against each; errors name the cell."""
    from vacjax.setup import randomize
    from vacjax.setup.scenarios import scenario_overrides

    base = scenario_overrides(spec.scenario) if spec.scenario else {}
    out = []
    for cell in range(spec.n_cells):
        flat = base | cell_overrides(spec, cell) | {"seed": spec.seed}
        where = ", ".join(f"{a.name}={a.values[i]!r}"
                          for a, i in zip(spec.axes, cell_index_tuple(spec, cell)))
        try:
            cfg = config_lib.resolve(flat, scenario=spec.scenario)
            config_lib.check_scored(cfg)
            randomize.validate(spec.random, cfg)
        except ConfigError as e:
            raise SweepError(f"{e}" + (f" (in grid cell {where})" if where else "")) from None
        out.append(cfg)
    return out


# --------------------------------------------------------------------------------------------
# Plan: cells → Setup groups → chunks
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Plan:
    spec: Spec
    configs: list
    setups: list  # one Setup per group
    group_of_cell: np.ndarray  # (n_cells,) group index
    chunk: int  # instances per chunk: the unit of storage, checksums and completion markers
    n_devices: int
    units: int = 1  # chunks per device and call: a call spans cells of one Setup group

    @property
    def call_batch(self) -> int:
        """Instances per device and call (``units`` padded chunks, possibly of several cells)."""
        return self.units * self.program_batch

    @property
    def chunks_per_cell(self) -> int:
        return math.ceil(self.spec.instances / self.chunk)

    @property
    def width(self) -> int:
        """Lane period of a chunk's slot: PROGRAM_WIDTH on its backend (instance i in lane
        i mod width), else the chunk itself."""
        import jax

        return PROGRAM_WIDTH.get(jax.default_backend()) or max(self.chunk, MIN_PROGRAM_BATCH)

    @property
    def lanes(self) -> int:
        """Lanes of the compiled vmap: the fixed PROGRAM_WIDTH where the backend has one (the
        call is mapped over sub-batches of it, so bits never depend on the call), else the
        whole call (a GPU wants every instance of the call in one launch)."""
        import jax

        return PROGRAM_WIDTH.get(jax.default_backend()) or self.call_batch

    @property
    def sub_batches(self) -> int:
        """Sub-batches of ``width`` lanes per chunk slot: enough for a chunk that starts at any
        lane."""
        w = self.width
        return math.ceil(self.chunk / w) + (1 if self.chunk % w else 0)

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


def carry_bytes(setup, cfg) -> int:
    """Bytes of one instance's scan carry (state and metrics), from shapes alone."""
    import jax

    from vacjax.setup import assemble
    from vacjax.sim import rollout

    params = assemble.params_from_config(cfg)
    inst = assemble.instance_from_config(cfg)
    plant = rollout.plant_for(setup)
    st = jax.eval_shape(
        lambda p, i: (rollout.init_state(setup, plant, p, i), rollout.init_metrics(plant, setup)),
        params, inst,
    )
    return int(sum(np.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(st)))


def bytes_per_instance(setup, cfg) -> int:
    return WORKSPACE_FACTOR * carry_bytes(setup, cfg) + 4096  # + inputs and outputs


def available_memory_mb(fraction: float = 0.25) -> float:
    """A working-memory budget from what this machine has: ``fraction`` of the first local
    device's free memory (GPU: the allocator's limit minus what is in use; CPU: the kernel's
    MemAvailable). Falls back to DEFAULT_MEMORY_MB when neither can be read."""
    import jax

    dev = jax.local_devices()[0]
    try:
        stats = dev.memory_stats() or {}
    except Exception:  # noqa: BLE001 - backends without memory stats
        stats = {}
    if stats.get("bytes_limit"):
        free = stats["bytes_limit"] - stats.get("bytes_in_use", 0)
        return max(fraction * free / 2**20, 64.0)
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return max(fraction * int(line.split()[1]) / 1024, 64.0)
    except OSError:
        pass
    return float(DEFAULT_MEMORY_MB)


def check_batch_memory(key: str, batch: int, cfg, factor: float = 1.0) -> float:
    """Raise a ConfigError when ``batch`` instances of ``cfg`` cannot fit this machine: the
    estimate is ``factor`` × the sweep's working memory per instance (a lower bound for
    gradient runs, which also keep checkpointed segments). Returns the estimate in MB."""
    from vacjax.setup import assemble

    setup = assemble.setup_from_config(cfg, record_every=0)
    need = factor * bytes_per_instance(setup, cfg) * batch / 2**20
    have = available_memory_mb(fraction=1.0)
    if need > have:
        raise ConfigError(f"{key} = {batch}: needs ≈ {need:.0f} MB of working memory, more than "
                          f"the ≈ {have:.0f} MB available on this device; use fewer instances")
    return need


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
    groups: dict = {}
    setups, group_of_cell = [], np.zeros(spec.n_cells, int)
    for cell, cfg in enumerate(configs):
        s = assemble.setup_from_config(cfg, record_every=0)
        s = dataclasses.replace(s, fidelity=randomize.fidelity_setup(cfg, spec.random))
        noisy = randomize.is_noisy(cfg, spec.random)
        key = dataclasses.replace(s, noisy=False)
        if key not in groups:
            groups[key] = len(setups)
            setups.append(s)
        g = groups[key]
        group_of_cell[cell] = g
        if noisy:  # std-0 noise adds exactly zero: one noisy program serves the group
            setups[g] = dataclasses.replace(setups[g], noisy=True)
    n_dev = n_devices or jax.local_device_count()
    if chunk is not None and (isinstance(chunk, bool) or chunk < 0):
        raise SweepError(f"--chunk {chunk}: expected a positive number of instances per chunk "
                         f"(0 or omitted: sized from the memory budget)")
    if memory_mb is not None and not (math.isfinite(memory_mb) and memory_mb > 0):
        raise SweepError(f"--memory-budget {memory_mb}: expected a positive number of MB")
    c = chunk or spec.chunk
    if c:
        need = bytes_per_instance(setups[0], configs[0]) * (c + 2 * 16) / 2**20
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
    plan = Plan(spec, configs, setups, group_of_cell, c, n_dev)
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
    # no more chunks per call than the largest group can fill on every device
    group_chunks = max(int(np.sum(group_of_cell == g)) for g in range(len(setups)))
    fill = math.ceil(group_chunks * plan.chunks_per_cell / n_dev)
    plan.units = max(1, min(math.ceil(target / pb) if batch else target // pb, fill))
    if batch is not None:
        need = bytes_per_instance(setups[0], configs[0]) * plan.call_batch / 2**20
        have = available_memory_mb(fraction=1.0)
        if need > have:
            raise SweepError(
                f"--batch {batch}: needs ≈ {need:.0f} MB of working memory per device, more "
                f"than the ≈ {have:.0f} MB available; choose a smaller --batch")
    return plan


# --------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------


def _slot(plan: Plan, block: int) -> tuple[np.ndarray, np.ndarray]:
    """(instance index of every row of a chunk's slot, the rows that hold the chunk). Where
    the backend has a fixed width, instance i sits in lane i mod width (its bits do not depend
    on the chunk size); the other rows repeat the chunk's first instance and are discarded."""
    idx = plan.block(block)
    pos = idx - (idx[0] // plan.width) * plan.width
    row = np.full(plan.program_batch, idx[0])
    row[pos] = idx
    return row, pos


def _call_inputs(plan: Plan, units: Sequence[tuple[int, int]]):
    """Params and Instances of one call, (n_devices × call_batch,) rows: one slot per chunk
    (:func:`_slot`), each row with its own cell's Params; a short call is padded by repeating
    its last chunk, so every call of a group runs the same compiled program."""
    import jax

    from vacjax.setup import assemble
    from vacjax.setup import randomize

    spec = plan.spec
    per = plan.program_batch
    padded = list(units) + [units[-1]] * (plan.n_devices * plan.units - len(units))
    by_cell: dict[int, list[np.ndarray]] = {}
    order = []
    for cell, block in padded:
        by_cell.setdefault(cell, []).append(_slot(plan, block)[0])
        order.append((cell, len(by_cell[cell]) - 1))
    insts, params = {}, {}
    for cell, slots in by_cell.items():  # one compiled draw per cell of the call
        keys = randomize.cell_keys(spec.seed, cell, np.concatenate(slots))
        insts[cell] = jax.device_get(randomize.draw_batch(plan.configs[cell], spec.random, keys))
        params[cell] = jax.device_get(assemble.params_from_config(plan.configs[cell]))
    # assembled on the host: thousands of small device ops would cost more than the call
    inst = jax.tree.map(lambda *a: np.concatenate(a, axis=0),
                        *[jax.tree.map(lambda a: a[k * per:(k + 1) * per], insts[c])
                          for c, k in order])
    prm = jax.tree.map(lambda *a: np.repeat(np.stack(a), per, axis=0),
                       *[params[c] for c, _ in order])
    return prm, inst


def dispatch_units(plan: Plan, units: Sequence[tuple[int, int]]):
    """Launch one call of up to ``n_devices × units`` chunks of one Setup group (any of its
    cells) without waiting for it: JAX dispatches asynchronously, so the host can draw the
    next call's instances while the device runs this one. :func:`collect_units` waits."""
    from vacjax.sim import rollout

    assert 0 < len(units) <= plan.n_devices * plan.units
    setup = plan.setups[plan.group_of_cell[units[0][0]]]
    assert all(plan.setups[plan.group_of_cell[c]] == setup for c, _ in units)
    params, inst = _call_inputs(plan, units)
    fn = rollout.batched_run(setup, rollout.all_batched(params), rollout.all_batched(inst),
                              devices=plan.n_devices, metrics_only=True, lanes=plan.lanes)
    rows = plan.n_devices * plan.call_batch
    fn = compile_progress.compile_program(
        fn, params, inst, key=("sweep", setup, plan.n_devices, rows, plan.lanes),
        what=f"closed loop for {compile_progress.describe_batch(rows, setup)}"
             + (f" on {plan.n_devices} devices" if plan.n_devices > 1 else ""))
    return units, fn(params, inst)


def collect_units(plan: Plan, launched) -> list[dict[str, np.ndarray]]:
    """The metrics of a :func:`dispatch_units` call: one ``{name: (len(block),) array}`` per
    chunk."""
    units, metrics = launched
    metrics = {m: np.asarray(metrics[m]) for m in plan.spec.metrics}
    per = plan.program_batch
    out = []
    for k, (_, block) in enumerate(units):
        pos = _slot(plan, block)[1]
        out.append({m: v[k * per + pos] for m, v in metrics.items()})
    return out


def evaluate_units(plan: Plan, units: Sequence[tuple[int, int]]) -> list[dict[str, np.ndarray]]:
    """Metrics of up to ``n_devices × units`` chunks of one Setup group in one sharded call."""
    return collect_units(plan, dispatch_units(plan, units))


def evaluate_blocks(plan: Plan, cell: int, blocks: Sequence[int]) -> list[dict[str, np.ndarray]]:
    """Metrics of chunks of one cell (see :func:`evaluate_units`)."""
    per = plan.n_devices * plan.units
    out = []
    for k in range(0, len(blocks), per):
        out += evaluate_units(plan, [(cell, b) for b in blocks[k:k + per]])
    return out


def evaluate_chunk(plan: Plan, cell: int, block: int) -> dict[str, np.ndarray]:
    """Metrics of one chunk: ``{name: (len(block),) array}``."""
    return evaluate_blocks(plan, cell, [block])[0]


def evaluate_cell(plan: Plan, cell: int) -> dict[str, np.ndarray]:
    """All instances of one cell, in memory (the same chunks a sweep computes)."""
    parts = evaluate_blocks(plan, cell, list(range(plan.chunks_per_cell)))
    return {m: np.concatenate([p[m] for p in parts]) for m in plan.spec.metrics}


# --------------------------------------------------------------------------------------------
# Store
# --------------------------------------------------------------------------------------------


def axis_units(key: str | None) -> str:
    """Units of a config key, from the text after the last comma of its schema doc."""
    if key is None or key not in config_lib.SCHEMA:
        return ""
    if key in config_lib.UNITS:
        return config_lib.UNITS[key]
    doc = config_lib.SCHEMA[key].doc
    if "," in doc:
        tail = doc.rsplit(",", 1)[1].strip()
        if len(tail) <= 12 and " " not in tail.replace("N m", "N·m"):
            return tail
    return ""


def _marker(store: pathlib.Path, cell: int, block: int) -> pathlib.Path:
    return store / DONE_DIR / f"{cell:06d}-{block:05d}"


def done_chunks(store: pathlib.Path) -> set[tuple[int, int]]:
    """(cell, block) of every completion marker (not yet checked against its checksums)."""
    d = store / DONE_DIR
    if not d.is_dir():
        return set()
    out = set()
    for p in d.iterdir():
        a, _, b = p.name.partition("-")
        if a.isdigit() and b.isdigit():
            out.add((int(a), int(b)))
    return out


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where each chunk lives in a store: what :func:`verify_store` needs, readable from the
    store's own attributes (no spec resolution, no JAX)."""

    metrics: tuple[str, ...]
    grid: tuple[int, ...]
    instances: int
    chunk: int

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.grid, dtype=int))

    @property
    def chunks_per_cell(self) -> int:
        return math.ceil(self.instances / self.chunk)

    def region(self, cell: int, block: int) -> tuple:
        lo = block * self.chunk
        hi = min(lo + self.chunk, self.instances)
        grid = tuple(int(i) for i in np.unravel_index(cell, self.grid)) if self.grid else ()
        return grid + (slice(lo, hi),)

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any]) -> "Layout":
        d = json.loads(attrs["spec_json"])
        return cls(tuple(d["metrics"]), tuple(len(a["values"]) for a in d["axes"]),
                   int(d["instances"]), int(attrs["chunk"]))


def chunk_digest(values: np.ndarray) -> str:
    """Checksum of one metric's chunk as stored (float32 bytes, NaN payloads included)."""
    v = np.ascontiguousarray(np.asarray(values, np.float32))
    return hashlib.blake2b(v.tobytes(), digest_size=16).hexdigest()


def _write_marker(store: pathlib.Path, cell: int, block: int, digests: dict[str, str],
                  process: int, fingerprint_id: str) -> None:
    from vacjax import outputs

    body = {"process": process, "time": time.time(), "fingerprint": fingerprint_id,
            "digest": digests}
    # No fsync: the chunk's data is not flushed either, and a marker that outlives its data (a
    # power cut) fails its checksum on the next verification, which recomputes the chunk.
    outputs.atomic_write_bytes(_marker(store, cell, block), json.dumps(body).encode(),
                               fsync=False)


def _read_marker(store: pathlib.Path, cell: int, block: int) -> dict | None:
    try:
        body = json.loads(_marker(store, cell, block).read_text())
    except (OSError, ValueError):
        return None
    return body if isinstance(body, dict) else None


# Fields of the fingerprint that determine a store's bits; a resume under other values would
# mix differently computed chunks. The rest of the fingerprint is recorded for provenance.
FINGERPRINT_KEYS = ("spec", "config", "vacjax_source", "jax", "jaxlib", "mujoco",
                    "mujoco-mjx", "device", "x64", "dynamics", "chunk", "width", "lanes",
                    "xla_flags")


def fingerprint(plan: Plan) -> dict:
    """What determines the bits of a store besides the spec: the resolved config of every cell
    (so a changed default shows), the package sources, the JAX / MuJoCo versions, the device
    kind, float width, the dynamics path of each model, the chunk and program sizes and the
    XLA flags."""
    import jax

    from vacjax import provenance
    from vacjax.plant import dynamics as plant_lib

    v = provenance.versions()
    dev = jax.local_devices()[0]
    configs = json.dumps([c.raw for c in plan.configs], sort_keys=True, default=str)
    paths = sorted({f"{s.model}:{'mjx' if plant_lib.load_plant(s.model).chain is None else 'chain'}"
                    for s in plan.setups})
    return {
        "spec": plan.spec.spec_hash(),
        "config": hashlib.sha256(configs.encode()).hexdigest()[:16],
        "vacjax": v.get("vacjax", ""),
        "vacjax_source": provenance.source_digest(),
        "commit": provenance.commit(),
        "jax": v.get("jax", ""), "jaxlib": v.get("jaxlib", ""),
        "mujoco": v.get("mujoco", ""), "mujoco-mjx": v.get("mujoco-mjx", ""),
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', dev.platform)}",
        "x64": bool(jax.config.jax_enable_x64),
        "dynamics": paths,
        "chunk": plan.chunk,
        "width": plan.width,
        "lanes": plan.lanes,
        "call_batch": plan.call_batch,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def fingerprint_id(fp: Mapping[str, Any]) -> str:
    text = json.dumps({k: fp.get(k) for k in FINGERPRINT_KEYS}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _store_attrs(plan: Plan, fp: dict) -> dict:
    from vacjax import provenance

    spec = plan.spec
    prov = provenance.provenance()
    return {
        "Conventions": cf.CONVENTIONS,
        "title": f"vacjax sweep {spec.name}",
        "git_commit": (prov["git"] or {}).get("commit", ""),
        "description": spec.description,
        "spec_hash": spec.spec_hash(),
        "spec_json": json.dumps(spec.resolved(), indent=1, default=str),
        "spec_toml": spec.source,
        "base_config_toml": plan.configs[0].to_toml(),
        "seed": spec.seed,
        "instances": spec.instances,
        "chunk": plan.chunk,
        "batch": plan.call_batch,
        "scenario": spec.scenario or "",
        "axes": json.dumps([a.name for a in spec.axes]),
        "setups": json.dumps([dataclasses.asdict(s) for s in plan.setups], default=str),
        "provenance": json.dumps(prov),
        "fingerprint": json.dumps(fp),
        "fingerprint_id": fingerprint_id(fp),
        "device": prov["device"],
        "vacjax_version": prov["versions"].get("vacjax", ""),
        "jax_version": prov["versions"].get("jax", ""),
        "mujoco_version": prov["versions"].get("mujoco", ""),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "instance_key": "randomize.instance_key(seed, cell, instance): cell is the C-order "
                        "flat index over the axes",
    }


def _open_group(store: pathlib.Path, mode: str):
    """The store's Zarr group; quiet about ``_done/`` (not a Zarr node, by design)."""
    import warnings

    import zarr

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return zarr.open_group(str(store), mode=mode, zarr_format=2)


def _consolidated(store: pathlib.Path) -> dict | None:
    """The consolidated metadata (``.zmetadata``) as JSON, or None."""
    try:
        meta = json.loads((store / ".zmetadata").read_text())["metadata"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return meta if isinstance(meta, dict) else None


def _open_attrs(store: pathlib.Path) -> dict | None:
    """The store's attributes, from ``.zattrs`` or, if that is lost, the consolidated copy."""
    try:
        return dict(json.loads((store / ".zattrs").read_text()))
    except (OSError, ValueError, TypeError):
        pass
    meta = _consolidated(store)
    if meta and isinstance(meta.get(".zattrs"), dict):
        return dict(meta[".zattrs"])
    return None


def describe_husk(store: pathlib.Path) -> str | None:
    """Why ``store`` is not a usable vacjax store (None if it is one)."""
    if not store.exists():
        return "not found"
    if not store.is_dir():
        return "is a file, not a Zarr store directory"
    attrs = _open_attrs(store)
    if attrs is None:
        if not any(store.iterdir()):
            return "is an empty directory, not a sweep store"
        return ("has no readable Zarr metadata: not a vacjax sweep store (or one whose creation "
                "was interrupted)")
    if "spec_hash" not in attrs or "spec_json" not in attrs:
        return "is a Zarr store but not a vacjax sweep store (no spec in its attributes)"
    return None


def check_store(store: pathlib.Path, plan: Plan, fp: dict | None = None,
                force_resume: bool = False, log=None) -> bool:
    """True if a store for this spec exists (resume), False if there is none; refuses a store
    of another spec, another chunk size, one written under another fingerprint (unless
    ``force_resume``), or a path that is not a sweep store."""
    log = sys.stderr if log is None else log
    if not store.exists():
        return False
    if store.is_dir() and not any(store.iterdir()):
        return False
    why = describe_husk(store)
    if why is not None:
        raise SweepError(f"--out {str(store)!r}: {why}; refusing to overwrite it (choose another "
                         f"--out)")
    attrs = _open_attrs(store)
    if attrs["spec_hash"] not in (plan.spec.spec_hash(), plan.spec.legacy_spec_hash()):
        raise SweepError(
            f"--out {str(store)!r}: holds a sweep of another spec (spec_hash "
            f"{attrs['spec_hash']} ≠ {plan.spec.spec_hash()} of this one); refusing to "
            f"overwrite or mix results (choose another --out, or rerun the spec that made it)"
        )
    if int(attrs["chunk"]) != plan.chunk:
        raise SweepError(
            f"--chunk {plan.chunk}: the store {str(store)!r} was written with chunk "
            f"{attrs['chunk']}; resume with the same chunk size (or omit --chunk)"
        )
    if fp is not None:
        try:
            old = json.loads(attrs.get("fingerprint") or "null")
        except ValueError:
            old = None
        if old is None:
            print(f"vacjax sweep: {str(store)!r} records no fingerprint (an older store); "
                  f"cannot check that this resume computes as the first run did", file=log)
        else:
            diff = [f"{k} {old.get(k)!r} → {fp.get(k)!r}" for k in FINGERPRINT_KEYS
                    if old.get(k) != fp.get(k)]
            if diff and not force_resume:
                raise SweepError(
                    f"--out {str(store)!r}: was written under another setup ({'; '.join(diff)}); "
                    f"resuming would mix differently computed chunks. Resume where it was made, "
                    f"choose another --out, or pass --force-resume to mix them knowingly")
            if diff:
                print(f"vacjax sweep: --force-resume: new chunks computed under "
                      f"{'; '.join(diff)} (their markers record fingerprint "
                      f"{fingerprint_id(fp)})", file=log)
    return True


def create_store(store: pathlib.Path, plan: Plan, fp: dict | None = None) -> None:
    """An empty (NaN) store with coordinates, units and attrs, built in a hidden sibling and
    renamed into place: a kill leaves no store or a complete empty one. The metric arrays are
    created as metadata only (their NaN fill is implicit), so a large grid costs no memory."""
    import warnings

    import xarray as xr
    import zarr

    from vacjax import outputs

    spec = plan.spec
    fp = fingerprint(plan) if fp is None else fp
    dims = tuple(a.name for a in spec.axes) + ("instance",)
    shape = spec.shape + (spec.instances,)
    coords: dict[str, Any] = {}
    for a in spec.axes:
        # a string coordinate has no units; a numeric one without units is dimensionless
        units = {} if a.categorical else {"units": cf.udunits(axis_units(a.key))}
        attrs = {**units, "long_name": a.key or a.name,
                 "kind": "categorical" if a.categorical else "numeric"}
        if a.key is None:
            attrs["variants"] = json.dumps([_plain(o) for o in a.overrides])
        vals = np.array(a.values, dtype=str if a.categorical else float)
        coords[a.name] = (a.name, vals, attrs)
    coords["instance"] = ("instance", np.arange(spec.instances), {"long_name": "instance index"})
    n_rows = plan.configs[0].spec.n
    rows = lambda m: m in met.ROW_METRIC_NAMES  # (..., instance, row): one value per task row
    if any(rows(m) for m in spec.metrics):
        coords["row"] = ("row", np.array(plan.configs[0].spec.axes, dtype=str),
                         {"long_name": "task row"})
    ds = xr.Dataset(coords=coords, attrs=_store_attrs(plan, fp))
    chunks = (1,) * len(spec.axes) + (min(plan.chunk, spec.instances),)
    store = store.absolute()
    tmp = store.parent / f".{store.name}.tmp-{os.getpid()}"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds.to_zarr(str(tmp), mode="w-", zarr_format=2, consolidated=False)
            group = zarr.open_group(str(tmp), mode="r+", zarr_format=2)
            for m in spec.metrics:
                if m in FLAG_METRICS:  # int8, fill -1: xarray reads "not computed" back as NaN
                    group.create_array(
                        m, shape=shape, chunks=chunks, dtype="int8", fill_value=-1,
                        attributes={"_ARRAY_DIMENSIONS": list(dims), **cf.flag_attrs(m),
                                    "long_name": m})
                else:
                    extra = (n_rows,) * rows(m)
                    group.create_array(
                        m, shape=shape + extra, chunks=chunks + extra, dtype="float32",
                        fill_value=np.nan,
                        attributes={"_ARRAY_DIMENSIONS": list(dims) + ["row"] * rows(m),
                                    "units": cf.udunits(met.UNITS[m]), "long_name": m})
            zarr.consolidate_metadata(str(tmp), zarr_format=2)
        (tmp / DONE_DIR).mkdir()
        if store.is_dir():
            store.rmdir()  # an empty directory (check_store): replace it
        os.rename(tmp, store)
        outputs._fsync_dir(store.parent)
    except BaseException:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
        raise


def repair_layout(store: pathlib.Path, plan: Plan | None = None) -> list[str]:
    """Put back lost metadata files from the consolidated copy (``.zmetadata``) or rebuild that
    copy from the files, recreate ``_done/``, and rewrite coordinates that no longer read back
    as the spec's. Returns what was repaired (empty: nothing was wrong)."""
    import zarr

    fixes = []
    meta = _consolidated(store)
    if meta is None:
        if (store / ".zattrs").exists() and (store / ".zgroup").exists():
            zarr.consolidate_metadata(str(store), zarr_format=2)
            fixes.append("rebuilt .zmetadata from the metadata files")
            meta = _consolidated(store)
        if meta is None:
            raise SweepError(f"--out {str(store)!r}: no Zarr metadata left to repair from; "
                             f"not a usable sweep store (choose another --out)")
    for key, content in meta.items():
        path = store / key
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(content, indent=4))
            fixes.append(f"restored {key}")
    if not (store / DONE_DIR).is_dir():
        (store / DONE_DIR).mkdir()
        fixes.append(f"recreated {DONE_DIR}/ (every chunk will be recomputed)")
    if plan is not None:
        group = _open_group(store, "r+")
        expected = {a.name: np.array(a.values, dtype=str if a.categorical else float)
                    for a in plan.spec.axes}
        expected["instance"] = np.arange(plan.spec.instances)
        for name, want in expected.items():
            try:
                ok = np.array_equal(np.asarray(group[name][...]).astype(want.dtype), want)
            except Exception:  # noqa: BLE001 - a damaged coordinate chunk reads as an error
                ok = False
            if not ok:
                group[name][...] = want
                fixes.append(f"rewrote coordinate {name}")
    return fixes


@dataclasses.dataclass
class Verification:
    """What :func:`verify_store` found: ``good`` chunks match their checksums; ``damaged`` maps
    a marked chunk to why it does not; ``missing`` chunks have no marker; ``layout`` lists
    metadata problems."""

    good: set
    damaged: dict
    missing: set
    layout: list

    @property
    def ok(self) -> bool:
        return not self.damaged and not self.layout

    def summary(self) -> str:
        n = len(self.good) + len(self.damaged) + len(self.missing)
        parts = [f"{len(self.good)}/{n} chunks verified"]
        if self.damaged:
            (c, b), why = sorted(self.damaged.items())[0]
            parts.append(f"{len(self.damaged)} damaged (e.g. cell {c} chunk {b}: {why})")
        if self.missing:
            parts.append(f"{len(self.missing)} not computed")
        if self.layout:
            parts.append("metadata: " + "; ".join(self.layout))
        return ", ".join(parts)


def _layout_problems(store: pathlib.Path, metrics: Sequence[str]) -> list[str]:
    problems = []
    meta = _consolidated(store)
    if meta is None:
        problems.append(".zmetadata missing or unreadable")
    else:
        problems += [f"{k} missing" for k in meta if not (store / k).exists()]
        problems += [f"array {m} not in the metadata" for m in metrics
                     if f"{m}/.zarray" not in meta]
    if not (store / DONE_DIR).is_dir():
        problems.append(f"{DONE_DIR}/ missing")
    return problems


def verify_store(store: str | os.PathLike, layout: Layout | None = None) -> Verification:
    """Re-read every marked chunk and compare it with the checksums of its completion marker.

    A truncated, corrupted or deleted chunk file, a deleted array, a marker without checksums
    (or unreadable) all count as damaged. Reads each metric once (falling back to one chunk at
    a time where the whole read fails, to name the damaged chunks)."""

    store = pathlib.Path(store)
    why = describe_husk(store)
    if why is not None:
        raise SweepError(f"STORE {str(store)!r}: {why}")
    attrs = _open_attrs(store)
    layout = Layout.from_attrs(attrs) if layout is None else layout
    problems = _layout_problems(store, layout.metrics)
    marked = {j for j in done_chunks(store) if j[0] < layout.n_cells
              and j[1] < layout.chunks_per_cell}
    allj = {(c, b) for c in range(layout.n_cells) for b in range(layout.chunks_per_cell)}
    damaged: dict = {}
    markers = {}
    for j in sorted(marked):
        body = _read_marker(store, *j)
        if body is None or not isinstance(body.get("digest"), dict):
            damaged[j] = "marker without checksums"
        else:
            markers[j] = body["digest"]
    try:
        group = _open_group(store, "r")
    except Exception as e:  # noqa: BLE001
        raise SweepError(f"STORE {str(store)!r}: Zarr metadata unreadable ({e})") from None
    for m in layout.metrics:
        try:
            arr = group[m]
        except Exception:  # noqa: BLE001 - a deleted array
            for j in markers:
                damaged.setdefault(j, f"array {m} missing")
            continue
        try:
            full = np.asarray(arr[...])
        except Exception:  # noqa: BLE001 - some chunk does not decode
            full = None
        for j, digest in markers.items():
            if j in damaged:
                continue
            region = layout.region(*j)
            try:
                v = full[region] if full is not None else np.asarray(arr[region])
            except Exception as e:  # noqa: BLE001
                damaged[j] = f"{m} unreadable ({type(e).__name__})"
                continue
            if digest.get(m) != chunk_digest(v):
                damaged[j] = f"{m} checksum mismatch"
    good = set(markers) - set(damaged)
    return Verification(good, damaged, allj - good - set(damaged), problems)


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
            following = dispatch_units(plan, calls[k + 1]) if k + 1 < len(calls) else None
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


def _free_mb(where: str = ".") -> float:
    import shutil

    return shutil.disk_usage(where).free / 2**20


def store_bytes(plan: Plan) -> int:
    """Upper bound of the store's size on disk (uncompressed float32 metrics)."""
    return plan.spec.n_cells * plan.spec.instances * len(plan.spec.metrics) * 4


def _check_disk(store: pathlib.Path, plan: Plan) -> None:
    import shutil

    anc = store.absolute()
    while not anc.exists():
        anc = anc.parent
    free = shutil.disk_usage(anc).free
    need = store_bytes(plan)
    if need > free:
        raise SweepError(
            f"sweep.instances = {plan.spec.instances}: the store needs up to {need / 2**20:.3g} MB "
            f"({plan.spec.n_cells} cells × {plan.spec.instances} instances × "
            f"{len(plan.spec.metrics)} metrics × 4 B), more than the {free / 2**20:.3g} MB free "
            f"at {str(anc)!r}")


def open_store(store: str | os.PathLike, verify: bool = False):
    """The store as an xarray Dataset (plain ``xarray.open_zarr``); with ``verify``, refuse a
    store that fails :func:`verify_store`."""
    import xarray as xr

    if verify:
        ver = verify_store(store)
        if not ver.ok:
            raise SweepError(f"STORE {str(store)!r} fails verification: {ver.summary()}")
    return xr.open_zarr(str(store))


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def calibrate(plan: Plan, steps: int = 50) -> tuple[float, float]:
    """(compile s, instance-steps/s) of the first group's program on one full call of
    ``steps`` steps: a short run of the real batch, to estimate a sweep's time."""
    from vacjax.sim import rollout

    setup = dataclasses.replace(plan.setups[0], n_steps=steps,
                                transient_steps=min(plan.setups[0].transient_steps, steps // 2))
    cells = [c for c in range(plan.spec.n_cells) if plan.group_of_cell[c] == 0]
    units = [(c, b) for c in cells for b in range(plan.chunks_per_cell)][: plan.n_devices * plan.units]
    params, inst = _call_inputs(plan, units)
    import jax

    fn = rollout.batched_run(setup, rollout.all_batched(params), rollout.all_batched(inst),
                              devices=plan.n_devices, metrics_only=True)
    t0 = time.perf_counter()
    jax.block_until_ready(fn(params, inst))
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(fn(params, inst))
    run = time.perf_counter() - t0
    rows = plan.n_devices * plan.call_batch
    return t_compile, rows * steps / max(run, 1e-9)


def describe(plan: Plan, calibrate: bool = False) -> str:
    spec = plan.spec
    cfg = plan.configs[0]
    n_inst = spec.n_cells * spec.instances
    steps = sum(plan.setups[plan.group_of_cell[c]].n_steps for c in range(spec.n_cells))
    inst_steps = steps * spec.instances
    rate = RATE_HINT.get(cfg["sim.model"], 1e5)
    bpi = bytes_per_instance(plan.setups[0], cfg)
    lines = [
        f"sweep {spec.name}: {spec.n_cells} cells × {spec.instances} instances = {n_inst} "
        f"instances (scenario {spec.scenario}, model {cfg['sim.model']}, seed {spec.seed})",
        "axes (C order; cell = flat index):",
    ]
    for a in spec.axes:
        vals = ", ".join(str(v) for v in a.values)
        lines.append(f"  {a.name:28s} ({len(a.values)}): {vals}")
    lines.append(f"programs: {len(plan.setups)} distinct Setup(s), one compile each")
    for i, s in enumerate(plan.setups):
        n = int(np.sum(plan.group_of_cell == i))
        lines.append(f"  [{i}] {n} cells: surface={s.surface} gain={s.gain} bound={s.bound} "
                     f"switching={s.switching} afc={s.afc} noisy={s.noisy} "
                     f"{s.n_steps} steps of {s.dt} s")
    n_calls = len(plan.calls(plan.jobs()))
    lines += [
        f"chunk: {plan.chunk} instances (the unit of storage and resume); "
        f"{plan.chunks_per_cell} chunk(s) per cell, {spec.n_cells * plan.chunks_per_cell} in all",
        f"calls: {n_calls}, each {plan.units} chunk(s) = {plan.call_batch} instances per device "
        f"on {plan.n_devices} device(s), spanning the cells of one program",
        f"memory: ≈ {bpi / 1024:.0f} kB per instance in flight → ≈ "
        f"{bpi * plan.call_batch / 2**20:.0f} MB per device and call (+ ~0.8 GB runtime) of "
        f"≈ {available_memory_mb(fraction=1.0):.0f} MB available",
        f"store: ≤ {store_bytes(plan) / 2**20:.1f} MB on disk (uncompressed float32)",
        *([f"WARNING: the store may not fit the {_free_mb():.0f} MB free here"]
          if store_bytes(plan) / 2**20 > _free_mb() else []),
    ]
    if calibrate:
        t_c, measured = globals()["calibrate"](plan)
        lines.append(
            f"time: {inst_steps:.3g} instance-steps ≈ {inst_steps / measured:.1f} s at "
            f"{measured:.3g} instance-steps/s (measured: one call of 50 steps on this device) + "
            f"≈ {t_c * len(plan.setups):.0f} s compile ({t_c:.1f} s measured for one program)")
    else:
        lines.append(
            f"time: {inst_steps:.3g} instance-steps ≈ {inst_steps / rate:.0f} s at {rate:.2g} "
            f"instance-steps/s (2-core CPU hint) + ≈ {COMPILE_HINT_S * len(plan.setups):.0f} s "
            f"compile")
    return "\n".join(lines)


def _select_cells(spec: Spec, cells: str | None, where: Sequence[str]) -> list[int] | None:
    out = None
    if cells:
        try:
            out = [int(c) for c in cells.split(",") if c.strip()]
        except ValueError:
            raise SweepError(f"--cells {cells!r}: expected comma-separated cell indices") from None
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


def spec_of_store(store: str | os.PathLike) -> Spec:
    """The spec a store was made from (from its attributes)."""
    store = pathlib.Path(store)
    why = describe_husk(store)
    if why is not None:
        raise SweepError(f"STORE {str(store)!r}: {why}")
    attrs = _open_attrs(store)
    spec = Spec.from_resolved(json.loads(attrs["spec_json"]), attrs.get("description", ""),
                              attrs.get("spec_toml", ""), chunk=int(attrs["chunk"]))
    if spec.spec_hash() != attrs["spec_hash"] and spec.legacy_spec_hash() != attrs["spec_hash"]:
        raise SweepError(f"STORE {str(store)!r}: its spec_json does not reproduce its spec_hash "
                         f"{attrs['spec_hash']}; the attributes are damaged")
    return spec


def main_verify(args) -> int:
    store = pathlib.Path(args.store)
    ver = verify_store(store)
    print(f"{store}: {ver.summary()}")
    if args.repair and (not ver.ok or ver.missing):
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


def main(args) -> int:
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
