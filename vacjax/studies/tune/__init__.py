"""``vacjax tune SPEC.toml --out DIR``: gradient descent on controller gains through the batched
closed loop (SPEC §5 gains, §7 metrics; paper eq. 31, 48–52) — the spec, the differentiable
objective (a scan of :func:`vacjax.sim.rollout.step` with a loss accumulator, in
``jax.checkpoint`` segments), the optax loop with resumable checkpoints, and the held-out
evaluation. The spec format, parametrisations and objective are in docs/tune.md.

Files: ``trainable`` (what can be trained and its parametrisation), ``spec`` (the tuning spec),
``objective`` (the differentiable loss), ``risk`` (CVaR, worst case and the augmented
Lagrangian of the constraints), ``optimizer`` (the optax update), ``training`` (the
loop with checkpoints), ``outputs`` (gains, config, history, loss plot), ``heldout`` (the
held-out evaluation), ``study`` (train, then write and evaluate), ``command`` (``vacjax tune``).
"""

from __future__ import annotations

from .command import main, register
from .heldout import MIN_CI_SAMPLES, bootstrap_mean, evaluate, heldout_summary
from .objective import (TERMS, LossAcc, _Static, _weights, batch_terms, combine, instance_terms,
                        objective_fn, static_of)
from .optimizer import compiled_terms, compiled_update, make_optimizer
from .outputs import plot_history, tuned_config, write_gains, write_history
from .risk import CONSTRAINABLE, RISK_MEASURES, Constraint, cvar, parse_constraints
from .heldout import evaluate_shift, shift_lines
from .spec import (EVALUATION_FIELDS, HELDOUT_FIELDS, HELDOUT_KEYS, OBJECTIVE_FIELDS, OBJECTIVE_KEYS, SCHEDULES,
                   TRAIN_FIELDS, TRAIN_KEYS, TUNE_FIELDS, TUNE_KEYS, TuneSpec, load_spec)
from .study import constraint_lines, constraint_report, run_study
from .trainable import (CATEGORICAL, TRAINABLE, TRANSFORMS, Param, Trainable, apply_z,
                        initial_z, parse_params, theta_of)
from .training import CHECKPOINT, train, training_batch

__all__ = [
    "CATEGORICAL", "CHECKPOINT", "EVALUATION_FIELDS", "evaluate_shift", "shift_lines", "CONSTRAINABLE", "Constraint", "RISK_MEASURES", "TUNE_FIELDS",
    "TUNE_KEYS", "constraint_lines", "constraint_report", "cvar", "parse_constraints", "HELDOUT_FIELDS", "HELDOUT_KEYS", "LossAcc", "MIN_CI_SAMPLES",
    "OBJECTIVE_FIELDS", "OBJECTIVE_KEYS", "Param", "SCHEDULES", "TERMS", "TRAINABLE",
    "TRAIN_FIELDS", "TRAIN_KEYS", "TRANSFORMS", "Trainable", "TuneSpec", "_Static", "_weights",
    "apply_z", "batch_terms", "bootstrap_mean", "combine", "compiled_terms", "compiled_update",
    "evaluate", "heldout_summary", "initial_z", "instance_terms", "load_spec", "main",
    "make_optimizer", "objective_fn", "parse_params", "plot_history", "register", "run_study",
    "static_of", "theta_of", "train", "training_batch", "tuned_config", "write_gains",
    "write_history",
]
