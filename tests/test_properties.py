"""Property-based hardening (hypothesis): generated configurations, sweep-spec fragments, force
files, comparison labels and CLI argument lists. For each, the command either succeeds with
finite outputs or exits 2 with one line and no traceback, and nothing is written outside its
output directory or left half-written.

The default run generates a few hundred examples on paths that fail before any tracing (fast);
``-m slow`` runs ten times as many."""

from __future__ import annotations

import contextlib
import io
import math
import os
import pathlib
import tempfile

import numpy as np
import pytest
from hypothesis import HealthCheck, find, given, settings, strategies as st

from vacjax import cli, outputs
from vacjax.errors import ConfigError
from vacjax.setup import config as config_lib

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _settings(n: int):
    return settings(max_examples=n, deadline=None, database=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much])


def run_cli(argv: list[str]) -> tuple[int, str]:
    """``vacjax --no-cache ARGV`` in-process: (exit code, stderr)."""
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            rc = cli.main(["--no-cache", *argv])
        except SystemExit as e:  # argparse
            rc = int(e.code or 0)
    return rc, err.getvalue()


def assert_clean_refusal(rc: int, err: str) -> None:
    assert rc == 2, (rc, err)
    assert "Traceback" not in err, err
    lines = [l for l in err.strip().splitlines() if l]
    assert len(lines) == 1, err


def tree(root: pathlib.Path) -> dict[str, bytes | None]:
    out = {}
    for dirpath, dirs, files in os.walk(root):
        for d in dirs:
            out[os.path.relpath(os.path.join(dirpath, d), root)] = None
        for f in files:
            p = pathlib.Path(dirpath, f)
            out[os.path.relpath(p, root)] = p.read_bytes() if not p.is_symlink() else b"->"
    return out


# --- names made from labels ----------------------------------------------------------------------

# text a user might write as a label: path pieces included
LABEL = st.one_of(
    st.lists(st.sampled_from(list("ab-_./~ \\") + ["..", "/tmp/"]), max_size=8).map("".join),
    st.lists(st.sampled_from(["..", ".", "a", "b", "", "/", "x.zarr"]), max_size=5).map("/".join),
    st.text(max_size=8),
)


OUT = pathlib.Path(tempfile.gettempdir()) / "vacjax-properties" / "out"  # need not exist


def _escapes(label: str) -> bool:
    """Whether ``child(out, label)`` lands outside ``out`` (instead of being refused)."""
    try:
        path = outputs.child(OUT, label, "label", ".zarr")
    except ConfigError:
        return False
    real, top = os.path.realpath(path), os.path.realpath(OUT)
    return not real.startswith(top + os.sep)


@given(LABEL)
@_settings(100)
def test_a_name_from_a_label_is_refused_or_stays_inside(label):
    assert not _escapes(label), label


def test_the_property_finds_path_traversal_when_sanitising_is_off(monkeypatch):
    monkeypatch.setattr(outputs, "SANITISE_NAMES", False)
    found = find(LABEL, _escapes, settings=settings(max_examples=500, database=None,
                                                    derandomize=True))
    assert ".." in found or found.startswith("/"), found
    # and the relative kind, ../ (the escaped_law case)
    up = find(LABEL, lambda l: not l.startswith("/") and _escapes(l),
              settings=settings(max_examples=2000, database=None, derandomize=True))
    assert ".." in up, up
    print(f"\nwith the sanitising off, hypothesis found the labels {found!r} and {up!r}")


COMPARE = '''
[sweep]
scenario = "paper-fig5-proposed"
instances = 2
metrics = ["vel_rmse", "chatter_tv", "diverged"]
[config]
sim.duration = 0.05
metrics.transient = 0.01
[axes]
"plant.mass_error_scale" = [0.0, 1.0]
"controller.phi" = [0.02, 0.05]
[compare]
baseline = "smc"
bootstrap = 500
[[compare.law]]
label = "smc"
"controller.law" = "smc"
[[compare.law]]
label = {label}
"controller.law" = "admittance-ct"
'''


