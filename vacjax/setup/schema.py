"""Typed fields of every TOML table vacjax reads, and the one validator that checks them.

A :class:`Field` says what a key holds (kind, bounds, choices, length), its default, its units and
what it means. :func:`check` validates one value, :func:`check_table` a whole table (unknown keys
get a ``difflib`` "did you mean" hint). The flat configuration (:mod:`vacjax.setup.config`), the
``[random]`` table (:mod:`vacjax.setup.randomize`), force-profile parameters
(:mod:`vacjax.sim.forces`), tuning's ``[train]``/``[objective]``/``[heldout]`` and sweep's
``[sweep]``/``[axes]`` all declare their keys as fields, so every error reads the same way —
``key = value: expected …`` — and ``vacjax config`` and ``docs/config.md`` list them from here.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from typing import Any, Iterable, Mapping, NamedTuple

from vacjax.errors import ConfigError  # noqa: F401  (re-exported)

KINDS = ("int", "float", "bool", "str", "floats", "ints", "strs", "range", "axis", "table")



class Train(NamedTuple):
    """A key's trainable range: the :class:`vacjax.types.Params` field it sets, its default
    bounds ``lo``..``hi`` in the key's units, and when it has an effect (``uses``: ``always``,
    ``afc``, ``lowpass``, ``psmf`` or ``key_suffix=choice`` such as ``gain=reachability``)."""

    param: str
    lo: float
    hi: float
    uses: str


@dataclasses.dataclass(frozen=True)
class Field:
    """One key of a table.

    ``kind``: ``int`` | ``float`` | ``bool`` | ``str`` | ``floats`` (list of numbers) | ``ints``
    (list of integers) | ``strs`` (list of strings) | ``range`` (``[low, high]``) | ``axis``
    (per-axis vector or scalar, resolved by the config) | ``table``. Numeric bounds (``min``/
    ``max`` inclusive, ``gt``/``lt`` exclusive) apply to a number and to each entry of a list.
    ``optional``: the key may be absent/None (no default value). ``units`` are human-readable
    (``m/s²``); :func:`vacjax.cf.udunits` turns them into UDUNITS text for data files.
    ``label``: the name a paper gives the quantity (figures and tables; empty: the doc's first
    clause); ``reading``: (unit, scale) people read it in, where not ``units`` (``("mm/s",
    1e3)``); ``train``: its trainable range (:class:`Train`), None where it is not trainable.
    Every number is declared here once: the schema, units, labels, trainables and docs/config.md
    are derived from these fields."""

    kind: str
    default: Any
    doc: str
    choices: tuple[str, ...] | None = None
    min: float | None = None
    gt: float | None = None
    max: float | None = None
    lt: float | None = None
    units: str = ""
    length: int | None = None
    min_len: int = 0
    max_len: int | None = None
    monotone: bool = False
    optional: bool = False
    label: str = ""
    reading: tuple[str, float] | None = None
    train: Train | None = None

    def __post_init__(self):
        if self.kind not in KINDS:  # a schema bug, not user input
            raise AssertionError(f"unknown field kind {self.kind!r}")

    def expectation(self) -> str:
        """What a valid value looks like, in words (the tail of an error message)."""
        if self.kind == "bool":
            return "true or false"
        if self.kind == "str":
            return f"one of {list(self.choices)}" if self.choices else "a string"
        if self.kind == "table":
            return "a table"
        if self.kind in ("int", "float", "axis"):
            return (("an integer" if self.kind == "int" else "a number") + self._bounds())
        if self.kind == "range":
            return "[low, high] with low <= high" + self._bounds(" each")
        what = {"floats": "finite numbers", "ints": "integers", "strs": "strings"}[self.kind]
        if self.length is not None:
            n = f"{self.length} "
        elif self.max_len is not None:
            n = f"{self.min_len}–{self.max_len} "
        else:
            n = ""
        text = f"a list of {n}{what}"
        if self.choices:
            text += f" from {list(self.choices)}"
        text += self._bounds(" each")
        return text + (", non-decreasing" if self.monotone else "")

    def _bounds(self, prefix: str = "") -> str:
        parts = [f"> {self.gt}" if self.gt is not None else None,
                 f">= {self.min}" if self.min is not None else None,
                 f"< {self.lt}" if self.lt is not None else None,
                 f"<= {self.max}" if self.max is not None else None]
        parts = [p for p in parts if p]
        return f"{prefix} {' and '.join(parts)}" if parts else ""

    def describe_default(self) -> str:
        """The default as TOML-ish text for listings."""
        d = self.default
        if d is None:
            return "(none)"
        if isinstance(d, bool):
            return "true" if d else "false"
        if isinstance(d, str):
            return f'"{d}"'
        if isinstance(d, (list, tuple)):
            return "[" + ", ".join(f"{x:g}" if isinstance(x, float) else str(x) for x in d) + "]"
        if isinstance(d, Mapping):
            return "{}" if not d else str(dict(d))
        if isinstance(d, float):
            return f"{d:g}"
        return str(d)


def _fail(key: str, value: Any, expected: str) -> ConfigError:
    return ConfigError(f"{key} = {value!r}: expected {expected}", key=key, value=value,
                       expected=expected)


def _is_number(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and hasattr(v, "real")


def number(key: str, value: Any, field: Field, integer: bool = False) -> float | int:
    """A finite number within the field's bounds (``int`` when ``integer``)."""
    if not isinstance(value, (bool, int, float)) and getattr(value, "shape", None) == ():
        value = value.item()  # a numpy scalar or 0-d numpy/JAX array
    if not _is_number(value):
        raise _fail(key, value, "an integer" if integer else "a number")
    if integer and not float(value).is_integer():
        raise _fail(key, value, "an integer")
    if not math.isfinite(float(value)):
        raise _fail(key, value, "a finite number")
    checks = ((field.gt, ">", lambda b: value > b), (field.min, ">=", lambda b: value >= b),
              (field.lt, "<", lambda b: value < b), (field.max, "<=", lambda b: value <= b))
    for bound, op, ok in checks:
        if bound is not None and not ok(bound):
            raise _fail(key, value, f"a value {op} {bound}")
    return int(value) if integer else float(value)


