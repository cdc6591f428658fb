"""Reference docs generated from the schema, the CLI's help, and the packaging/provenance
helpers (TOML writer, checkpoint files, CF metadata, git commit)."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from vacjax import cf, cli, docs, provenance
from vacjax.setup import config, randomize, schema
from vacjax.sim import metrics as met
from vacjax.studies import checkpoint, labels, tune

ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_generated_config_page_is_current():
    page = ROOT / "docs" / "config.md"
    assert page.read_text() == docs.markdown(), (
        "docs/config.md is stale: regenerate with "
        "`python -m vacjax config --markdown > docs/config.md`")


def test_listing_names_every_key_and_metric(capsys):
    assert cli.main(["--no-cache", "config", "--list"]) == 0
    out = capsys.readouterr().out
    for key in config.SCHEMA:
        assert f"\n{key} " in out, key
    for key in randomize.FIELDS:
        assert f"random.{key} " in out
    for key in tune.TRAIN_FIELDS:
        assert f"train.{key} " in out
    assert cli.main(["--no-cache", "metrics"]) == 0
    out = capsys.readouterr().out
    for name in met.METRIC_NAMES:
        assert f"\n{name} " in out, name


def test_config_key_shows_default_units_and_meaning(capsys):
    assert cli.main(["--no-cache", "config", "admittance.xdot_max"]) == 0
    out = capsys.readouterr().out
    assert "default:  0.1" in out and "units:    m/s" in out and "power-envelope" in out
    assert cli.main(["--no-cache", "config", "random.model_error"]) == 0
    assert "log-uniform" in capsys.readouterr().out
    assert cli.main(["--no-cache", "config", "controller.lambda"]) == 2
    err = capsys.readouterr().err
    assert "'controller.lambda'" in err and "'controller.lam'" in err


def test_every_command_help_shows_defaults():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    checked = 0
    for name, p in sub.choices.items():
        text = p.format_help()
        flat = "".join(text.split())  # argparse wraps lines anywhere, even inside a value
        with_default = [a for a in p._actions if a.help and a.help != "==SUPPRESS=="
                        and a.default not in (None, False, [], (), "==SUPPRESS==")]
        checked += len(with_default)
        for a in with_default:
            assert "default" in "".join(a.help.split()) or (
                f"(default:{''.join(str(a.default).split())})" in flat), (name, a.dest)
    assert checked >= 10  # the commands do have defaults to show


def test_python_m_vacjax_runs():
    r = subprocess.run([sys.executable, "-m", "vacjax", "--help"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "simulate" in r.stdout and "config" in r.stdout


def test_unknown_keys_get_close_suggestions_everywhere():
    with pytest.raises(config.ConfigError) as e:
        config.load(None, overrides={"controller.lambda": 100.0})
    assert "'controller.lambda' = 100.0" in str(e.value) and "'controller.lam'" in str(e.value)
    with pytest.raises(config.ConfigError, match="train.stpes = 3: unknown key; did you mean "
                                                 "'steps'"):
        schema.check_table("train", {"stpes": 3}, tune.TRAIN_FIELDS)
    with pytest.raises(config.ConfigError, match="did you mean 'model_error'"):
        schema.check_table("random", {"model_eror": 2.0}, randomize.FIELDS)
    # force-profile parameters are checked when the config is loaded, not at build time
    with pytest.raises(config.ConfigError, match=r"force.params.rise = -1.0: expected a number "
                                                 r">= 0.0"):
        config.load(None, overrides={"force.profile": "step", "force.params": {"rise": -1.0}})
    with pytest.raises(config.ConfigError, match="did you mean 'value'"):
        config.load(None, overrides={"force.profile": "step", "force.params": {"valu": 1.0}})


def test_schema_field_checks_name_key_value_and_expectation():
    f = schema.Field("floats", (), "knots", length=3, monotone=True)
    assert schema.check("k", [1, 2, 3], f) == (1.0, 2.0, 3.0)
    for bad in ([1, 2], [3, 2, 1], "x", [1, float("nan"), 2]):
        with pytest.raises(config.ConfigError) as e:
            schema.check("k", bad, f)
        assert str(e.value).startswith(f"k = {bad!r}: expected a list of 3 finite numbers")
    r = schema.Field("range", None, "r", min=0.0)
    assert schema.check("r", [1, 2], r) == (1.0, 2.0)
    with pytest.raises(config.ConfigError, match="low <= high"):
        schema.check("r", [2, 1], r)
    with pytest.raises(config.ConfigError, match=r"r\[0\] = -1: expected a value >= 0.0"):
        schema.check("r", [-1, 1], r)


def test_toml_writer_quotes_keys_and_round_trips():
    tree = {"top": 1, "a.b": {"weird key": "x\"y", "list": (1.0, 2.5), "flag": True}}
    assert tomllib.loads(config.dumps_toml(tree)) == {
        "top": 1, "a.b": {"weird key": "x\"y", "list": [1.0, 2.5], "flag": True}}
    cfg = config.load("paper-fig7")
    assert config.resolve(config.flatten(tomllib.loads(cfg.to_toml()))).values == cfg.values


def test_checkpoint_round_trips_an_optax_state_without_pickle(tmp_path):
    import jax.numpy as jnp
    import optax

    z = {"b": jnp.array([1.0, 2.0]), "a": jnp.array(0.5)}
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(0.1))
    state = opt.init(z)
    _, state = opt.update(z, state, z)
    payload = {"step": 3, "z": z, "best_z": z, "opt_state": state, "best": float("inf"),
               "history": [{"loss": 0.1, "accepted": True}], "stopped": None}
    path = tmp_path / "ck.npz"
    checkpoint.save(path, payload, ("z", "best_z", "opt_state"))
    with np.load(path, allow_pickle=False) as f:  # plain arrays and JSON text only
        assert json.loads(str(f["__meta__"]))["step"] == 3
    back = checkpoint.load(path, {"z": z, "best_z": z, "opt_state": opt.init(z)})
    assert back["step"] == 3 and back["best"] == float("inf") and back["stopped"] is None
    for a, b in zip(__import__("jax").tree.leaves(back["opt_state"]),
                    __import__("jax").tree.leaves(state)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="another optimiser"):
        checkpoint.load(path, {"z": z, "best_z": z, "opt_state": optax.sgd(0.1).init(z)})


def test_units_are_udunits_parseable():
    cf_units = pytest.importorskip("cf_units")
    texts = set(met.UNITS.values()) | {f.units for f in config.SCHEMA.values()} | {
        f.units for f in randomize.FIELDS.values()}
    for text in texts:
        cf_units.Unit(cf.udunits(text))
    attrs = cf.axis_variable_attrs("m/s | rad/s", (False, False, True))
    assert attrs["axis_units"] == ["m/s", "m/s", "rad/s"] and "units" not in attrs
    assert cf.axis_variable_attrs("m | rad", (False, False)) == {"units": "m"}


def test_trajectory_dataset_is_cf(tmp_path):
    cf_units = pytest.importorskip("cf_units")
    from vacjax import simulate

    cfg = config.load("paper-fig7", overrides={"sim.duration": 0.01, "metrics.transient": 0.0})
    n, T = cfg.spec.n, 5
    traj = {key: np.zeros((T, n)) for _, (key, dims, _, _) in simulate.TRAJECTORY_VARS.items()
            if dims == ("time", "axis")}
    traj.update(t=np.arange(T) * 1e-3, q=np.zeros((T, 3)), tau=np.zeros((T, 3)),
                manipulability=np.zeros(T))
    ds = simulate.trajectory_dataset(cfg, traj)
    assert ds.attrs["Conventions"].startswith("CF-1.")
    for name, var in ds.variables.items():
        units = var.attrs.get("units")
        rows = var.attrs.get("axis_units")
        assert units is not None or rows is not None or var.dtype.kind in "US", name
        for u in ([units] if units else []) + list(rows if rows is not None else []):
            cf_units.Unit(u)
    assert list(ds["x"].attrs["axis_units"]) == ["m", "m", "rad"]


def test_git_commit_in_provenance():
    info = provenance.provenance()["git"]
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                          text=True)
    if head.returncode != 0:
        assert info is None
    else:
        assert info["commit"] == head.stdout.strip()


def test_labels_scale_units_for_reading():
    lab = labels.metric("vel_rmse")
    assert lab.axis == "RMS velocity error [mm/s]"
    assert lab.format(4.25e-5) == "0.0425" and lab.format(0.0123) == "12.3"
    assert labels.fmt(float("nan")) == "n/a" and labels.fmt(123456.0) == "1.23e+05"
    assert labels.config_key("plant.mass_error_scale").axis == "model-error exponent s"
    assert labels.statistic("frac_gt:0", "reachability_violation_frac").axis.startswith(
        "fraction with η-reachability violations > 0")
    for name in met.METRIC_NAMES:
        assert labels.metric(name).doc, name


def test_tune_summary_rounds_and_warns_on_small_samples():
    def stat(x):
        return tune.bootstrap_mean(np.asarray(x))

    rng = np.random.default_rng(0)
    small = rng.uniform(1e-4, 2e-4, 4)
    ev = {"metrics": {g: {"vel_rmse": stat(small), "chatter_tv": stat(small * 1e4)}
                      for g in ("paper", "tuned")}}
    lines = tune.heldout_summary(ev)
    assert f"{small.mean() * 1e3:.3f}"[:5] in lines[0] and "mm/s" in lines[0]
    import re

    numbers = [n for line in lines[:2] for n in re.findall(r"\d[\d.]*", line)]
    assert numbers and all(len(n.replace(".", "")) <= 4 for n in numbers)  # no 16-digit floats
    assert lines[-1].startswith("warning:") and "4 finite samples" in lines[-1]
    big = rng.uniform(1e-4, 2e-4, 40)
    ev = {"metrics": {g: {"vel_rmse": stat(big), "chatter_tv": stat(big)} for g in
                      ("paper", "tuned")}}
    assert not any(line.startswith("warning") for line in tune.heldout_summary(ev))


def test_readme_quickstart_runs():
    # the README's first code block, as a user pastes it, on a short horizon and a small batch
    text = (ROOT / "README.md").read_text()
    block = text.split("## Quickstart", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    assert '"sim.duration": 4.0' in block and "np.arange(1024)" in block
    code = block.replace('"sim.duration": 4.0', '"sim.duration": 0.05').replace(
        "np.arange(1024)", "np.arange(4)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "(5, 3)" in proc.stdout  # traj["xdot"]: 50 steps recorded every 10th, 3 task rows


def _readme_commands() -> list[str]:
    """The README's set-up commands: its indented shell lines that create the venv."""
    text = (ROOT / "README.md").read_text().split("## Set up", 1)[1].split("\n## ", 1)[0]
    return [ln.strip() for ln in text.splitlines() if ln.startswith("    python3 -m venv")]


