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

from conftest import kill_when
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


# --- simulate, sweep, bench, export-ros2, tune: flags and keys ----------------------------------


def _csv(tmp_path, text, name="f.csv"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


SIM = ["simulate"]


@pytest.mark.parametrize("sets, words", [
    (["sim.dt=1e-12"], ("sim.duration = 8.0", "steps of sim.dt = 1e-12", "expected at most")),
    (["sim.duration=1e9"], ("sim.duration = 1000000000.0", "expected at most 1e+08 steps")),
    (["sim.duration=100000"], ("sim.duration = 100000", "MB", "--record-every")),
    (["metrics.hf_cutoff=600"], ("metrics.hf_cutoff = 600", "Nyquist", "500 Hz")),
    (["controller.filter_fc=900"], ("controller.filter_fc = 900", "Nyquist")),
    (["sim.dt=0.01", "metrics.hf_cutoff=51"], ("metrics.hf_cutoff = 51", "50 Hz")),
    (["sim.dt=0.01", "controller.filter_fc=50"], ("controller.filter_fc = 50", "at or above",
                                                  "expected below 50 Hz")),
    (["sim.record_every=100000"], ("sim.record_every = 100000", "longer than the run")),
])
def test_simulate_keys_out_of_range(tmp_path, capsys, sets, words):
    argv = SIM + [a for s in sets for a in ("--set", s)] + ["--out", str(tmp_path / "out")]
    refused(argv, tmp_path, capsys, *words)


def test_simulate_record_every_longer_than_the_run(tmp_path, capsys):
    refused(SIM + ["--record-every", "9000", "--out", str(tmp_path / "out")], tmp_path, capsys,
            "--record-every 9000", "longer than the run (8000 steps")


@pytest.mark.parametrize("content, sets, words", [
    ("t, fx, fx\n0, 1, 1\n0.1, 2, 2\n", ["force.profile=file"], ("column 'fx' appears twice",)),
    ("t, fx\n0, 1\n9.5, 2\n", ["force.profile=file"], ("outside the run", "sim.duration = 8.0")),
    ("t, fx\n0, 1\n0.1, 2\n", [], ("force.file =", "force.profile = 'paper-push'",
                                   "expected force.profile = 'file'")),
    ("t, fx\n0, 1\n0.1, 2\n", ["force.profile=file", "force.topic=/wrench"],
     ("force.topic = '/wrench'", "a CSV has no topics")),
])
def test_force_file_cross_checks(tmp_path, capsys, content, sets, words):
    f = _csv(tmp_path, content)
    argv = SIM + ["--set", f"force.file={f}"] + [a for s in sets for a in ("--set", s)]
    refused(argv + ["--out", str(tmp_path / "out")], tmp_path, capsys, *words)


def test_force_file_with_too_many_rows(tmp_path, capsys):
    from vacjax.setup import profiles

    n = profiles.FILE_MAX_ROWS + 1
    f = _csv(tmp_path, "t, fx\n" + "".join(f"{i * 1e-5:.5f}, 0\n" for i in range(n)))
    refused(SIM + ["--set", "force.profile=file", "--set", f"force.file={f}", "--out",
                   str(tmp_path / "out")], tmp_path, capsys, f"{n} samples; expected at most")


def test_output_paths_of_simulate_and_the_cache(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("x")
    refused(SIM + ["--out", str(tmp_path / ("y" * 250))], tmp_path, capsys, "--out",
            "bytes long")
    refused(["--cache-dir", str(afile), *SIM, "--out", str(tmp_path / "o")], tmp_path, capsys,
            "--cache-dir", "exists and is a file")


@pytest.mark.parametrize("flags, words", [
    (["--num-processes", "0"], ("--num-processes 0", "expected an integer >= 1")),
    (["--num-processes", "2", "--process-id", "2"], ("--process-id 2", "[0, --num-processes = 2)")),
    (["--process-id", "0"], ("--process-id 0", "--num-processes with it")),
    (["--batch", "0"], ("--batch 0",)),
    (["--memory-budget", "-1"], ("--memory-budget -1.0",)),
    (["--cells", "99"], ("--cells '99'", "[0, 2)")),
])
def test_sweep_flags(tmp_path, capsys, flags, words):
    spec = _compare_spec(tmp_path, body=COMPARE.split("[compare]")[0])
    refused(["sweep", str(spec), "--out", str(tmp_path / "s.zarr"), *flags], tmp_path, capsys,
            *words)


@pytest.mark.parametrize("flags, words", [
    (["--repeat", "0"], ("--repeat 0", "expected an integer >= 1")),
    (["--json", "{tmp}"], ("--json", "is a directory")),
    (["--json", "{tmp}/b.txt"], ("--json", "ending in .json")),
])
def test_bench_flags(tmp_path, capsys, flags, words):
    flags = [f.replace("{tmp}", str(tmp_path)) for f in flags]
    refused(["bench", "--steps", "10", "--batch", "1", *flags], tmp_path, capsys, *words)


@pytest.mark.parametrize("out, words", [
    ("{tmp}", ("is a directory",)),
    ("{tmp}/x.png", ("ending in .yaml | .yml",)),
    ("{tmp}/afile/x.yaml", ("is a file, not a directory",)),
])
def test_export_ros2_out(tmp_path, capsys, out, words):
    (tmp_path / "afile").write_text("x")
    refused(["export-ros2", "--out", out.replace("{tmp}", str(tmp_path))], tmp_path, capsys,
            "--out", *words)


def test_export_ros2_creates_a_missing_parent(tmp_path, capsys):
    out = tmp_path / "new" / "dir" / "a.yaml"
    assert cli.main(["--no-cache", "export-ros2", "--out", str(out)]) == 0
    assert out.read_text().startswith(("admittance_controller", "#"))
    assert sorted(p.name for p in out.parent.iterdir()) == ["a.yaml"]  # no temporary left


TUNE = ROOT / "sweeps" / "tune_tiny.toml"


@pytest.mark.parametrize("edit, words", [
    (("checkpoint_every = 2", "checkpoint_every = 0"), ("train.checkpoint_every = 0",)),
    (("[train]", "[train]\nend_lr_frac = 1.5"), ("train.end_lr_frac = 1.5", "at most 1")),
    (("warmup = 1", "warmup = 6"), ("train.warmup = 6", "than train.steps = 6")),
    (("vel_mse = 1.0\nchatter_tv = 0.5\noverspeed = 1.0\ntorque = 1.0",
      "vel_mse = 0.0\nchatter_tv = 0\noverspeed = 0\ntorque = 0\ndiverged = 0"),
     ("every weight is 0",)),
])
def test_tune_spec_values_that_train_nothing(tmp_path, capsys, edit, words):
    text = TUNE.read_text()
    assert edit[0] in text
    spec = tmp_path / "t.toml"
    spec.write_text(text.replace(edit[0], edit[1], 1))
    refused(["tune", str(spec), "--out", str(tmp_path / "out")], tmp_path, capsys, *words)


# --- the lock -----------------------------------------------------------------------------------


def test_a_planted_lock_link_is_refused_and_its_target_untouched(tmp_path, capsys):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    spec = _compare_spec(tmp_path, body=COMPARE.split("[compare]")[0])
    (tmp_path / ".s.zarr.lock").symlink_to(victim)
    refused(["sweep", str(spec), "--out", str(tmp_path / "s.zarr")], tmp_path, capsys,
            "lock file", "symbolic link", "refusing to write through it")
    assert victim.read_text() == "precious"
    with pytest.raises(outputs.OutputError, match="symbolic link"):
        with outputs.exclusive(tmp_path / "s.zarr"):
            pass
    assert victim.read_text() == "precious"


def test_a_store_and_a_link_to_it_are_one_writer(tmp_path):
    real = tmp_path / "real.zarr"
    real.mkdir()
    link = tmp_path / "link.zarr"
    link.symlink_to(real)
    with outputs.exclusive(real):
        with pytest.raises(outputs.LockError, match="in use by PID"):
            with outputs.exclusive(link):
                pass
    with outputs.exclusive(link):  # and the other way round
        with pytest.raises(outputs.LockError, match=f"in use by PID {os.getpid()}"):
            with outputs.exclusive(real):
                pass
    assert not outputs.lock_path(real).exists()


# --- kill and resume of compare and tune outputs (slow: each run starts an interpreter and
# compiles) -------------------------------------------------------------------------------------


def _kill_when(cmd, ready):
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    kill_when(cmd, ready, env=env, timeout=600.0)


def _run(argv):
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    subprocess.run([sys.executable, "-m", "vacjax.cli", *argv], cwd=ROOT, env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _report_body(path):
    # the "Run:" line quotes the command line (its --out): the rest must agree
    return [l for l in path.read_text().splitlines() if not l.startswith("Run:")]


@pytest.mark.slow
def test_a_killed_compare_resumes_to_the_uninterrupted_result(tmp_path):
    spec = _compare_spec(tmp_path)
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    _run(["compare", str(spec), "--out", str(whole), "--no-progress"])
    marks = killed / "admittance-ct.zarr" / "_done"
    _kill_when([sys.executable, "-m", "vacjax.cli", "compare", str(spec), "--out",
                str(killed), "--no-progress"], lambda: marks.is_dir() and any(marks.iterdir()))
    assert not (killed / "REPORT.md").exists()  # no half-written report
    _run(["compare", str(spec), "--out", str(killed), "--no-progress"])
    assert _report_body(killed / "REPORT.md") == _report_body(whole / "REPORT.md")
    for law in ("smc", "admittance-ct"):
        a, b = killed / f"{law}.zarr", whole / f"{law}.zarr"
        for m in ("vel_rmse", "chatter_tv", "diverged"):
            assert sorted(p.read_bytes() for p in (a / m).iterdir()) == \
                sorted(p.read_bytes() for p in (b / m).iterdir()), (law, m)
    assert sorted(p.name for p in killed.iterdir()) == sorted(p.name for p in whole.iterdir())


@pytest.mark.slow
def test_a_killed_tune_resumes_to_the_uninterrupted_result(tmp_path):
    import json

    whole, killed = tmp_path / "whole", tmp_path / "killed"
    _run(["tune", str(TUNE), "--out", str(whole), "--no-progress"])
    _kill_when([sys.executable, "-m", "vacjax.cli", "tune", str(TUNE), "--out", str(killed),
                "--no-progress"], lambda: any(killed.glob("**/*checkpoint*")))
    _run(["tune", str(TUNE), "--out", str(killed), "--no-progress"])
    import tomllib

    # the gains (the header comment names the output directory)
    assert tomllib.loads((killed / "gains.toml").read_text()) == \
        tomllib.loads((whole / "gains.toml").read_text())
    ev = [json.loads((d / "evaluation.json").read_text())["metrics"] for d in (killed, whole)]
    assert ev[0] == ev[1]
