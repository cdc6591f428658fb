"""vacjax export-ros2: the YAML loads, with ros2_control admittance_controller's keys and the
config's admittance values on the model's task axes."""

from __future__ import annotations

import math

import yaml

import vacjax
from vacjax import cli


def test_export_loads_with_expected_keys(tmp_path):
    out = tmp_path / "admittance.yaml"
    rc = cli.main(["--no-cache", "export-ros2", "--scenario", "paper-fig8-leading",
                   "--set", "sim.mode=following", "--out", str(out)])
    assert rc == 0
    tree = yaml.safe_load(out.read_text())
    p = tree["admittance_controller"]["ros__parameters"]
    for key in ("joints", "command_interfaces", "state_interfaces", "kinematics", "ft_sensor",
                "control", "fixed_world_frame", "gravity_compensation", "admittance"):
        assert key in p, key
    adm = p["admittance"]
    assert set(adm) == {"selected_axes", "mass", "damping_ratio", "stiffness"}
    assert all(len(v) == 6 for v in adm.values())
    cfg = vacjax.load_config("paper-fig8-leading", overrides={"sim.mode": "following"})
    cart = ("x", "y", "z", "rx", "ry", "rz")
    assert adm["selected_axes"] == [a in cfg.spec.axes for a in cart]
    # the planar model is the real Gen3 with joints held: exported for all seven, base above
    # joint 1
    assert p["joints"] == [f"joint_{i}" for i in range(1, 8)]
    assert p["kinematics"]["base"] == "base_link"
    for i, a in enumerate(cfg.spec.axes):
        j = cart.index(a)
        M, K = cfg["admittance.M"][i], cfg["admittance.K_c"][i]
        assert adm["mass"][j] == M and adm["stiffness"][j] == K
        D0 = cfg["admittance.f_n"][i] / cfg["admittance.xdot_min"][i]
        # ros2 rebuilds D = 2 ζ √(M K): the exported ζ gives back vacjax's damping at rest
        assert math.isclose(2 * adm["damping_ratio"][j] * math.sqrt(M * K), D0, rel_tol=1e-12)
    assert "No counterpart" in out.read_text()


def test_export_bad_config_is_a_one_line_error(tmp_path, capsys):
    out = tmp_path / "x.yaml"
    rc = cli.main(["--no-cache", "export-ros2", "--set", "sim.model=nope.xml", "--out", str(out)])
    assert rc == 2 and not out.exists()
    err = capsys.readouterr().err.strip()
    assert "nope.xml" in err and "file not found" in err and "\n" not in err