def test_readme_test_command_is_the_one_ci_runs():
    run_cmd, test_cmd = _readme_commands()
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert test_cmd in [ln.strip() for ln in ci], "the README's test command is not in .ci/run"
    assert test_cmd.endswith("python -m pytest -q -n auto")


def test_readme_main_job_is_the_default_scenario():
    from vacjax import cli
    from vacjax.setup.scenarios import DEFAULT_SCENARIO

    run_cmd, _ = _readme_commands()
    argv = run_cmd.split(" && vacjax ", 1)[1].split()
    args = cli.build_parser().parse_args(argv)
    assert args.command == "simulate" and args.out == "out/simulate"
    assert args.scenario in (None, DEFAULT_SCENARIO)
    assert f"`{DEFAULT_SCENARIO}`" in (ROOT / "README.md").read_text().split("## Set up")[1]


def test_every_declared_floor_is_pinned_for_the_floors_job():
    # .ci/floors installs .ci/floors.txt: each direct dependency's lower bound in pyproject.toml
    # (dependencies and the test extra) must be pinned there at that version
    import re
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = {}
    for req in project["dependencies"] + project["optional-dependencies"]["test"]:
        m = re.fullmatch(r"([A-Za-z0-9_.-]+)>=([^,<]+)(,<.*)?", req.replace(" ", ""))
        assert m, f"{req!r}: expected name>=floor"
        declared[m.group(1).lower().replace("_", "-")] = m.group(2)
    pins = {}
    for line in (ROOT / ".ci" / "floors.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, version = line.split("==")
            pins[name.lower().replace("_", "-")] = version
    norm = lambda v: tuple(int(p) for p in v.split("."))  # 1.4 == 1.4.0
    for name, floor in declared.items():
        assert name in pins, f"{name} >= {floor} is not pinned in .ci/floors.txt"
        a, b = norm(floor), norm(pins[name])
        n = max(len(a), len(b))
        assert a + (0,) * (n - len(a)) == b + (0,) * (n - len(b)), (name, floor, pins[name])
