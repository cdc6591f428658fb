"""``vacjax config`` and ``vacjax metrics``: the reference of every configuration key, spec table
and metric, printed from the schema the code validates with, and rendered as docs/config.md.
"""

from __future__ import annotations

import pathlib
import sys
import textwrap
from typing import Mapping

from vacjax.setup.schema import ConfigError, Field

DOC_PAGE = pathlib.Path(__file__).resolve().parent.parent / "docs" / "config.md"
WIDTH = 100


def tables() -> dict[str, tuple[str, Mapping[str, Field]]]:
    """Every TOML table vacjax reads: name → (what it is, its fields); ``""`` is the flat
    configuration."""
    from vacjax.setup import config as config_lib
    from vacjax.setup import randomize
    from vacjax.setup import profiles
    from vacjax.studies import certify, sweep, tune

    out: dict[str, tuple[str, Mapping[str, Field]]] = {
        "": ("configuration (scenario → --config TOML → --set key=value; the [config] table of "
             "sweep and tune specs)", config_lib.SCHEMA),
        "random": ("per-instance distributions (the [random] table of sweep and tune specs)",
                   randomize.FIELDS),
        "sweep": ("the [sweep] table of a sweep spec", sweep.SWEEP_FIELDS),
        "train": ("the [train] table of a tuning spec", tune.TRAIN_FIELDS),
        "objective": ("the [objective] table of a tuning spec (loss weights)",
                      tune.OBJECTIVE_FIELDS),
        "heldout": ("the [heldout] table of a tuning spec", tune.HELDOUT_FIELDS),
        "tune": ("the [tune] table of a tuning spec (risk measure and constraints)",
                 tune.TUNE_FIELDS),
        "evaluation": ("the [evaluation] table of a tuning spec (held-out distributions)",
                       tune.EVALUATION_FIELDS),
        "certify": ("the [certify] table of a certificate spec", certify.CERTIFY_FIELDS),
        "failure": ("the [failure] table of a certificate spec (failure modes)",
                    certify.FAILURE_FIELDS),
    }
    for name, fields in profiles.PROFILE_FIELDS.items():
        if fields:
            out[f"force.params@{name}"] = (
                f"force.params of profile {name!r}: {profiles.PROFILES[name]}", fields)
    return out


def _qualified(table: str, key: str) -> str:
    if not table:
        return key
    if table.startswith("force.params@"):
        return f"force.params.{key}"
    return f"{table}.{key}"


def lookup(name: str) -> list[tuple[str, str, Field]]:
    """(table, qualified key, field) of every key called ``name`` (``controller.K``,
    ``random.model_error``, ``train.lr``, ``force.params.t0`` — one per profile that has it)."""
    hits = []
    for table, (_, fields) in tables().items():
        for key, f in fields.items():
            if _qualified(table, key) == name:
                hits.append((table, name, f))
    return hits


def _kind_text(f: Field) -> str:
    return f.expectation() if f.kind != "axis" else (
        "a number per task axis, or a scalar for the translational axes" + f._bounds())


def describe_key(name: str) -> str:
    hits = lookup(name)
    if not hits:
        from vacjax.setup import schema

        every = [_qualified(t, k) for t, (_, fs) in tables().items() for k in fs]
        raise ConfigError(f"{name!r}: not a configuration or spec key"
                          f"{schema.suggest(name, every)} (`vacjax config --list` shows every "
                          f"key)", key=name)
    lines = []
    for table, key, f in hits:
        where = "configuration" if not table else (
            f"[{table}]" if "@" not in table else f"profile {table.split('@')[1]!r}")
        lines += [f"{key}  ({where})", f"  meaning:  {f.doc}",
                  f"  default:  {f.describe_default()}", f"  units:    {f.units or '—'}",
                  f"  expects:  {_kind_text(f)}"]
        if f.kind == "axis":
            lines.append(f"  rotational rows: {key}_rot")
        if f.label:
            lines.append(f"  label:    {f.label}"
                         + (f" [{f.reading[0]}]" if f.reading else ""))
        if f.train is not None:
            lines.append(f"  tunable:  [{f.train.lo:g}, {f.train.hi:g}] {f.units} "
                         f"(vacjax tune; in effect with {f.train.uses})")
    return "\n".join(lines)


