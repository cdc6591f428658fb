"""Anti-windup of the proposed surface's integral state at a wall, through ``vacjax simulate``:
pressing on a surface the handle stops while ẍ_s ≈ f_h/M_d goes on, so the plain integral
ẋ_s = ∫ẍ_s dt winds up; conditional integration and back-calculation keep it bounded."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from vacjax import cli

PRESS_N = 10.0  # N, the step of the force curve into the wall (default M_d = 10 kg: 1 m/s²)
WALL = f"""
[sim]
duration = 0.8
[metrics]
transient = 0.0
[env]
wall = true
normal = [-1.0, 0.0]
offset = 0.002
K = 1e4
D = 50.0
[force]
profile = "step"
params = {{ value = {-PRESS_N}, t0 = 0.0 }}
[controller]
afc = false
"""
LATE = slice(600, None)  # the last 0.2 s: in contact and pressing
BACK_CALC_RTOL = 0.05  # |σ| = φ + T_t|ẍ_s| at the wall, up to the contact's slow drift


def _press(tmp_path, antiwindup: str) -> xr.Dataset:
    cfg = tmp_path / "wall.toml"
    cfg.write_text(WALL)
    out = tmp_path / antiwindup
    rc = cli.main(["simulate", "--config", str(cfg), "--set", f"controller.antiwindup={antiwindup}",
                   "--out", str(out)])
    assert rc == 0
    ds = xr.open_dataset(out / "trajectory.nc", engine="h5netcdf").load()
    assert float(np.abs(ds["f_env"].values[-1, 0])) > 0.5 * PRESS_N  # still pressing at the end
    return ds


@pytest.mark.parametrize("antiwindup", ["conditional", "back-calculation"])
def test_integral_state_stays_bounded_at_a_wall(tmp_path, antiwindup):
    ds = _press(tmp_path, antiwindup)
    xs = ds["xdot_s"].values[LATE, 0]
    wind = abs(np.sum(ds["xdd_s"].values[LATE, 0]) * 1e-3)  # what the plain integral would add
    # not winding up while the press goes on (it follows the variable layer's slow φ(t) only)
    assert wind > 0.1 and np.ptp(xs) < 0.05 * wind, (wind, np.ptp(xs))
    if antiwindup == "back-calculation":  # ẋ_s tracks the layer's edge: |σ| = φ + T_t |ẍ_s|
        sigma, phi = ds["sigma"].values[-1, 0], ds["phi"].values[-1, 0]
        want = phi + 0.01 * abs(ds["xdd_s"].values[-1, 0])
        np.testing.assert_allclose(abs(sigma), want, rtol=BACK_CALC_RTOL)


@pytest.mark.slow
def test_without_antiwindup_the_integral_winds_up_at_f_over_M(tmp_path):
    """What docs/human.md states: ẋ_s grows at ≈ f/M_d while the handle is held by the wall."""
    ds = _press(tmp_path, "none")
    xs = ds["xdot_s"].values[:, 0]
    slope = (xs[-1] - xs[600]) / 0.2
    np.testing.assert_allclose(slope, -PRESS_N / 10.0, rtol=0.15)


@pytest.mark.parametrize("over, needle", [
    (["controller.antiwindup=conditional", "controller.surface=conventional"],
     "controller.antiwindup = 'conditional' with controller.surface = 'conventional'"),
    (["controller.antiwindup=back-calculation", "controller.antiwindup_time=0.0001"],
     "controller.antiwindup_time = 0.0001: expected at least sim.dt"),
    (["controller.antiwindup=clamp"], "controller.antiwindup"),
])
def test_bad_antiwindup_input_exits_2_before_anything_is_written(tmp_path, capsys, over, needle):
    out = tmp_path / "run"
    args = ["simulate"] + [a for o in over for a in ("--set", o)] + ["--out", str(out)]
    assert cli.main(args) == 2
    assert needle in capsys.readouterr().err
    assert not out.exists()
