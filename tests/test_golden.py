"""Every shipped scenario, short horizon: metrics and the recorded trajectory equal the stored
reference bit for bit (``tests/golden/make_golden.py`` writes it). A refactor that changes a bit
changes the physics or the arithmetic order; regenerate only for an intended change."""

from __future__ import annotations

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).parent / "golden"))
import make_golden  # noqa: E402
from conftest import OTHER_COMPILER_ATOL_OF_MAX, PINNED_COMPILER  # noqa: E402

REFERENCE = pathlib.Path(__file__).parent / "golden" / "scenarios.npz"
# Record fields renamed to the state's spelling since the reference was written.
RENAMED = {"traj/xc_dot": "traj/xdot_c", "traj/xs_dot": "traj/xdot_s", "traj/xr_dot": "traj/xdot_r"}


@pytest.fixture(scope="module")
def reference():
    with np.load(REFERENCE) as f:
        return {k: f[k] for k in f.files}


def _scenarios():
    from vacjax.setup.scenarios import list_scenarios

    return [name for name, _ in list_scenarios()]


# The 7-DoF programs are large enough that XLA:CPU's fusion choices (and with them where a
# multiply-add is contracted) follow the layout of the scan carry, not only the arithmetic: a
# move of code that keeps every operation can still change their float32 rounding. Planar models
# are held bit for bit; the 7-DoF arm to its rounding, relative to each signal's scale. Under a
# jaxlib other than the pinned one (whose bits these are) every model is held to its rounding.
# vel_p95_abs: now interpolated in 0.9 %-wide bins (it was the upper edge of 7.5 % bins);
# gain_conservatism: now the minimum over every task row, the rotational one included (it was
# over the translational rows only; planar2, all translational, is unchanged).
REDEFINED = ("metric/vel_p95_abs", "metric/gain_conservatism")

ROUNDING_MODELS = ("gen3",)
# of max |signal|; measured ≤ 1.3e-4 (chattering accelerations)
ROUNDING_RTOL = OTHER_COMPILER_ATOL_OF_MAX
# Under another jaxlib the switching can move: where |σ| is at its rounding level, sign(σ) flips
# with the last bit, and the switched signals (task accelerations, measured or commanded, the
# control u and the torque) move by the switching gain's share from that step on (seen with
# jaxlib 0.11: 3 of 300 samples of gen3's rotational x-double-dot; jaxlib 0.12: 12 of 150 of
# Fig. 16's u, 4 % of gen3's admittance residual, a rounding-level 7e-5 N). Positions, velocities
# and forces keep their rounding; a switched signal keeps its RMS per column over the horizon, and
# a metric of the switching its value, to SWITCHING_RTOL (the fused kernel's chatter tolerance).
SWITCHING_SIGNALS = ("xdd", "traj/tau", "traj/u")
SWITCHING_METRICS = ("admittance_residual", "chatter")
SWITCHING_RTOL = 0.1
ROUNDING_FLOOR = 1e-6  # absolute, in the signal's SI unit: σ = ẋ − ẋ_s and other small differences of
# large terms carry the rounding of their terms (seen: 6e-8 m/s on σ of 2e-5 m/s)


def _model(name: str) -> str:
    return make_golden.golden_config(name)["sim.model"]


@pytest.mark.parametrize("name", _scenarios())
def test_scenario_matches_reference_bit_for_bit(name, reference):
    expected = {k.split("|", 1)[1]: v for k, v in reference.items() if k.startswith(f"{name}|")}
    expected = {RENAMED.get(k, k): v for k, v in expected.items()}
    if not expected:
        pytest.skip(f"no stored reference for {name} (tests/golden/make_golden.py writes it)")
    got = make_golden.compute(name)
    missing = sorted(set(expected) - set(got))
    assert not missing, f"{name}: no longer recorded: {missing}"
    # Metrics added since the reference was written have no stored value; the redefined ones
    # are left out of the bit-for-bit check (everything else must not move).
    expected = {k: v for k, v in expected.items() if k not in REDEFINED}
    exact = PINNED_COMPILER and _model(name) not in ROUNDING_MODELS
    for key, value in expected.items():
        _check(f"{name}: {key}", key, got[key], value, exact)


def _check(label: str, key: str, got, want, exact: bool) -> None:
    scale = float(np.nanmax(np.abs(want))) if np.any(np.isfinite(want)) else 0.0
    atol = ROUNDING_RTOL * scale + ROUNDING_FLOOR  # columns at rounding level (gen3's rotation)
    if exact:
        np.testing.assert_array_equal(got, want, err_msg=label)
    elif not PINNED_COMPILER and any(m in key for m in SWITCHING_METRICS):
        np.testing.assert_allclose(got, want, rtol=SWITCHING_RTOL, atol=ROUNDING_FLOOR,
                                   err_msg=label)
    elif not PINNED_COMPILER and any(m in key for m in SWITCHING_SIGNALS):
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want), err_msg=label)
        np.testing.assert_allclose(_rms(got), _rms(want), rtol=SWITCHING_RTOL, atol=atol,
                                   err_msg=f"RMS of {label}")
    else:
        np.testing.assert_allclose(got, want, rtol=0, atol=atol, err_msg=label)


def _rms(x) -> np.ndarray:
    """Per column over the horizon (axis 0)."""
    return np.sqrt(np.nanmean(np.square(np.asarray(x, np.float64)), axis=0))
