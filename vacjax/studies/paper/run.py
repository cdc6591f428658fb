"""Running the paper's scenarios: the randomised instances, the recording programs compiled
two at a time, and every scenario's per-instance metrics and recorded trajectories
(:class:`Result`)."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from vacjax import compile_progress, provenance, types
from vacjax.control import options
from vacjax.setup import assemble
from vacjax.setup import config as config_lib
from vacjax.setup import randomize
from vacjax.sim import programs, rollout
from vacjax.setup.scenarios import paper as ps
from vacjax.studies import sharding

from .result import Result


QUICK_DURATION = {"planar2": 0.6, "gen3_planar3": 0.6}  # s
QUICK_INSTANCES = 8
QUICK_DPI = 100  # PNG resolution of a quick run's gallery


def load_configs(names, quick: bool) -> dict[str, config_lib.Config]:
    cfgs = {}
    for name in names:
        cfg = config_lib.load(name)
        if quick:
            cfg = cfg.replace(**{"sim.duration": QUICK_DURATION[cfg["sim.model"]]})
        cfgs[name] = cfg
    return cfgs


# The F/T noise of the paper's distribution (ps.FT_NOISE, ps.RANDOM_EXP) is stated per sample at
# the FT 300-S's 100 Hz: a one-sided density of σ/√(f/2) = 0.0141 N/√Hz at σ = 0.1 N. A reading
# that samples the F/T sensor at another rate f_s keeps that density, σ·√(f_s/f): the idealised
# reading (a sample every 1-ms step) gets 0.316 N per sample and the same in-band noise per √Hz as
# the experiment-like one, instead of a tenth of its noise power.
FT_NOISE_RATE = 100.0  # Hz


def ft_noise_density(std: float = ps.FT_NOISE) -> float:
    """N/√Hz of a per-sample F/T noise std stated at :data:`FT_NOISE_RATE`."""
    return std / math.sqrt(FT_NOISE_RATE / 2.0)


def draw_instances(cfg: config_lib.Config, n: int, seed: int) -> types.Instance:
    """N randomised instances of a paper scenario (same keys for every scenario, so comparisons
    between scenarios are paired). The controller keeps the configured believed masses while the
    true masses are jittered: the model is fixed, the world varies. The F/T noise keeps its
    density at the config's F/T sample rate (:data:`FT_NOISE_RATE`)."""
    inst = randomize.draw_batch(cfg, ps.distribution(cfg.scenario), _keys(n, seed))
    nominal = assemble.instance_from_config(cfg, host=True)
    rate = cfg["sensor.ft_rate_hz"] or 1.0 / cfg["sim.dt"]
    out = inst.replace(model_scale=jnp.broadcast_to(nominal.model_scale, inst.model_scale.shape))
    if rate != FT_NOISE_RATE:
        out = out.replace(ft_noise_std=inst.ft_noise_std
                          * np.float32(math.sqrt(rate / FT_NOISE_RATE)))
    return out


def _keys(n: int, seed: int) -> jax.Array:
    return randomize.cell_keys(seed, 0, np.arange(n))


def _setup(cfg, record_every):
    s = assemble.setup_from_config(cfg, record_every=record_every)
    # Sensor noise with zero std is an exact no-op (x + 0·n), so every Gen3 scenario draws it and
    # the simulation and experiment-like scenarios that differ only in numbers share a program.
    return dataclasses.replace(s, noisy=True) if cfg["sim.model"] == "gen3_planar3" else s


def _recording_task(setup, params, inst, opt_level):
    """The recording program (metrics and trajectories of a batch): a thunk that lowers and
    compiles it, run in a worker thread — one thread's tracing (which holds the interpreter)
    overlaps the other's XLA compile (which does not)."""
    def one(p, i):
        m, traj, _ = rollout.run(setup, p, i)
        return m, traj

    fn = jax.jit(jax.vmap(one, in_axes=(rollout.all_batched(params), rollout.all_batched(inst))))
    opts = {} if opt_level is None else {"xla_backend_optimization_level": opt_level}
    n = jax.tree.leaves(inst)[0].shape[0]
    what = f"closed loop for {compile_progress.describe_batch(n, setup)}"
    return lambda: compile_progress.compile_program(fn, params, inst, what=what,
                                                    compiler_options=opts)


