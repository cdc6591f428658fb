"""Every command as hard as ``simulate``: each bad input below exits 2 with one line naming the
flag or key, the value and what was expected — no traceback, nothing written (the output
directory absent or unchanged, no file anywhere outside it), and every check before any tracing
(so these tests are fast)."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest

from vacjax import cli, outputs

ROOT = pathlib.Path(__file__).resolve().parents[1]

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
[compare]
baseline = "smc"
bootstrap = 500
[[compare.law]]
label = "smc"
"controller.law" = "smc"
[[compare.law]]
label = "{label}"
"controller.law" = "admittance-ct"
'''


def snapshot(root: pathlib.Path) -> dict[str, bytes | None]:
    """Every path under ``root`` (hidden ones included) with its bytes (None: a directory)."""
    out = {}
    for dirpath, dirs, files in os.walk(root, followlinks=False):
        for d in dirs:
            out[os.path.relpath(os.path.join(dirpath, d), root)] = None
        for f in files:
            p = os.path.join(dirpath, f)
            out[os.path.relpath(p, root)] = (os.readlink(p).encode() if os.path.islink(p)
                                             else pathlib.Path(p).read_bytes())
    return out


def refused(argv, tmp_path, capsys, *words) -> str:
    """Run the CLI in-process; assert exit 2, one line on stderr holding ``words``, no traceback,
    and nothing under ``tmp_path`` created or changed. Returns the line."""
    before = snapshot(tmp_path)
    rc = cli.main(["--no-cache", *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2, (rc, err)
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    assert snapshot(tmp_path) == before, "the refused command wrote something"
    return err


def _compare_spec(tmp_path, label="admittance-ct", extra="", body=COMPARE):
    spec = tmp_path / "cmp.toml"
    spec.write_text(body.replace("{label}", label) + extra)
    return spec


# --- compare ------------------------------------------------------------------------------------


@pytest.mark.parametrize("label", ["../escaped_law", "/tmp/abs_law", "a/b", ".hidden", "..", ""])
def test_compare_label_cannot_name_a_path_outside_out(tmp_path, capsys, label):
    spec = _compare_spec(tmp_path, label=label)
    out = tmp_path / "out"
    refused(["compare", str(spec), "--out", str(out)], tmp_path, capsys,
            "label", "expected a plain name")
    assert not (tmp_path / "escaped_law.zarr").exists() and not out.exists()
    assert not pathlib.Path("/tmp/abs_law.zarr").exists()


@pytest.mark.parametrize("extra, words", [
    ('metrics = ["vel_rmse", "nope"]\n', ("compare.metrics", "'nope'")),
    ('metrics = ["pos_rmse"]\n', ("compare.metrics", "'pos_rmse' is not stored")),
    ('bootstrap = 0\n', ("compare.bootstrap = 0", "expected a value >= 100")),
    ('colour = "red"\n', ("compare.colour", "unknown key")),
])
def test_compare_bad_table_refused_before_any_run(tmp_path, capsys, extra, words):
    spec = _compare_spec(tmp_path, body=COMPARE.replace("bootstrap = 500\n", "") .replace(
        "[compare]\n", "[compare]\n" + extra))
    refused(["compare", str(spec), "--out", str(tmp_path / "out")], tmp_path, capsys, *words)


def test_compare_malformed_spec(tmp_path, capsys):
    spec = tmp_path / "bad.toml"
    spec.write_text('[compare]\nlaw = "smc"\n')
    refused(["compare", str(spec), "--out", str(tmp_path / "out")], tmp_path, capsys,
            "compare.law = 'smc'", "expected a list of tables")
    spec.write_text('[sweep]\ninstances = 2\n')
    refused(["compare", str(spec), "--out", str(tmp_path / "out")], tmp_path, capsys,
            "no [compare] table")


def test_compare_missing_tuned_run_leaves_nothing(tmp_path, capsys):
    spec = _compare_spec(tmp_path)
    refused(["compare", str(spec), "--out", str(tmp_path / "out"), "--tuned-run",
             f"smc={tmp_path / 'nowhere'}"], tmp_path, capsys, "--tuned-run smc=",
            "no evaluation.json")
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "evaluation.json").write_text('{"gains": {}}')
    refused(["compare", str(spec), "--out", str(tmp_path / "out"), "--tuned-run",
             f"smc={tmp_path / 'run'}"], tmp_path, capsys, "not a tuning evaluation")
    refused(["compare", str(spec), "--out", str(tmp_path / "out"), "--tuned-run",
             f"pid={tmp_path / 'run'}"], tmp_path, capsys, "expected LABEL=DIR with LABEL one of")


def test_compare_output_paths_checked_first(tmp_path, capsys):
    spec = _compare_spec(tmp_path)
    afile = tmp_path / "afile"
    afile.write_text("x")
    refused(["compare", str(spec), "--out", str(afile)], tmp_path, capsys,
            "--out", "exists and is a file")
    (tmp_path / "adir.md").mkdir()
    refused(["compare", str(spec), "--out", str(tmp_path / "out"), "--report",
             str(tmp_path / "adir.md")], tmp_path, capsys, "--report", "is a directory")
    refused(["compare", str(spec), "--out", str(tmp_path / "out"), "--report",
             str(tmp_path / "r.txt")], tmp_path, capsys, "--report", "ending in .md")
    refused(["compare", str(spec), "--out", str(tmp_path / "out"), "--figures", str(afile)],
            tmp_path, capsys, "--figures", "exists and is a file")
    refused(["compare", str(spec), "--out", str(tmp_path / "out"), "--chunk", "0"],
            tmp_path, capsys, "--chunk 0")
    refused(["compare", str(spec), "--out", str(tmp_path / ("x" * 250))], tmp_path, capsys,
            "--out", "bytes long; expected at most")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_compare_unwritable_out(tmp_path, capsys):
    spec = _compare_spec(tmp_path)
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o500)
    refused(["compare", str(spec), "--out", str(ro / "out")], tmp_path, capsys, "not writable")


@pytest.mark.parametrize("what", ["binary", "directory"])
def test_spec_that_is_not_toml_text(tmp_path, capsys, what):
    bad = tmp_path / "spec.toml"
    if what == "binary":
        bad.write_bytes(bytes(range(256)) * 4)
        words = ("not UTF-8 text",)
    else:
        bad.mkdir()
        words = ("is a directory",)
    out = tmp_path / "out"
    refused(["compare", str(bad), "--out", str(out)], tmp_path, capsys, *words)
    refused(["sweep", str(bad), "--out", str(out)], tmp_path, capsys, "sweep spec", *words)
    refused(["simulate", "--config", str(bad), "--out", str(out)], tmp_path, capsys,
            "--config", *words)