def _compare_writes_only_inside(label: str) -> None:
    """``vacjax compare`` with a generated law label: refused with one line, or every file it
    writes (stores, figures, report) lands inside --out. The runs themselves are replaced by
    writers of a placeholder at the path compare chose (the paths, not the physics, are under
    test), so no example traces."""
    import json

    from vacjax.studies import compare, heatmap, sweep

    def fake_run(spec, store, **kw):
        pathlib.Path(store).mkdir(parents=True, exist_ok=True)
        (pathlib.Path(store) / ".zgroup").write_text("{}")
        return {}

    def fake_heatmap(store, out, **kw):
        outputs.atomic_write_bytes(out, b"png")
        return pathlib.Path(out)

    with tempfile.TemporaryDirectory() as d, pytest.MonkeyPatch.context() as mp:
        root = pathlib.Path(d)
        (root / "work").mkdir()
        spec = root / "work" / "cmp.toml"
        spec.write_text(COMPARE.replace("{label}", json.dumps(label)))
        mp.setattr(sweep, "run_sweep", fake_run)
        mp.setattr(heatmap, "heatmap", lambda store, **kw: fake_heatmap(store, **kw))
        mp.setattr(compare, "report", lambda *a, **k: "report")
        before = tree(root)
        out = root / "work" / "out"
        rc, err = run_cli(["compare", str(spec), "--out", str(out), "--no-progress"])
        after = tree(root)
        new = {k for k in after if k not in before or after[k] != before[k]}
        if rc == 0:
            assert all(k.startswith(os.path.join("work", "out")) for k in new), (label, new)
            assert (out / "REPORT.md").read_text() == "report"
        else:
            assert_clean_refusal(rc, err)
            assert not new, (label, new)


@given(LABEL)
@_settings(25)
def test_compare_labels(label):
    _compare_writes_only_inside(label)


@pytest.mark.slow
@given(LABEL)
@_settings(400)
def test_compare_labels_more(label):
    _compare_writes_only_inside(label)


# --- configurations --------------------------------------------------------------------------

NUMERIC = [k for k, f in config_lib.SCHEMA.items() if f.kind in ("int", "float")]
VALUE = st.one_of(st.integers(-10**12, 10**12), st.floats(allow_nan=True, allow_infinity=True),
                  st.sampled_from(["", "x", "[1,2]", "nan", "1e-12", "1e9", "true", "{a"]))


def _value_text(v) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    return str(v)


def _config_or_refusal(sets: list[tuple[str, object]]) -> None:
    """``config.load`` with generated ``--set`` values: a Config whose numbers are finite, or a
    one-line ConfigError naming a key — never another exception. The same through ``vacjax
    simulate`` with an --out that is a file: exit 2, one line, nothing written."""
    texts = [f"{k}={_value_text(v)}" for k, v in sets]
    try:
        cfg = config_lib.load("paper-fig8-leading", (), tuple(texts))
    except ConfigError as e:
        assert "\n" not in str(e) and "=" in str(e) or ":" in str(e), str(e)
    else:
        for k in NUMERIC:
            v = cfg[k]
            assert v is None or np.all(np.isfinite(np.asarray(v, float))), (k, v)
    with tempfile.TemporaryDirectory() as d:
        blocker = pathlib.Path(d) / "out"
        blocker.write_text("keep")
        before = tree(pathlib.Path(d))
        argv = ["simulate"] + [a for t in texts for a in ("--set", t)] + ["--out", str(blocker)]
        rc, err = run_cli(argv)
        assert_clean_refusal(rc, err)
        assert tree(pathlib.Path(d)) == before


SETS = st.lists(st.tuples(st.sampled_from(NUMERIC), VALUE), min_size=1, max_size=3)


@given(SETS)
@_settings(40)
def test_generated_configurations(sets):
    _config_or_refusal(sets)


@pytest.mark.slow
@given(SETS)
@_settings(600)
def test_generated_configurations_more(sets):
    _config_or_refusal(sets)


# --- sweep-spec fragments --------------------------------------------------------------------

AXIS_NAME = st.one_of(st.sampled_from(["controller.phi", "controller.lam", "plant.mass_error_scale",
                                       "instance", "diverged", "vel_rmse", "_done", ".zattrs",
                                       "..", "a/b", "model", "row", ""]), st.text(max_size=6))
AXIS_VALUES = st.one_of(
    st.lists(st.floats(-1, 3, allow_nan=False), min_size=0, max_size=3),
    st.lists(st.fixed_dictionaries({"label": st.text(min_size=1, max_size=4)},
                                   optional={"controller.phi": st.floats(0.001, 0.1),
                                             "controller.lam": st.floats(1, 300)}),
             min_size=1, max_size=2),
)


def _sweep_or_refusal(axes: dict, sets: list[str]) -> None:
    """A generated ``[axes]`` table (and --set): ``vacjax sweep`` refuses with one line before
    any work (its --out is a file), whatever the names and values."""
    import tomli_w

    body = {"sweep": {"scenario": "paper-fig7", "instances": 2},
            "config": {"sim": {"duration": 0.05}, "metrics": {"transient": 0.01}},
            "axes": axes}
    with tempfile.TemporaryDirectory() as d:
        root = pathlib.Path(d)
        spec = root / "s.toml"
        try:
            spec.write_text(tomli_w.dumps(body))
        except (TypeError, ValueError):
            return
        blocker = root / "out.zarr"
        blocker.write_text("keep")
        before = tree(root)
        rc, err = run_cli(["sweep", str(spec), "--out", str(blocker),
                           *[a for s in sets for a in ("--set", s)]])
        assert_clean_refusal(rc, err)
        assert tree(root) == before


