"""Running the sample points: every point is each scenario's batch of the paper's randomised
instances (the same draws at every point — common random numbers, so an elementary effect is
the factor's, not the draws'), run vmapped, metrics only.

The factors are numbers of :class:`vacjax.types.Params` and of the instances (the law's numbers,
the sensor and actuator timings, friction, noise, the believed masses), so every point of a
scenario runs on one compiled program: the delay lines are sized by the largest delay any point
asks for and a stage is compiled in where any point needs it. Only a static factor (a level of
``metrics.transient`` or ``sensor.accel``) selects another program. Scenarios that differ only
in the law options share one program too (:func:`vacjax.control.options.group`), and identical
rows (a point that moves only factors a scenario does not have) run once.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import time
from typing import Any, Callable

import jax
import numpy as np

from vacjax import compile_progress
from vacjax.control import options
from vacjax.setup import assemble
from vacjax.setup import config as config_lib
from vacjax.sim import rollout
from vacjax.studies.paper import run as paper_run

from . import spec as spec_lib

# The metrics the claims read (vacjax.studies.paper.claims): the rest of the accumulators is dead
# code XLA removes from the loop.
METRICS = ("vel_rmse", "vel_p95_abs", "pos_rmse", "chatter_tv", "chatter_hf", "overspeed_max",
           "passivity_violations", "diverged", "in_layer_frac")


@dataclasses.dataclass
class Row:
    """One distinct (scenario, configuration) of the study: its config, noise factors and the
    program Setup it runs on."""

    name: str
    cfg: config_lib.Config
    noise: tuple[float, float]
    setup: Any = None


@dataclasses.dataclass
class Throughput:
    rows: int = 0  # distinct (scenario, configuration) batches run
    instance_steps: int = 0
    run_s: float = 0.0
    compile_s: float = 0.0
    programs: int = 0

    @property
    def steps_per_s(self) -> float:
        return self.instance_steps / self.run_s if self.run_s > 0 else float("nan")


class Evaluator:
    """Runs sample points of a spec; keeps the compiled programs and the distinct rows already
    run, so the Sobol stage reuses the Morris stage's programs and any repeated row."""

    def __init__(self, spec: spec_lib.Spec, log: Callable = print, progress: bool = True):
        self.spec = spec
        self.cfgs = spec_lib.base_configs(spec)
        self.exp = spec_lib.experiment_like(self.cfgs)
        self.log = log
        self.progress = progress
        self.done: dict[tuple, dict[str, np.ndarray]] = {}  # row key → metrics (n,)
        self.throughput = Throughput()
        self._widened: dict[tuple, Any] = {}
        self._chunk: dict[Any, int] = {}  # program Setup → rows per call

    # -- rows ----------------------------------------------------------------------------------

    def _row(self, name: str, point) -> tuple[tuple, Row]:
        cfg = self.cfgs[name]
        mine = [(f, v) for f, v in point if spec_lib.applies(f, name, self.exp)]
        over = spec_lib.overrides(cfg, mine)
        noise = spec_lib.noise_std_scale(cfg, mine)
        key = (name, repr(sorted(over.items())), noise)
        return key, Row(name, cfg.replace(**over) if over else cfg, noise)

    def _setup(self, row: Row):
        s = assemble.setup_from_config(row.cfg, record_every=0)
        # sensor noise with zero std is an exact no-op, so every Gen3 scenario draws it and
        # scenarios that differ only in numbers share a program (as vacjax paper does)
        if row.cfg["sim.model"] == "gen3_planar3":
            s = dataclasses.replace(s, noisy=True)
        return s

    def _widen_key(self, row: Row, accel: str) -> tuple:
        # the scenarios with sensor/actuator/friction models widen together (one program for
        # Figs. 8–18: a stage compiled in with zero numbers leaves a row as it was), the others
        # each alone; the accelerometer model is a static choice
        return (row.cfg["sim.model"], "fidelity" if row.name in self.exp else row.name, accel)

    def _widen(self, rows: dict[tuple, Row]) -> None:
        """Each row's Setup with its sensor/actuator/friction stages widened to cover every row
        of its widening group (:meth:`_widen_key`) seen so far."""
        setups = {k: self._setup(r) for k, r in rows.items()}
        for k, r in rows.items():
            fid = setups[k].fidelity
            wk = self._widen_key(r, fid.accel)
            w = self._widened.get(wk, fid)
            self._widened[wk] = dataclasses.replace(
                w, accel_buffer=max(w.accel_buffer, fid.accel_buffer),
                accel_lag=w.accel_lag or fid.accel_lag, ft=w.ft or fid.ft,
                ft_buffer=max(w.ft_buffer, fid.ft_buffer),
                actuator_buffer=max(w.actuator_buffer, fid.actuator_buffer),
                actuator_lag=w.actuator_lag or fid.actuator_lag,
                friction=w.friction or fid.friction)
        for k, r in rows.items():
            r.setup = dataclasses.replace(
                setups[k], fidelity=self._widened[self._widen_key(r, setups[k].fidelity.accel)])

    def widen_for(self, points) -> None:
        """Size the programs for ``points`` too (call with every design before running any, so
        the Morris and the Sobol stages share their programs)."""
        rows = {}
        for point in points:
            for name in self.cfgs:
                key, row = self._row(name, point)
                rows.setdefault(key, row)
        self._widen(rows)

    # -- running -------------------------------------------------------------------------------

    def run(self, points, stage: str) -> list[dict[str, dict[str, np.ndarray]]]:
        """Per point {scenario: {metric: (n,)}}."""
        keys_of_points, todo = [], {}
        for point in points:
            keys = {}
            for name in self.cfgs:
                key, row = self._row(name, point)
                keys[name] = key
                if key not in self.done:
                    todo.setdefault(key, row)
            keys_of_points.append(keys)
        if todo:
            self._widen(todo)
            self._run_rows(todo, stage)
        return [{name: self.done[k] for name, k in keys.items()} for keys in keys_of_points]

    def _run_rows(self, todo: dict[tuple, Row], stage: str) -> None:
        n, seed = self.spec.instances, self.spec.seed
        groups = options.group({k: r.setup for k, r in todo.items()})
        batches = []
        for setup, keys in groups.items():
            P, I = [], []
            for k in keys:
                r = todo[k]
                inst = paper_run.draw_instances(r.cfg, n, seed)
                ft, acc = r.noise
                inst = inst.replace(ft_noise_std=np.asarray(inst.ft_noise_std) * np.float32(ft),
                                    acc_noise_std=np.asarray(inst.acc_noise_std)
                                    * np.float32(acc))
                I.append(jax.tree.map(np.asarray, inst))
                P.append(assemble.repeat_rows(assemble.params_from_config(r.cfg, host=True), n))
            P_all, I_all = assemble.concat_rows(P), assemble.concat_rows(I)
            rows = len(keys) * n
            # one call shape per program for the whole study: a later stage's rows wrap into
            # the first stage's calls instead of compiling the program again for a new shape
            chunk = self._chunk.setdefault(setup, min(self.spec.batch, rows))
            batches.append((setup, keys, P_all, I_all, rows, chunk))
        t0 = time.perf_counter()
        fns = self._compile(batches)
        self.throughput.compile_s += time.perf_counter() - t0
        total = sum(-(-rows // chunk) for *_, rows, chunk in batches)
        bar = compile_progress.bar(total=total, desc=f"{stage} points", unit="call",
                                   disable=not self.progress)
        t0 = time.perf_counter()
        for (setup, keys, P_all, I_all, rows, chunk), fn in zip(batches, fns):
            out = {m: [] for m in METRICS}
            for start in range(0, rows, chunk):
                idx = np.arange(start, start + chunk) % rows  # the last call padded by wrapping
                take = lambda a: a[idx]  # noqa: E731
                m = jax.device_get(fn(jax.tree.map(take, P_all), jax.tree.map(take, I_all)))
                keep = min(chunk, rows - start)
                for k in METRICS:
                    out[k].append(np.asarray(m[k])[:keep])
                bar.update(1)
            out = {k: np.concatenate(v) for k, v in out.items()}
            for j, key in enumerate(keys):
                self.done[key] = {k: v[j * n:(j + 1) * n] for k, v in out.items()}
            self.throughput.instance_steps += rows * setup.n_steps
        bar.close()
        self.throughput.run_s += time.perf_counter() - t0
        self.throughput.rows += len(todo)
        self.log(f"  {stage}: {len(todo)} distinct scenario batches of {n} instances in "
                 f"{len(batches)} programs, {time.perf_counter() - t0:.1f} s")

    def _compile(self, batches) -> list[Callable]:
        """The metrics-only program of each batch, compiled two at a time (one thread's
        tracing overlaps the other's XLA compile) and kept under its Setup and call shape."""
        def task(setup, P_all, I_all, chunk):
            fn = rollout.batched_run(setup, rollout.all_batched(P_all), rollout.all_batched(I_all),
                                     metrics_only=True, metric_names=METRICS)
            rows = jax.tree.leaves(P_all)[0].shape[0]
            sl = lambda a: a[np.arange(chunk) % rows]  # noqa: E731  (a call's shape)
            return compile_progress.compile_program(
                fn, jax.tree.map(sl, P_all), jax.tree.map(sl, I_all),
                key=("sensitivity", setup, chunk, compile_progress.signature(
                    (jax.tree.map(sl, P_all), jax.tree.map(sl, I_all)))),
                what=f"closed loop for {compile_progress.describe_batch(chunk, setup)}")

        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            futures = [pool.submit(task, setup, P_all, I_all, chunk)
                       for setup, _, P_all, I_all, _, chunk in batches]
            out = [f.result() for f in futures]
        self.throughput.programs = len({id(f) for f in out}) + self.throughput.programs
        return out