def listing(width: int = WIDTH) -> str:
    """Every key of every table: key, default, units, meaning (wrapped to ``width``)."""
    out = []
    for table, (what, fields) in tables().items():
        title = f"# {what}" if not table else f"# [{table.split('@')[0]}] — {what}"
        out += ([""] if table else []) + textwrap.wrap(title, width, subsequent_indent="#   ")
        kw = max(len(_qualified(table, k)) for k in fields) + 2
        dw, uw = 16, 11
        for key, f in fields.items():
            default = f.describe_default()
            if len(default) > dw - 1:
                default = default[: dw - 2] + "…"
            head = (f"{_qualified(table, key):<{kw}}{default:<{dw}}"
                    f"{(f.units or '')[:uw - 1]:<{uw}}")
            doc = f.doc + (f" ({', '.join(f.choices)})" if f.choices and f.kind == "str" else "")
            wrapped = textwrap.wrap(doc, max(width - len(head), 30)) or [""]
            out.append(head + wrapped[0])
            out += [" " * len(head) + w for w in wrapped[1:]]
    return "\n".join(out)


def metrics_listing(width: int = WIDTH) -> str:
    from vacjax.sim import metrics as met
    from vacjax.studies import labels

    out = [f"{'metric':<29}{'units':<8}{'shown as':<10}meaning"]
    for name in met.METRIC_NAMES:
        lab = labels.metric(name)
        head = f"{name:<29}{met.UNITS[name]:<8}{lab.shown_units or '—':<10}"
        wrapped = textwrap.wrap(f"{lab.text}: {lab.doc}", max(width - len(head), 30))
        out.append(head + wrapped[0])
        out += [" " * len(head) + w for w in wrapped[1:]]
    return "\n".join(out)


def markdown() -> str:
    """docs/config.md: every table's keys and every metric, from the schema."""
    from vacjax.setup import schema
    from vacjax.sim import metrics as met
    from vacjax.studies import labels

    lines = [
        "# Configuration and metrics reference",
        "",
        "<!-- Generated from the code by `python -m vacjax config --markdown > docs/config.md`;",
        "     tests/test_docs.py fails when this page is stale. Do not edit by hand. -->",
        "",
        "Every key below is validated at load time: a bad value fails with the key, the value and",
        "what was expected, and an unknown key gets a \"did you mean\" suggestion.",
        "Per-axis keys take one value per task axis of the model, or a scalar that sets the",
        "translational axes (the rotational rows then take `<key>_rot`).",
        "",
    ]
    for table, (what, fields) in tables().items():
        title = "Configuration keys" if not table else (
            f"`[{table}]`" if "@" not in table else f"`force.params` of `{table.split('@')[1]}`")
        lines += [f"## {title}", "", what[0].upper() + what[1:] + ".", ""]
        prefix = "" if not table else ("force.params." if "@" in table else f"{table}.")
        lines += schema.table_markdown(fields, prefix)
        lines.append("")
    lines += ["## Metrics", "",
              "Per instance, stored in SI units (summary.json, sweep stores); figures and tables "
              "show them in the reading unit.", "",
              "| metric | units | shown as | meaning |", "|---|---|---|---|"]
    for name in met.METRIC_NAMES:
        lab = labels.metric(name)
        lines.append(f"| `{name}` | {met.UNITS[name]} | {lab.shown_units or ''} | "
                     f"{lab.text}: {lab.doc} |".replace("||", "|"))
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def register(sub) -> None:
    p = sub.add_parser("config", help="every configuration and spec key: default, units, meaning")
    g = p.add_mutually_exclusive_group()
    g.add_argument("key", nargs="?", default=None,
                   help="one key (controller.lam, random.model_error, train.lr, …)")
    g.add_argument("--list", action="store_true", help="every key of every table (the default)")
    g.add_argument("--markdown", action="store_true", help="the docs/config.md page")
    p.set_defaults(func=main_config)
    m = sub.add_parser("metrics", help="every per-instance metric with its units")
    m.set_defaults(func=main_metrics)


def main_config(args) -> int:
    if args.markdown:
        sys.stdout.write(markdown())
    elif args.key:
        print(describe_key(args.key))
    else:
        print(listing())
    return 0


def main_metrics(args) -> int:
    print(metrics_listing())
    return 0


__all__ = ["ConfigError", "describe_key", "listing", "markdown", "metrics_listing", "tables"]
