"""Shared, session-scoped compiled rollouts: each distinct Setup costs a 5–20 s compile on the CI
CPU, so tests reuse a handful of runs instead of compiling their own."""

from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import time

import jax
import numpy as np
import pytest

import vacjax  # noqa: F401  (quiet mjx import)
from vacjax import compile_progress, provenance
from vacjax.setup import assemble
from vacjax.setup import config
from vacjax.sim import rollout
from vacjax.xla_flags import host_cores

# The tests use the context manager jax.enable_x64 (jax >= 0.8); jax 0.7, the declared floor,
# has it as jax.experimental.enable_x64 (removed in 0.9).
if not hasattr(jax, "enable_x64"):
    from jax.experimental import enable_x64 as _enable_x64

    jax.enable_x64 = _enable_x64

if os.environ.get("VACJAX_TEST_CACHE", "1") != "0":
    provenance.enable_compilation_cache()
compile_progress.collect_less()  # as the CLI does: the tests trace hundreds of programs

# The tests run on the devices JAX starts with; starting the backend here makes `vacjax
# --cpu-devices` (vacjax.xla_flags.apply_cpu_devices) in an in-process CLI test a no-op
# instead of a change of the device count halfway through the session.
jax.devices()

# `pytest -n auto` (pytest-xdist, the README's test command): one worker per core, at most
# WORKERS_MAX and one per WORKER_MEMORY of the host's memory. Each worker is a JAX process that
# compiles and keeps its own programs (the persistent cache shares the compiles): the suite's
# two workers peaked at 3.6 and 4.2 GB RSS on the 2-core CPU. On one core, with memory for only
# one, or where JAX's default backend is an accelerator, the tests run in this process.
WORKERS_MAX = 4
WORKER_MEMORY = 6 << 30  # bytes


def auto_workers(cores: int, memory: int | None) -> int:
    """Workers for ``-n auto`` on ``cores`` cores and ``memory`` bytes (None: unknown); 0 runs
    the tests in the controlling process."""
    n = min(cores, WORKERS_MAX)
    if memory is not None:
        n = min(n, memory // WORKER_MEMORY)
    return n if n > 1 else 0


def pytest_xdist_auto_num_workers(config):
    if os.environ.get("PYTEST_XDIST_AUTO_NUM_WORKERS"):
        return None  # the user's count: xdist reads it
    if jax.default_backend() != "cpu":
        return 0  # each worker would claim most of the accelerator's memory for itself
    try:
        memory = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, OSError, ValueError):
        memory = None
    return auto_workers(host_cores(), memory)


def _pinned_compiler() -> bool:
    """Whether this jaxlib is the one ``constraints.txt`` pins: the compiler that wrote the
    golden references and under which two programs' bits (compiled and eager, a traced option
    and its static program) were measured equal. Those bits are the compiler's, not the model's
    (jaxlib 0.11 rounds some float32 operations of the same programs one ulp differently), so
    under another jaxlib those tests hold the results to float32 rounding instead."""
    import jaxlib

    pins = pathlib.Path(__file__).parent.parent / "constraints.txt"
    if not pins.exists():
        return False
    wanted = {line.split("==")[0].strip(): line.split("==")[1].strip()
              for line in pins.read_text().splitlines() if "==" in line and line[0] != "#"}
    return wanted.get("jaxlib") == jaxlib.__version__


PINNED_COMPILER = _pinned_compiler()
# Agreement of two programs' float32 results under a jaxlib other than the pinned one, relative
# to a signal's largest magnitude: the golden references' tolerance for the 7-DoF arm, whose
# fusion follows its carry's layout (chattering accelerations carry their rounding furthest).
OTHER_COMPILER_ATOL_OF_MAX = 1e-3


def assert_close_to_rounding(a, b, name, *, rtol: float, atol_of_max: float) -> None:
    """``a`` equals ``b`` to float32 rounding carried through a closed loop: within ``rtol``
    or ``atol_of_max`` of ``b``'s largest magnitude, with NaN (failed instances) in the same
    places."""
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=name)
    scale = np.nanmax(np.abs(b)) if np.any(np.isfinite(b)) else 0.0
    np.testing.assert_allclose(a, b, rtol=rtol, atol=atol_of_max * scale, err_msg=name)