def _metrics_program(setup, P_all, I_all, devices, rows):
    """The metrics-only program of a group's instances (kept under the Setup and batch)."""
    batch = rollout.batched_run(setup, rollout.all_batched(P_all), rollout.all_batched(I_all),
                                metrics_only=True, devices=devices)
    on = f" on {devices} devices" if devices else ""
    return compile_progress.compile_program(
        batch, P_all, I_all, key=("paper", setup, rows, devices),
        what=f"closed loop for {compile_progress.describe_batch(rows, setup)}{on}")


def check_memory(cfgs: dict[str, config_lib.Config], n: int) -> None:
    """Refuse ``--instances n`` where a call of some program would not fit this machine: each
    group's instances run as one batch (:func:`_plan`), on the program with its options traced."""
    from vacjax.studies import sweep

    groups = options.group({name: _setup(cfg, 0) for name, cfg in cfgs.items()})
    for setup, names in groups.items():
        sweep.check_batch_memory("--instances", n, cfgs[names[0]], setup=setup,
                                 rows=len(names) * (n + 1))


@dataclasses.dataclass
class _Plan:
    """The batches of one :func:`run_all`: scenarios grouped by program, each scenario's draws,
    Params and recording batch, and each group's metrics-only batch (None in a quick run)."""

    groups: dict[types.Setup, list[str]]
    draws: dict[str, types.Instance]
    params: dict[str, types.Params]
    # one recording batch per scenario, or per group where batched: names → (setup, P, I), each
    # name's rows a block of 1 + k (its nominal instance, then its first k draws)
    recording: dict[tuple[str, ...], tuple]
    metrics: dict[types.Setup, tuple | None]  # setup → (Params, Instance, devices, rows)
    k: int


# The program Setups planned in this process: a later run (the idealised reading, an ablation)
# whose group one of them serves runs on it, so it reuses that program and its rows are computed
# by the very program of the runs they are compared with.
_PLANNED: list[types.Setup] = []


def batch_recordings() -> bool:
    """Whether a group's recordings run as one batch (:func:`sharding.launch_bound`): a
    recording's bits would otherwise depend on the group it ran in."""
    return sharding.launch_bound()


def _plan(cfgs, n: int, n_record: int, seed: int, quick: bool,
          together: bool | None = None) -> _Plan:
    # scenarios that differ only in the law options share one program (those options traced)
    groups: dict[types.Setup, list[str]] = options.group(
        {name: _setup(cfg, 0) for name, cfg in cfgs.items()}, known=_PLANNED)
    _PLANNED.extend(s for s in groups if s not in _PLANNED)
    randomize.prepare_draws([(cfg, ps.distribution(cfg.scenario)) for cfg in cfgs.values()],
                            _keys(n, seed))
    draws = {name: draw_instances(cfg, n, seed) for name, cfg in cfgs.items()}
    params = {name: assemble.params_from_config(cfg, host=True) for name, cfg in cfgs.items()}
    k = n if quick else n_record
    together = batch_recordings() if together is None else together
    recording, metrics = {}, {}
    for setup, names in groups.items():
        rec_setup = dataclasses.replace(setup, record_every=1)
        blocks = {}
        for name in names:
            nominal = assemble.repeat_rows(
                assemble.instance_from_config(cfgs[name], host=True), 1)
            inst = assemble.concat_rows([nominal, jax.tree.map(lambda a: a[:k], draws[name])])
            blocks[name] = (assemble.repeat_rows(params[name], 1 + k), inst)
        for part in ([names] if together else [[name] for name in names]):
            recording[tuple(part)] = (
                rec_setup, assemble.concat_rows([blocks[name][0] for name in part]),
                assemble.concat_rows([blocks[name][1] for name in part]))
        metrics[setup] = None
        if not quick and n > k:
            # every instance of every scenario of the group in one metrics-only call: one batch
            # fills a GPU (and runs faster than the recording program on a CPU)
            rows = len(names) * n
            # several GPUs, or vacjax --cpu-devices: one device's metrics to float32 rounding
            metrics[setup] = (
                assemble.concat_rows([assemble.repeat_rows(params[name], n) for name in names]),
                assemble.concat_rows([draws[name] for name in names]),
                sharding.even_devices(rows), rows)
    return _Plan(groups, draws, params, recording, metrics, k)


