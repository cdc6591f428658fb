"""Tests of ``vacjax sensitivity``: the indices against a closed form, bad specs refused through
the CLI before any tracing, and (slow) the small vacjax case that must rank the torque latency
first for C8."""

import json
import math
import pathlib

import numpy as np
import pytest

from vacjax import cli
from vacjax.studies.sensitivity import sampling
from vacjax.studies.sensitivity import spec as spec_lib

# Ishigami (a = 7, b = 0.1) on [−π, π]³: closed-form first- and total-order indices (Ishigami &
# Homma 1990; Saltelli et al. 2008, §4.2)
ISHIGAMI_S1 = (0.3139, 0.4424, 0.0)
ISHIGAMI_ST = (0.5576, 0.4424, 0.2437)


def _ishigami(x):
    return np.sin(x[:, 0]) + 7.0 * np.sin(x[:, 1]) ** 2 + 0.1 * x[:, 2] ** 4 * np.sin(x[:, 0])


def test_sobol_indices_of_the_ishigami_function_within_the_libraries_cis():
    factors = [spec_lib.Factor(f"x{i}", -math.pi, math.pi) for i in range(3)]
    names = [f.key for f in factors]
    U = sampling.sobol_design(names, 1024, seed=1)
    X = np.array([[f.value(u) for f, u in zip(factors, row)] for row in U])
    got = sampling.sobol_indices(names, _ishigami(X), seed=1)
    for name, s1, st in zip(names, ISHIGAMI_S1, ISHIGAMI_ST):
        assert abs(got[name]["S1"] - s1) <= got[name]["S1_conf"], (name, got[name])
        assert abs(got[name]["ST"] - st) <= got[name]["ST_conf"], (name, got[name])


def test_morris_screening_of_the_ishigami_function_sees_x3_through_its_interaction():
    # x3 acts only through 0.1·x3⁴·sin x1, whose sign follows x1: its elementary effects are
    # large (μ* > 0, as the screening must find) but cancel in their signed mean μ
    names = ["x1", "x2", "x3"]
    U = sampling.morris_design(names, 40, 4, seed=2)
    X = -math.pi + 2 * math.pi * U
    got = sampling.morris_indices(names, U, _ishigami(X), 4, seed=2)
    assert got["x3"]["mu_star"] > 1.0 and abs(got["x3"]["mu"]) < 0.5 * got["x3"]["mu_star"]
    assert got["x1"]["mu_star"] > got["x1"]["mu_star_conf"]


def _spec(tmp_path, factors: str, extra: str = "") -> str:
    path = tmp_path / "spec.toml"
    path.write_text('[study]\nclaims = ["C8"]\ninstances = 4\nduration = 0.6\n' + extra
                    + factors)
    return str(path)


DELAY = '[[factor]]\nkey = "actuator.delay"\nrange = [0.0, 0.003]\n'


@pytest.mark.parametrize("factor, extra, expected", [
    ('[[factor]]\nkey = "controller.psmf_Q"\nrange = [1.0, 2.0]\n', "",
     ["controller.psmf_Q", "a configuration key"]),
    ('[[factor]]\nkey = "controller.psmf_R"\nrange = [5.0, 5.0]\n', "",
     ["controller.psmf_R", "[5.0, 5.0]", "low < high"]),
    ('[[factor]]\nkey = "controller.psmf_R"\nrange = [2000.0, 200.0]\n', "",
     ["controller.psmf_R", "[2000.0, 200.0]", "low < high"]),
    ('[[factor]]\nkey = "controller.psmf_R"\nrange = [-10.0, 200.0]\n', "",
     ["factor controller.psmf_R = -10.0", "expected"]),
    ('[[factor]]\nkey = "sensor.ft_delay"\nrange = [-0.01, 0.01]\n', "",
     ["factor sensor.ft_delay = -0.01", "expected"]),
    ('[[factor]]\nkey = "metrics.transient"\nrange = [0.1, 0.3]\n', "",
     ["metrics.transient", "levels"]),
    (DELAY, "[morris]\ntrajectories = 1\n", ["morris.trajectories = 1", "≥ 2"]),
    (DELAY, "[sobol]\nsamples = 6\n", ["sobol.samples = 6", "power of 2"]),
    (DELAY, "[sobol]\nsamples = 2\n", ["sobol.samples = 2", "≥ 4"]),
])
def test_bad_specs_are_refused_before_any_work(tmp_path, capsys, factor, extra, expected):
    out = tmp_path / "never"
    path = _spec(tmp_path, factor, extra)
    assert cli.main(["--no-cache", "sensitivity", path, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "configuration error" in err and len(err.strip().splitlines()) == 1, err
    for text in expected:
        assert text in err, (text, err)
    assert not out.exists()


def test_factor_values_map_the_unit_interval_onto_the_range():
    lin = spec_lib.Factor("actuator.delay", 0.0, 0.003)
    log = spec_lib.Factor("controller.psmf_R", 200.0, 20000.0, scale="log")
    lev = spec_lib.Factor("metrics.transient", levels=(0.25, 0.5))
    assert lin.value(0.0) == 0.0 and lin.value(1.0) == pytest.approx(0.003)
    assert log.value(0.5) == pytest.approx(2000.0)
    assert [lev.value(u) for u in (0.0, 1 / 3, 2 / 3, 1.0)] == [0.25, 0.25, 0.5, 0.5]


def test_the_shipped_spec_loads_and_covers_the_assumptions():
    spec = spec_lib.load(pathlib.Path(__file__).resolve().parent.parent / "sweeps/sensitivity.toml")
    keys = {f.key for f in spec.factors}
    for key in ("controller.psmf_R", "controller.filter_fc", "sensor.ft_rate_hz",
                "sensor.ft_delay", "sensor.ft_noise_density", "sensor.accel_bandwidth_hz",
                "actuator.delay", "actuator.bandwidth_hz", "plant.friction_viscous",
                "metrics.transient", "admittance.M", "admittance.xdot_min",
                "plant.mass_error_scale"):
        assert key in keys, key
    assert all(f.source for f in spec.factors)
    assert spec.claims == tuple(f"C{i}" for i in range(1, 15))


@pytest.mark.slow
def test_small_case_ranks_the_torque_latency_first_for_c8(tmp_path):
    factors = (DELAY + '[[factor]]\nkey = "controller.psmf_R"\nrange = [200.0, 20000.0]\n'
               'scale = "log"\n[[factor]]\nkey = "plant.friction_coulomb"\nrange = [0.0, 2.0]\n'
               'relative = true\n[[factor]]\nkey = "sensor.ft_noise_density"\n'
               'range = [0.005, 0.03]\n')
    path = _spec(tmp_path, factors, "[morris]\ntrajectories = 4\n[sobol]\nsamples = 4\n"
                 "top = 1\n")
    out = tmp_path / "sens"
    assert cli.main(["sensitivity", path, "--out", str(out), "--no-progress"]) == 0
    result = json.loads((out / "sensitivity.json").read_text())
    c8 = result["claims"]["C8"]
    assert c8["ranking"][0] == "actuator.delay", c8["morris"]
    assert c8["deciding_factor"] == "actuator.delay" and c8["statement"].startswith("C8")
    meta = result["meta"]
    assert meta["seed"] == 0 and meta["source_digest"] and meta["spec_sha256"]
    assert meta["provenance"]["versions"]["jax"]
    for name in ("SENSITIVITY.md", "indices.png", "verdict_maps.png", "samples.npz"):
        assert (out / name).stat().st_size > 0, name