def run_config(cfg, record_every=1):
    setup, params, inst = assemble.from_config(cfg, record_every=record_every)
    metrics, traj = rollout.rollout(setup, params, inst)
    metrics = {k: float(v) if np.ndim(v) == 0 else np.asarray(v) for k, v in metrics.items()}
    traj = {k: np.asarray(v) for k, v in traj.items()} if traj is not None else None
    return cfg, metrics, traj


@pytest.fixture(scope="session")
def push_exact():
    """The paper's push (Fig. 5a) on gen3_planar3 with the exact model, no noise, proposed
    surface and a saturation layer φ = 0.1 — the reference closed loop."""
    cfg = config.load(
        "paper-fig5-proposed",
        overrides={
            "plant.mass_error_scale": 0.0,
            "controller.bound": "corrected",
            "sim.duration": 7.0,
        },
    )
    return run_config(cfg, record_every=5)


@pytest.fixture(scope="session")
def variable_layer():
    """Fig. 7's variable boundary layer under the large mass error (2 s)."""
    cfg = config.load("paper-fig7", overrides={"sim.duration": 3.2, "controller.bound": "corrected"})
    return run_config(cfg, record_every=1)


@pytest.fixture(scope="session")
def following():
    """Human-following with variable stiffness and AFC (Fig. 8c), 3 s."""
    cfg = config.load("paper-fig8-following", overrides={"sim.duration": 3.0})
    return run_config(cfg, record_every=2)


@pytest.fixture(scope="session")
def small_spec():
    """``sweeps/small.toml`` (2 × 2 grid × 32 instances, 0.3 s, chunk 16): one compiled program."""
    import pathlib

    from vacjax.studies import sweep

    return sweep.load_spec(pathlib.Path(__file__).resolve().parents[1] / "sweeps" / "small.toml")


@pytest.fixture(scope="session")
def small_store(small_spec, tmp_path_factory):
    """A complete, undamaged store of ``small_spec`` (read only: copy it to damage it)."""
    from vacjax.studies import sweep

    store = tmp_path_factory.mktemp("sweep") / "full.zarr"
    sweep.run_sweep(small_spec, store, progress=False)
    return store


_ROOT = pathlib.Path(__file__).resolve().parents[1]


