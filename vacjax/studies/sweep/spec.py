"""The sweep spec: the ``[sweep]`` table as schema fields, grid axes (a config key's values or
labelled variants), a TOML spec read and validated with every cell's config, and the cells' flat
index, overrides and resolved configs. :class:`SweepError` is the error of every sweep module."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
from typing import Any, Mapping, Sequence

import numpy as np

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
    "trace_options": Field(
        "str", "auto", "cells that differ only in the law options (mode, surface, gain, bound, "
        "switching, afc, filter) share one program, those options traced per row — on: "
        "always, off: never, auto: on a GPU (fewer compiles, fuller batches; a CPU keeps "
        "one program per option set and its bits)", choices=("auto", "on", "off")),
    "description": Field("str", "", "free text stored with the results"),
    "name": Field("str", None, "study name (default: the spec file's stem)", optional=True),
}
SWEEP_KEYS = tuple(SWEEP_FIELDS)


class SweepError(ConfigError):
    """A sweep spec or store is unusable (subclass of ConfigError: the CLI prints it cleanly)."""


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
    trace_options: str = "auto"  # auto | on | off (SWEEP_FIELDS)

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
            # set explicitly only: "auto" follows the device, which the store records
            **({"trace_options": self.trace_options} if self.trace_options != "auto" else {}),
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
                   random=dict(d["random"]), axes=axes, source=source,
                   trace_options=d.get("trace_options", "auto"))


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


# Names a store already uses for its own dimensions, variables and files: an axis of that name
# would overwrite one of them (or leave an unreadable store).
STORE_NAMES = frozenset({"instance", "row", "_done", "_finished"})


def check_axis_name(name: str) -> None:
    """Refuse an axis name the store cannot hold as a dimension of its own: a metric or store
    variable, a hidden or internal name (``.zattrs``, ``_done``), a path (``a/b``, ``..``)."""
    where = f"axes.{name}" if name.isprintable() else f"axes.{name!r}"
    reserved = STORE_NAMES | set(met.METRIC_NAMES) | set(met.ROW_METRIC_NAMES)
    if name in reserved:
        raise SweepError(f"{where}: {name!r} is a name the store uses for its own data "
                         f"(instance, row, the metrics, _done); expected another axis name")
    if (not name or name.startswith((".", "_")) or any(c in name for c in "/\\")
            or not name.isprintable()):
        raise SweepError(f"{where}: {name!r} cannot name a store dimension; expected a name "
                         f"without '/' or a backslash, not starting with '.' or '_'")


def axis_keys(axis: "Axis") -> set[str]:
    """The configuration keys an axis sets (its key, or every key of its variants)."""
    return {k for o in axis.overrides for k in o}


def _check_axis_conflicts(axes: Sequence["Axis"], set_keys: Sequence[str]) -> None:
    """Two axes that set one key would label cells with values they did not run at (the later
    axis wins), as would an axis whose key a ``--set`` also sets: refused."""
    for i, a in enumerate(axes):
        for b in axes[i + 1:]:
            both = sorted(axis_keys(a) & axis_keys(b))
            if both:
                raise SweepError(
                    f"axes.{b.name}: sets {both[0]!r}, which axis {a.name!r} also sets; each key "
                    f"may be swept by one axis only (merge them into one variant axis)")
        for k in set_keys:
            if k in axis_keys(a):
                raise SweepError(
                    f"--set {k}=...: axis {a.name!r} sweeps {k!r}; expected a --set of a key "
                    f"no axis sets (change the axis in the spec instead)")


def _parse_axis(name: str, values: Any) -> Axis:
    """One ``[axes]`` entry → :class:`Axis` (values of each cell checked later, when every
    cell's config is resolved)."""
    where = f"axes.{name}"
    check_axis_name(name)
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
    set_keys = []
    for text in overrides:
        k, v = config_lib.parse_override(text)
        base[k] = v
        set_keys.append(k)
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
    _check_axis_conflicts(axes, set_keys)
    spec = Spec(
        name=str(sw["name"] or name), description=sw["description"],
        scenario=scenario, instances=instances, seed=seed, chunk=chunk, metrics=metrics,
        config=base, random=dist, axes=axes, source=source, trace_options=sw["trace_options"],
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
    try:
        text, tree = schema.read_toml(path, "sweep spec")
    except SweepError:
        raise
    except ConfigError as e:
        raise SweepError(str(e)) from None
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