def check(key: str, value: Any, field: Field) -> Any:
    """Validate ``value`` of ``key`` against ``field``; returns it normalised (floats as float,
    lists as tuples). Raises :class:`ConfigError` naming the key, the value and the expectation.
    ``axis`` fields are checked as a scalar or a list of numbers here; their length per model is
    the config's business."""
    if value is None and field.optional:
        return None
    kind = field.kind
    if kind == "int":
        return number(key, value, field, integer=True)
    if kind == "float":
        return number(key, value, field)
    if kind == "bool":
        if not isinstance(value, bool):
            raise _fail(key, value, "true or false")
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise _fail(key, value, "a string")
        if field.choices is not None and value not in field.choices:
            raise _fail(key, value, f"one of {list(field.choices)}")
        return value
    if kind == "table":
        if not isinstance(value, Mapping):
            raise _fail(key, value, "a table")
        return dict(value)
    if kind == "axis":
        if isinstance(value, (list, tuple)):
            return tuple(number(f"{key}[{i}]", v, field) for i, v in enumerate(value))
        return number(key, value, field)
    if kind == "range":
        if not isinstance(value, (list, tuple)) or len(value) != 2:
            raise _fail(key, value, "[low, high]")
        lo, hi = (number(f"{key}[{i}]", v, field) for i, v in enumerate(value))
        if hi < lo:
            raise _fail(key, value, "low <= high")
        return (lo, hi)
    # lists
    if hasattr(value, "tolist") and getattr(value, "ndim", 0) == 1:
        value = value.tolist()  # a 1-d numpy or JAX array
    if not isinstance(value, (list, tuple)):
        raise _fail(key, value, field.expectation())
    n = len(value)
    if (field.length is not None and n != field.length) or n < field.min_len or (
            field.max_len is not None and n > field.max_len):
        raise _fail(key, value, field.expectation())
    if kind == "strs":
        for v in value:
            if not isinstance(v, str) or (field.choices is not None and v not in field.choices):
                raise _fail(key, value, field.expectation())
        return tuple(value)
    try:
        out = tuple(number(f"{key}[{i}]", v, field, integer=kind == "ints")
                    for i, v in enumerate(value))
    except ConfigError as e:
        if field.monotone or field.length is not None or kind == "ints":
            raise _fail(key, value, field.expectation()) from None
        raise e from None
    if field.monotone and any(b < a for a, b in zip(out, out[1:])):
        raise _fail(key, value, field.expectation())
    return out


def suggest(key: str, known: Iterable[str], docs: Mapping[str, Any] | None = None) -> str:
    """``; did you mean 'a' or 'b'?`` for an unknown key (``""`` when nothing is close). A key
    that differs only in case comes first; matches on the last dotted component count too, so
    ``controller.lambda`` finds both ``controller.Lambda`` and ``controller.lam``."""
    known = list(known)
    lower = {k.lower(): k for k in known}
    found = [lower[key.lower()]] if key.lower() in lower and lower[key.lower()] != key else []
    section, _, tail = key.rpartition(".")
    # Compare the last component within the same section ("controller.gian" → "gain"), so the
    # shared "controller." prefix does not make every key of the section look close; a key's
    # ``_rot`` twin is implied by the key itself and is offered only for a ``_rot`` query.
    same = {k.rpartition(".")[2]: k for k in known if k.rpartition(".")[0] == section
            and (k.endswith("_rot") == tail.endswith("_rot"))}
    found += [same[t] for t in difflib.get_close_matches(tail, list(same), n=2, cutoff=0.6)]
    if not found:
        found += difflib.get_close_matches(key, known, n=2, cutoff=0.8)
    seen: list[str] = []
    for k in found:
        if k not in seen and k != key:
            seen.append(k)
    seen = seen[:3]
    if not seen:
        return ""

    def name(k):
        doc = getattr(docs.get(k), "doc", docs.get(k)) if docs else None
        return f"{k!r} ({_short(doc)})" if isinstance(doc, str) and doc else repr(k)

    return "; did you mean " + " or ".join(name(k) for k in seen) + "?"