def kill_when(cmd, ready, env=None, timeout=240.0):
    """Start ``cmd``, SIGKILL it as soon as ``ready()`` is true (polled every ms)."""
    proc = subprocess.Popen(cmd, cwd=_ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    try:
        while proc.poll() is None and time.monotonic() - t0 < timeout:
            if ready():
                proc.send_signal(signal.SIGKILL)
                break
            time.sleep(0.001)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    return proc.returncode


# The default run stays within five minutes on a 2-core CPU with an empty compilation cache:
# these tests each compile programs of their own for ~5 s or more there, and a cheaper test of
# the default run covers the same code path (the planar golden scenarios hold the step bit for
# bit; the 7-DoF arm's dynamics are held to MuJoCo C). They run in the slow stage
# (`pytest -m slow`, CI's second stage). Node ids, matched as prefixes.
SLOW_STAGE = (
    # golden scenarios: the 7-DoF arm and the variants of a planar path another one covers
    *(f"tests/test_golden.py::test_scenario_matches_reference_bit_for_bit[{name}]" for name in (
        "gen3-spatial-following", "gen3-spatial-leading", "paper-fig18", "human-reach",
        "paper-fig14", "paper-fig13", "paper-fig8-following-noafc", "paper-fig8-leading",
        "paper-fig5-constant", "paper-fig1f", "paper-fig3b", "paper-fig2", "paper-fig3c")),
    "tests/test_sweep.py::test_traced_options_sweep_equals_one_program_per_option",
    "tests/test_sweep.py::test_dry_run_prints_plan_and_creates_nothing",
    "tests/test_sweep.py::test_a_failure_launching_the_next_call_keeps_the_current_one",
    "tests/test_sweep.py::test_a_subset_of_metrics_matches_the_full_program",
    "tests/test_store.py::test_lanes_that_wrap_keep_the_bits",
    "tests/test_store.py::test_chunk_size_does_not_change_results[1]",
    "tests/test_human.py::test_new_keys_batch_under_vmap",
    "tests/test_human.py::test_oscillation_index_relaxed_vs_stiff",
    "tests/test_human.py::test_ft_samples_of_the_human_are_held_and_late",
    "tests/test_human.py::test_torque_latency_with_the_human",
    "tests/test_paper.py::test_recordings_batched_per_program_equal_one_by_one",
    "tests/test_law.py::test_super_twisting_chatters_less_than_the_sign_law_at_equal_tracking",
    "tests/test_law.py::test_admittance_ct_error_grows_with_the_mass_error",
    "tests/test_law.py::test_fixed_admittance_with_ft_smoothing_and_ideal_inner_loop",
    "tests/test_bench.py::test_cpu_devices_shard_the_closed_loop_and_the_physics",
    "tests/test_bench.py::test_the_closed_loop_runs_a_sweeps_program",
    "tests/test_bench.py::test_roofline_reports_cost_bandwidth_and_the_ceilings_they_imply",
    "tests/test_bench.py::test_step_cost_is_per_instance",
    "tests/test_options.py::test_traced_options_equal_each_rows_static_program[names1",
    "tests/test_options.py::test_traced_options_equal_each_rows_static_program[names2",
    "tests/test_plant.py::test_every_matrix_product_of_the_closed_loop_asks_for_full_float32",
    "tests/test_plant.py::test_per_instance_masses_match_compiled_models_and_loop[gen3]",
    "tests/test_fidelity.py::test_rows_bound_meets_reaching_on_every_row",
    "tests/test_fidelity.py::test_friction_only_dissipates",
    "tests/test_own_arm.py::test_dynamics_equal_mujoco_c[chain-gen3_menagerie]",
    "tests/test_own_arm.py::test_dynamics_equal_mujoco_c[mjx-gen3_menagerie]",
    "tests/test_own_arm.py::test_dynamics_equal_mujoco_c[mjx-ur5e_dh]",
    "tests/test_xla_flags.py::test_no_ynnpack_fusions_by_default_and_the_users_choice_wins",
    "tests/test_xla_flags.py::test_cpu_devices_after_the_backend_started_change_nothing",
    "tests/test_xla_flags.py::test_cpu_devices_one_per_core_unless_the_user_chose",
    "tests/test_rollout.py::test_sub_batches_share_the_unbatched_fields_and_keep_each_lanes_bits",
    "tests/test_spatial.py::test_null_space_torque_does_not_disturb_task",
    "tests/test_spatial.py::test_exact_model_imposes_equivalent_acceleration_against_gravity",
    "tests/test_spatial.py::test_operational_dynamics_match_mujoco_c",
    "tests/test_spatial.py::test_null_space_projector_is_dynamically_consistent",
    "tests/test_spatial.py::test_null_space_torque_is_the_projector_applied",
    "tests/test_options.py::test_traced_options_equal_each_rows_static_program",
    "tests/test_bench.py::test_json_has_every_key",
    "tests/test_bench.py::test_every_implementation_measured_and_ratios_consistent",
    "tests/test_chain.py::test_chain_frames_equal_mjx_pipeline[gen3]",
    "tests/test_chain.py::test_state_terms_same_on_either_pipeline[gen3_planar3]",
    "tests/test_sweep.py::test_calls_spanning_cells_equal_one_chunk_per_call_bit_for_bit",
    "tests/test_api.py::test_metric_gradients_match_finite_differences",
    "tests/test_store.py::test_chunk_size_does_not_change_results",
    "tests/test_sharding.py::test_two_processes_equal_one",
    "tests/test_golden.py::test_scenario_matches_reference_bit_for_bit[paper-fig16]",
    "tests/test_golden.py::test_scenario_matches_reference_bit_for_bit[human-stiffen]",
    "tests/test_randomize.py::test_configs_differing_in_gains_share_one_draw_program_and_others",
    "tests/test_paper.py::test_drawing_in_workers_returns_each_figure_in_order",
)


@pytest.hookimpl(tryfirst=True)  # before `-m 'not slow'` deselects
def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.nodeid.startswith(SLOW_STAGE):
            item.add_marker(pytest.mark.slow)