def _recording_key(setup, P, I, opt_level):
    return ("paper-record", setup, opt_level, compile_progress.signature((P, I)))


def prepare(plans, quick: bool, progress: bool = True) -> None:
    """Compile every program the ``plans`` need that is not compiled yet, two at a time, and
    keep them for the life of the process under the Setup and the batch's shapes: later runs
    that change numbers only (the idealised reading, the ablations) reuse them."""
    opt_level = 0 if quick else None
    todo = {}
    for plan in plans:
        for setup, P, I in plan.recording.values():
            key = _recording_key(setup, P, I, opt_level)
            if programs.get(key) is None and key not in todo:
                todo[key] = _recording_task(setup, P, I, opt_level)
        for setup, batch in plan.metrics.items():
            if batch is not None:
                P_all, I_all, devices, rows = batch
                key = ("metrics", setup, rows, devices, compile_progress.signature((P_all, I_all)))
                if programs.get(key) is None and key not in todo:
                    todo[key] = lambda a=(setup, P_all, I_all, devices, rows): _metrics_program(*a)
    if not todo:
        return
    bar = compile_progress.bar(total=len(todo), desc="compiling", unit="program",
                               disable=not progress)
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        futures = {key: pool.submit(build) for key, build in todo.items()}
        for _ in concurrent.futures.as_completed(futures.values()):
            bar.update(1)
    bar.close()
    for key, future in futures.items():
        programs.cached(key, future.result)


def run_all(cfgs: dict[str, config_lib.Config], n: int, n_record: int, seed: int, quick: bool,
            log=print, progress: bool = True, prepare_also=(),
            together: bool | None = None) -> dict[str, Result]:
    """Run every scenario: metrics of ``n`` instances (batched per shared Setup) and trajectories
    of the nominal instance plus ``n_record`` draws (batched per Setup too where ``together``;
    default :func:`batch_recordings`). The programs of the config sets ``prepare_also`` are
    compiled alongside (for runs that follow)."""
    plan = _plan(cfgs, n, n_record, seed, quick, together)
    log(f"vacjax paper: {len(cfgs)} scenarios in {len(plan.groups)} compiled groups, "
        f"{n} instances each ({n_record} recorded) on {provenance.device()}")
    t0 = time.perf_counter()
    others = [_plan(c, n, n_record, seed, quick, together) for c in prepare_also if c]
    prepare([plan, *others], quick, progress)
    log(f"  programs ready in {time.perf_counter() - t0:.1f} s")
    opt_level = 0 if quick else None
    k = plan.k

    results: dict[str, Result] = {}
    bar = compile_progress.bar(total=len(cfgs), desc="paper scenarios", unit="scenario",
                               disable=not progress)
    for setup, names in plan.groups.items():
        bar.set_postfix_str(", ".join(n.removeprefix("paper-") for n in names)[:40])
        t0 = time.perf_counter()
        recorded = {}
        for part, (rec_setup, P, I) in plan.recording.items():
            if part[0] not in names:
                continue
            fn = programs.get(_recording_key(rec_setup, P, I, opt_level))
            m, traj = jax.device_get(fn(P, I))
            for j, name in enumerate(part):  # each scenario's block of 1 + k rows
                rows = slice(j * (1 + k), (j + 1) * (1 + k))
                recorded[name] = ({key: np.asarray(v)[rows][1:] for key, v in m.items()},
                                  {key: np.asarray(v)[rows] for key, v in traj.items()})
        everything = None
        if plan.metrics[setup] is not None:
            P_all, I_all, devices, rows = plan.metrics[setup]
            fn = programs.get(("metrics", setup, rows, devices,
                               compile_progress.signature((P_all, I_all))))
            everything = {key: np.asarray(v) for key, v in fn(P_all, I_all).items()}
        for j, name in enumerate(names):
            sub_m, traj = recorded[name]
            full = ({key: v[:n] for key, v in sub_m.items()} if everything is None
                    else {key: v[j * n:(j + 1) * n] for key, v in everything.items()})
            results[name] = Result(cfgs[name], full, traj, sub_m)
        bar.update(len(names))
        runs = len(names) * (1 + k + (0 if everything is None else n))
        bar.write(f"  {', '.join(names)}: {runs} instance runs in "
                  f"{time.perf_counter() - t0:.1f} s", file=sys.stderr)
    bar.close()
    return results