def _short(doc: str, n: int = 48) -> str:
    doc = doc.split(";")[0].split(" (")[0]
    return doc if len(doc) <= n else doc[: n - 1] + "…"


def unknown_key(where: str, value: Any, known: Iterable[str], what: str = "key",
                docs: Mapping[str, Any] | None = None, listing: bool | str = True,
                key: str | None = None) -> ConfigError:
    """The error for a key a table does not have: ``where = value: unknown <what>; did you
    mean …?`` and, with ``listing``, the known keys (or ``listing`` itself when a string)."""
    known = list(known)
    hint = suggest(key if key is not None else where.rsplit(".", 1)[-1], known, docs)
    if isinstance(listing, str):
        tail = listing
    else:
        tail = f" (expected one of {sorted(known)})" if listing and known else ""
    return ConfigError(f"{where} = {value!r}: unknown {what}{hint}{tail}", key=where, value=value,
                       expected=f"one of {sorted(known)}")


def check_table(name: str, table: Any, fields: Mapping[str, Field], *, what: str = "key",
                fill_defaults: bool = True) -> dict[str, Any]:
    """Validate a whole table: a mapping whose keys are ``fields``; returns the checked values
    (with the fields' defaults for missing keys when ``fill_defaults``). Messages name
    ``name.key``."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"[{name}] = {table!r}: expected a table", key=name, value=table,
                          expected="a table")
    out = {k: f.default for k, f in fields.items()} if fill_defaults else {}
    for k, v in table.items():
        where = f"{name}.{k}" if name else str(k)
        if k not in fields:
            raise unknown_key(where, v, fields, what=what, docs=fields, key=k)
        out[k] = check(where, v, fields[k])
    return out


# A TOML input larger than this is not a hand-written configuration or spec (refused before it
# is read whole).
TOML_MAX_BYTES = 16 * 2**20


def read_toml(path: Any, key: str) -> tuple[str, dict[str, Any]]:
    """``(text, parsed table)`` of a TOML file named by ``key`` (``--config``, ``sweep spec``
    …): refused with one line if it is missing, a directory, larger than
    :data:`TOML_MAX_BYTES`, not UTF-8 text (a binary file) or not valid TOML."""
    import os
    import pathlib
    import tomllib

    p = pathlib.Path(path)
    shown = repr(str(p))
    if not p.exists():
        raise ConfigError(f"{key} {shown}: file not found", key=key, value=str(p),
                          expected="an existing TOML file")
    if not p.is_file():
        raise ConfigError(f"{key} {shown}: is a directory or not a regular file; expected a "
                          f"TOML file", key=key, value=str(p), expected="a TOML file")
    if not os.access(p, os.R_OK):
        raise ConfigError(f"{key} {shown}: not readable by this user; expected a readable "
                          f"TOML file", key=key, value=str(p), expected="a readable TOML file")
    size = p.stat().st_size
    if size > TOML_MAX_BYTES:
        raise ConfigError(f"{key} {shown}: {size / 2**20:.3g} MB; expected a TOML file of at "
                          f"most {TOML_MAX_BYTES / 2**20:.0f} MB", key=key, value=str(p),
                          expected="a small TOML file")
    data = p.read_bytes()
    try:
        text = data.decode("utf-8")
        if "\0" in text:
            raise UnicodeDecodeError("utf-8", data, text.index("\0"), text.index("\0") + 1,
                                     "NUL byte")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{key} {shown}: not UTF-8 text (byte {e.start}); expected a TOML "
                          f"file, not a binary one", key=key, value=str(p),
                          expected="a TOML text file") from None
    try:
        return text, tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{key} {shown}: not valid TOML ({e})", key=key, value=str(p),
                          expected="valid TOML") from None


def table_markdown(fields: Mapping[str, Field], prefix: str = "") -> list[str]:
    """Markdown table rows (key, default, units, meaning) of a table's fields."""
    rows = ["| key | default | units | meaning |", "|---|---|---|---|"]
    for k, f in fields.items():
        doc = f.doc.replace("|", "\\|")
        extra = ""
        if f.choices and f.kind == "str":
            extra = " One of " + ", ".join(f"`{c}`" for c in f.choices) + "."
        if f.train is not None:
            extra += f" Trainable in [{f.train.lo:g}, {f.train.hi:g}]."
        default = f.describe_default().replace("|", "\\|")
        rows.append(f"| `{prefix}{k}` | `{default}` | {f.units or ''} | {doc}.{extra} |"
                    .replace("..", "."))
    return rows
