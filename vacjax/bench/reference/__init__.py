"""The same SMC-VAC control law in NumPy over native MuJoCo C: the baselines of ``vacjax bench``.

Three implementations a user could write instead of vacjax, all float64, all running exactly the
law of :func:`vacjax.sim.rollout.step` (sensors, variable damping with the power envelope, admittance,
proposed/velocity/conventional surface, reachability gain with the chosen bound, variable
boundary layer with its exact discretisation, acceleration feedback through the same filters,
damped-least-squares task dynamics, null-space posture torque, torque saturation, the human
wrench Jᵀ f_h on the plant, semi-implicit Euler):

* (c) :func:`run_reference` — one instance at a time: an ``MjData`` per instance for the true
  plant (``mj_step1`` → law → ``qfrc_applied`` → ``mj_step2``: with ``integrator="Euler"`` and no
  joint damping that is exactly vacjax's semi-implicit Euler), a second ``MjData`` for the
  believed model (``mj_kinematics``, ``mj_comPos``, ``mj_crb``, ``mj_comVel``, ``mj_rne``),
  ``mj_fullM``, ``mj_jacSite``, ``mj_jacDot``. :func:`run_reference_parallel` runs it with one
  process per core.
* (d) :class:`BatchPeer` — ``mujoco.batch.Batch`` (a C thread pool) for the plant (``step``)
  and for the believed model (``forward`` at the plant's state), per-simulation link masses, and the law vectorised over instances in NumPy. J and J̇q̇ are built from the bound
  ``cdof``/``cdof_dot``/``cvel``/``subtree_com`` exactly as ``mj_jac``/``mj_jacDot`` do.
* (e) :func:`run_batch_physics` — ``mujoco.batch`` stepping alone (no controller), the native floor.

Not reproduced here (they are not part of the control law): the SPEC §7 metrics, divergence
freezing and sensor noise (the benchmark and the agreement test run noise-free).

This package imports neither JAX nor vacjax's JAX modules at call time of the workers: the law's
numbers come in as NumPy arrays (:func:`law_from_vacjax`, :func:`instances_to_numpy`).

Files: ``law`` (the law and the instances as NumPy), ``linalg`` (small batched linear algebra),
``forces`` (f_h(t)), ``task`` (task coordinates and task-space dynamics), ``filters``, ``step``
(one control step), ``models`` (MuJoCo C models with per-instance masses), ``one_at_a_time``
(c), ``batch`` (d) and (e).
"""

from __future__ import annotations

from .batch import (BatchPeer, batch_available, mj_batch, run_batch_peer,
                    run_batch_physics)
from .filters import ZETA
from .forces import force
from .law import (INSTANCE_FIELDS, PARAM_FIELDS, PROFILE_FIELDS, ROW_INDEX, Law,
                  instances_to_numpy, law_from_vacjax, take)
from .models import scaled_model
from .one_at_a_time import make_pool, run_reference, run_reference_parallel
from .step import LawState, law_step
from .task import task_dynamics, task_position

__all__ = [
    "BatchPeer", "INSTANCE_FIELDS", "Law", "LawState", "PARAM_FIELDS", "PROFILE_FIELDS",
    "ROW_INDEX", "ZETA", "batch_available", "force", "instances_to_numpy", "law_from_vacjax",
    "law_step", "make_pool", "mj_batch", "run_batch_peer", "run_batch_physics", "run_reference",
    "run_reference_parallel", "scaled_model", "take", "task_dynamics", "task_position",
]