AXES = st.dictionaries(AXIS_NAME, AXIS_VALUES, min_size=1, max_size=3)
SWEEP_SETS = st.lists(st.sampled_from(["controller.phi=0.03", "controller.lam=100",
                                       "sim.dt=0.002"]), max_size=2)


@given(AXES, SWEEP_SETS)
@_settings(40)
def test_generated_sweep_axes(axes, sets):
    _sweep_or_refusal(axes, sets)


@pytest.mark.slow
@given(AXES, SWEEP_SETS)
@_settings(600)
def test_generated_sweep_axes_more(axes, sets):
    _sweep_or_refusal(axes, sets)


# --- force files -----------------------------------------------------------------------------

COLUMNS = st.lists(st.sampled_from(["t", "fx", "fy", "fz", "tx", "ty", "tz", "q", ""]),
                   min_size=1, max_size=4)
CELL = st.one_of(st.floats(-1e3, 1e3), st.sampled_from(["nan", "inf", "x", ""]))


def _force_file_or_refusal(header: list[str], rows: list[list], dt_rows: float) -> None:
    """A generated CSV as force.file: a config whose replayed force is finite, or a one-line
    ConfigError naming force.file."""
    from vacjax.setup import profiles

    with tempfile.TemporaryDirectory() as d:
        f = pathlib.Path(d) / "f.csv"
        lines = [", ".join(header)]
        for i, r in enumerate(rows):
            cells = [f"{i * dt_rows!r}" if h == "t" else str(r[k % len(r)])
                     for k, h in enumerate(header)]
            lines.append(", ".join(cells))
        f.write_text("\n".join(lines) + "\n")
        try:
            cfg = config_lib.load(None, (), {"sim.model": "gen3_planar3", "sim.duration": 0.2,
                                             "force.profile": "file", "force.file": str(f)})
        except ConfigError as e:
            assert "force.file" in str(e) and "\n" not in str(e), str(e)
            return
        p = profiles.file_profile(str(f), cfg.spec.axes, cfg["sim.dt"], cfg["sim.duration"])
        assert np.all(np.isfinite(np.asarray(p.table)))


FORCE = (COLUMNS, st.lists(st.lists(CELL, min_size=1, max_size=3), min_size=0, max_size=6),
         st.sampled_from([0.01, 0.05, 0.1]))


@given(*FORCE)
@_settings(60)
def test_generated_force_files(header, rows, dt_rows):
    _force_file_or_refusal(header, rows, dt_rows)


@pytest.mark.slow
@given(*FORCE)
@_settings(600)
def test_generated_force_files_more(header, rows, dt_rows):
    _force_file_or_refusal(header, rows, dt_rows)


# --- argument lists --------------------------------------------------------------------------

INT = st.sampled_from(["-1", "0", "1", "2", "99999999999"])
ARGV = st.one_of(
    st.tuples(st.just("report"), st.sampled_from(["--stat"]),
              st.sampled_from(["frac_gt:nan", "frac_gt:", "p50", "mean", "frac_lt:inf"])),
    st.tuples(st.just("bench"), st.sampled_from(["--repeat", "--steps", "--nthread",
                                                 "--scale-steps"]), INT),
    st.tuples(st.just("sweep-flags"), st.sampled_from(["--num-processes", "--batch",
                                                       "--process-id", "--chunk"]), INT),
    st.tuples(st.just("export-ros2"), st.just("--out"),
              st.sampled_from(["x.png", "", "{d}", "{d}/f/x.yaml", "{d}/" + "n" * 250 + ".yaml"])),
)


def _argv_refused(case) -> None:
    """Flags with values a careful user might try: exit 2, one line, nothing written. (Values
    that are fine alone are paired with a missing store or an --out that is a file, so no
    example runs.)"""
    cmd, flag, value = case
    with tempfile.TemporaryDirectory() as d:
        root = pathlib.Path(d)
        (root / "f").write_text("keep")
        value = value.replace("{d}", d)
        if cmd == "report":
            argv = ["report", str(root / "missing.zarr"), flag, value]
        elif cmd == "bench":
            argv = ["bench", "--batch", "1", flag, value, "--json", str(root / "f" / "x.json")]
        elif cmd == "sweep-flags":
            argv = ["sweep", str(ROOT / "sweeps" / "small.toml"), "--out", str(root / "f"),
                    flag, value]
        else:
            argv = ["export-ros2", "--set", "sim.dt=nan", flag, value]
        before = tree(root)
        rc, err = run_cli(argv)
        assert_clean_refusal(rc, err)
        assert tree(root) == before


@given(ARGV)
@_settings(30)
def test_generated_argument_lists(case):
    _argv_refused(case)
