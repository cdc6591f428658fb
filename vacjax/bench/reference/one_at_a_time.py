"""(c): the reference one instance at a time, an ``MjData`` for the true plant and one for the
believed model, and the same on every core with one worker process per core."""

from __future__ import annotations

import os
import time

import mujoco
import numpy as np

from .law import Law, take
from .models import _load, _model_facts, scaled_model
from .step import LawState, law_step
from .task import task_position


def run_reference(law: Law, inst: dict[str, np.ndarray], n_steps: int, record: bool = False):
    """Simulate one (unbatched) instance with MuJoCo C, step by step.

    Returns (final qpos, recorded q (n_steps, nv) or None, wall seconds of the loop).
    """
    mj = _load(law.model)
    site, body, links = _model_facts(mj)
    m_true = scaled_model(mj, links, inst["true_scale"])
    m_hat = scaled_model(mj, links, inst["model_scale"])
    d = mujoco.MjData(m_true)
    dh = mujoco.MjData(m_hat)
    nv = mj.nv
    rows = law.rows
    d.qpos[:] = inst["q0"]
    d.qvel[:] = 0.0
    jacp, jacr = np.zeros((3, nv)), np.zeros((3, nv))
    jdp, jdr = np.zeros((3, nv)), np.zeros((3, nv))
    H_hat = np.zeros((nv, nv))
    bias_hat = np.zeros(nv)
    qs = np.zeros((n_steps, nv)) if record else None
    st = None
    t0 = time.perf_counter()
    for k in range(n_steps):
        mujoco.mj_step1(m_true, d)  # position + velocity stages at (q, q̇): kinematics, J, J̇
        mujoco.mj_jacSite(m_true, d, jacp, jacr, site)
        point = d.site_xpos[site]
        mujoco.mj_jacDot(m_true, d, jdp, jdr, point, body)
        J = np.concatenate([jacp, jacr])[rows]
        Jdq = np.concatenate([jdp, jdr])[rows] @ d.qvel
        R = d.site_xmat[site].reshape(3, 3)
        if k == 0:
            R0 = R.copy()
        x = task_position(law, point, R, R0)
        # believed model at the measured state: only the stages H and C q̇ + G need
        dh.qpos[:] = d.qpos
        dh.qvel[:] = d.qvel
        mujoco.mj_kinematics(m_hat, dh)
        mujoco.mj_comPos(m_hat, dh)
        mujoco.mj_crb(m_hat, dh)
        mujoco.mj_comVel(m_hat, dh)
        mujoco.mj_rne(m_hat, dh, 0, bias_hat)
        mujoco.mj_fullM(m_hat, dh, H_hat)
        if st is None:
            st = LawState(law, x, J @ d.qvel)
        if record:
            qs[k] = d.qpos
        tau, f_true = law_step(law, st, inst, d.qpos, d.qvel, d.qacc, x, J, Jdq, H_hat, bias_hat)
        d.qfrc_applied[:] = tau + J.T @ f_true  # human wrench at the handle
        mujoco.mj_step2(m_true, d)  # acceleration, semi-implicit Euler
    wall = time.perf_counter() - t0
    return d.qpos.copy(), qs, wall


def _reference_worker(args):
    """Run a share of the instances; returns (steps, seconds inside the stepping loops)."""
    law, insts, n_steps = args
    _load(law.model)  # import and compile the model outside the timed loops
    count = len(insts["q0"])
    wall = 0.0
    for i in range(count):
        wall += run_reference(law, take(insts, i), n_steps)[2]
    return count * n_steps, wall


def run_reference_parallel(law: Law, insts: dict[str, np.ndarray], n_steps: int,
                           processes: int | None = None, pool=None) -> dict[str, float]:
    """(c) on every core: the instances split over ``processes`` worker processes.

    Returns {'steps_per_s', 'steps', 'wall_s', 'processes'}; the wall time is the slowest
    worker's own loop time (process start-up is not counted)."""
    processes = processes or os.cpu_count() or 1
    count = len(insts["q0"])
    processes = max(1, min(processes, count))
    chunks = [take(insts, idx) for idx in np.array_split(np.arange(count), processes)]
    jobs = [(law, c, n_steps) for c in chunks]
    if processes == 1 and pool is None:
        results = [_reference_worker(jobs[0])]
    else:
        own = pool is None
        if own:
            pool = make_pool(processes)
        try:
            results = pool.map(_reference_worker, jobs)
        finally:
            if own:
                pool.close()
                pool.join()
    steps = sum(r[0] for r in results)
    wall = max(r[1] for r in results)
    return {"steps_per_s": steps / wall, "steps": steps, "wall_s": wall, "processes": processes}


def make_pool(processes: int):
    """A spawn-context pool (the parent runs JAX threads; fork would copy their locks), with
    single-threaded BLAS in the workers (their matrices are 3×3 to 7×7)."""
    import multiprocessing

    old = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    os.environ.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    try:
        pool = multiprocessing.get_context("spawn").Pool(processes)
        pool.map(_noop, range(processes))  # start every worker now (imports), outside timings
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return pool


def _noop(i):
    return i
