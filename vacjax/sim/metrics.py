"""Per-instance study metrics (SPEC §7), accumulated online in the scan carry.

A batch of thousands of instances never holds its trajectories: each step folds its sample into
running sums, maxima and a log-spaced histogram (for the 95th percentile), and
:func:`finalize` turns the accumulator into the named metrics of ``summary.json``.

Definitions (all after the first ``metrics.transient`` seconds, except ``reach_time``; the
velocity and position errors use the translational axes, as a Euclidean norm):

* ``vel_rmse``, ``vel_max_abs``, ``vel_p95_abs`` — ‖ẋ − ẋ_c‖ (m/s): RMS, max, 95th percentile
  (the seed's Fig. 17; the percentile from a 2048-bin log histogram over [1e-7, 10] m/s,
  interpolated log-linearly inside the bin where the count crosses 95 %: bins are 0.9 % wide,
  so it is within 0.9 % of the exact percentile of the samples, and unbiased for a smooth
  distribution).
* ``pos_rmse`` — RMS of ‖x − x_c‖ (m); ``ref_pos_rmse`` — RMS of ‖x_c − x_r‖ (following; 0 in
  leading, which has no reference).
* ``admittance_residual_rms`` — RMS of ‖M_d(ẍ − ẍ_r) + D_d(ẋ − ẋ_r) + K_d(x − x_r) − f_h‖ (N):
  how far the *actual* motion is from realising the desired admittance.
* ``chatter_tv`` — total variation of the control per second, Σ_k Σ_i |u_{k+1,i} − u_{k,i}| / T
  (N/s), summed over translational axes (SPEC appendix; the sample-based counterpart of the
  limit-cycle amplitude×frequency of Boiko, Fridman et al., Automatica 2006).
* ``chatter_hf`` — fraction of the energy of u (mean removed) above ``metrics.hf_cutoff`` Hz,
  estimated online as the energy of a 2nd-order Butterworth high-pass of u over the variance
  of u (the online counterpart of the spectral energy fraction).
* ``reach_time`` — first time every |σ_i| ≤ φ_i (s; NaN if never); ``in_layer_frac`` — fraction
  of steps with every row inside its layer.
* ``reachability_violation_frac`` — among steps that start outside the layer, the fraction where
  the *true-plant* V = ½σᵀH_wσ violates V̇ ≤ −Σ_i η_i|σ_i| (the per-axis η-reachability).
* ``gain_conservatism`` — time mean of min_i K_i / K_required,i over **all** task rows (the
  rotational ones included), with K_required,i = |(ΔH_w ẍ_s + ΔS_w + ΔG_w + T τ_f)_i| + η_i
  from the true model (< 1: the gain was short of what reaching requires on some row); the
  joint friction's task force T τ_f is in it only on the rows where the controller is told a
  friction bound (see ``friction_covered``).
* ``in_layer_rows``, ``reachability_violation_rows``, ``gain_conservatism_rows`` — the same per
  task row, (n,): |σ_i| ≤ φ_i; among steps with row i outside its layer, the fraction where
  V_i = ½H_w,ii σ_i² violates V̇_i ≤ −η_i|σ_i|; the time mean of K_i / K_required,i.
* ``friction_covered``, ``friction_covered_rows`` — fraction of steps on which the joint
  friction bound the controller is told (``controller.friction_bound``, mapped to the task rows)
  covers the true friction's task-space force on every row / on each row: 1 without plant
  friction, 0 where the plant has friction the controller was not told of. Only on a row with
  a told bound does the required gain of ``gain_conservatism`` include the true friction;
  elsewhere it leaves friction out, and ``friction_covered`` < 1 says that its ratio does not
  cover it.
* ``afc_q_margin`` — min over time of 1/ρ(H_w⁻¹Ĥ_w Q) (true H_w) in runs whose accelerometer is
  delayed and fed back (NaN otherwise): the unfiltered delayed loop ẍ_k ≈ … − H_w⁻¹Ĥ_w Q ẍ_{k−d}
  is stable iff it is > 1, so Q·afc_q_margin is the largest stable uniform Q along the path.
  Sampled every ``MARGIN_EVERY`` steps (10 ms: H_w changes with the posture, slowly): every
  step it cost the closed loop 29 % of its speed. Kept on a diverged instance (the minimum up
  to the divergence, :data:`EXPLAINING_FIELDS`): it is the number that explains the failure.
* ``overspeed_max`` — max_i (|ẋ_i| − ẋ_max,i)⁺ (m/s); ``passivity_violations`` — steps where
  ½K̇x̃² > μDx̃̇² on some axis (beyond a float tolerance); ``torque_peak`` — max |τ_cmd| (N·m);
  ``saturation_frac`` — fraction of steps with some joint at its torque limit;
  ``joint_range_frac`` — fraction of steps with some joint outside the real arm's range;
  ``diverged`` — NaN or runaway (|ẋ| or |q̇| beyond the limits), flagged per instance;
  ``diverge_time`` — when (s; NaN if not); ``limit_cycle`` — 1 if the torque was held in a
  saturated, sign-alternating oscillation for ``LIMIT_CYCLE_WINDOW_S`` (a saturated joint
  reversing sign at least every ``LIMIT_CYCLE_GAP_S``, i.e. ≥ 25 Hz): the state torque limits
  keep bounded, so ``diverged`` never names it.

Failure is a result. The state of a diverged instance freezes and its sums stop, so its
accumulated metrics would describe only the stretch before the blow-up (an early divergence
would score a perfect 0). :func:`finalize` therefore returns NaN for every metric of a diverged
instance except ``diverged``, ``diverge_time``, ``limit_cycle`` and ``afc_q_margin``, and
every statistic over instances (:func:`failure_value`, used by ``report``, ``heatmap``,
``paper`` and ``tune``) counts a non-finite value as the metric's *worst* possible value: +inf for the metrics where lower is
better, −inf for those in :data:`HIGHER_IS_BETTER`. A mean over a cell with a diverged instance
is therefore inf, a p95 is inf once more than 5 % diverged, and ``frac_gt:T`` counts it as
exceeding T.

The coupled human–robot–environment metrics (``coupled_oscillation``, ``human_energy``,
``human_effort``, ``target_error``, ``time_to_target``, ``contact_*``) are defined in
:mod:`vacjax.sim.interaction` and folded in here.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vacjax.control import afc_loop, options
from vacjax.plant import linalg
from vacjax.plant.linalg import matmul as mm
from vacjax.sim import interaction
from vacjax.sim import reduce as R

HIST_BINS = 2048
HIST_LO, HIST_HI = -7.0, 1.0  # log10 of m/s

METRIC_NAMES = (
    "vel_rmse",
    "vel_max_abs",
    "vel_p95_abs",
    "pos_rmse",
    "ref_pos_rmse",
    "admittance_residual_rms",
    "chatter_tv",
    "chatter_hf",
    "reach_time",
    "in_layer_frac",
    "reachability_violation_frac",
    "gain_conservatism",
    "overspeed_max",
    "passivity_violations",
    "torque_peak",
    "saturation_frac",
    "joint_range_frac",
    "diverged",
    "diverge_time",
    "limit_cycle",
    "afc_q_margin",
    "friction_covered",
) + interaction.METRIC_NAMES
MARGIN_EVERY = 10  # steps between samples of afc_q_margin (ρ by ten matrix squarings)

# Per-task-row metrics, each (n,) per instance (the axis "row" in stores).
ROW_METRIC_NAMES = ("in_layer_rows", "reachability_violation_rows", "gain_conservatism_rows",
                    "friction_covered_rows")

def applicable(human_or_surface: bool) -> tuple[str, ...]:
    """The metrics a run defines: the coupled-system ones only with the human or a surface
    (elsewhere they are NaN for *not defined*, which no statistic may read as a failure)."""
    if human_or_surface:
        return METRIC_NAMES
    return tuple(m for m in METRIC_NAMES if m not in interaction.METRIC_NAMES)


# Metrics that describe the failure itself and stay defined for a diverged instance.
FAILURE_FIELDS = frozenset({"diverged", "diverge_time", "limit_cycle"})
# Metrics that explain a failure: kept on a diverged instance as accumulated up to the
# divergence (afc_q_margin: the smallest margin of the path that diverged), NaN only where they
# do not apply.
EXPLAINING_FIELDS = frozenset({"afc_q_margin"})
# Metrics that are NaN by definition where they do not apply (afc_q_margin without AFC on a
# delayed accelerometer): a statistic skips their NaNs instead of reading them as failures.
OPTIONAL_FIELDS = frozenset({"afc_q_margin"})

# Metrics for which a larger value is better (a statistic counts a diverged instance as the
# other end of the scale); every other metric is an error, a cost or a count of bad events.
HIGHER_IS_BETTER = frozenset({"in_layer_frac", "gain_conservatism", "friction_covered"})

# Limit-cycle detector (see the module docstring): a saturated, sign-alternating torque for
# 0.2 s, with no gap of more than 20 ms between saturated samples or between sign reversals
# (i.e. an oscillation of at least 25 Hz). Slow, deliberate pushes against a limit (one sign for
# longer than 20 ms) and brief saturation spikes are not limit cycles.
LIMIT_CYCLE_WINDOW_S = 0.2
LIMIT_CYCLE_GAP_S = 0.02

UNITS = {
    "vel_rmse": "m/s",
    "vel_max_abs": "m/s",
    "vel_p95_abs": "m/s",
    "pos_rmse": "m",
    "ref_pos_rmse": "m",
    "admittance_residual_rms": "N",
    "chatter_tv": "N/s",
    "chatter_hf": "1",
    "reach_time": "s",
    "in_layer_frac": "1",
    "reachability_violation_frac": "1",
    "gain_conservatism": "1",
    "overspeed_max": "m/s",
    "passivity_violations": "1",  # a count of steps
    "torque_peak": "N·m",
    "saturation_frac": "1",
    "joint_range_frac": "1",
    "diverged": "1",  # a 0/1 flag
    "diverge_time": "s",
    "limit_cycle": "1",
    **interaction.UNITS,
    "afc_q_margin": "1",
    "friction_covered": "1",
    "in_layer_rows": "1",
    "reachability_violation_rows": "1",
    "gain_conservatism_rows": "1",
    "friction_covered_rows": "1",
}


class LimitCycle(NamedTuple):
    """State of the limit-cycle detector of one instance (see :func:`limit_cycle_update`)."""

    last_sign: jax.Array  # (n_joints,) sign of each joint's last saturated τ_cmd (0: none yet)
    since_sat: jax.Array  # steps since some joint was saturated
    since_flip: jax.Array  # steps since a saturated joint reversed sign
    run: jax.Array  # consecutive steps in the saturated, alternating regime
    flag: jax.Array  # 1.0 once the regime lasted LIMIT_CYCLE_WINDOW_S


def limit_cycle_init(n_joints: int, dtype) -> LimitCycle:
    big = jnp.full((), 1e9, dtype)  # "never": beyond any gap
    z = jnp.zeros((), dtype)
    return LimitCycle(last_sign=jnp.zeros((n_joints,), dtype), since_sat=big, since_flip=big,
                      run=z, flag=z)


def limit_cycle_update(lc: LimitCycle, tau_cmd: jax.Array, limit: jax.Array,
                       active: jax.Array, dt: float) -> LimitCycle:
    """One step of the detector. ``tau_cmd``: (n_joints,) commanded torque before the clip, N·m;
    ``limit``: (n_joints,) torque limit, N·m (≤ 0: unlimited, never saturated); ``active``:
    scalar bool, the step counts (after the transient, not diverged); ``dt``: s (static).
    Pure and elementwise over the few joints (unrolled: no minor-axis reductions under vmap)."""
    gap = LIMIT_CYCLE_GAP_S / dt
    window = LIMIT_CYCLE_WINDOW_S / dt
    n = tau_cmd.shape[-1]
    sign = jnp.sign(tau_cmd).astype(lc.last_sign.dtype)
    sat = [(limit[j] > 0) & (jnp.abs(tau_cmd[j]) >= limit[j]) for j in range(n)]
    flips = [sat[j] & (sign[j] * lc.last_sign[j] < 0) for j in range(n)]
    any_sat = functools.reduce(lambda a, b: a | b, sat)
    any_flip = functools.reduce(lambda a, b: a | b, flips)
    last_sign = jnp.stack([jnp.where(sat[j], sign[j], lc.last_sign[j]) for j in range(n)])
    since_sat = jnp.where(any_sat, 0.0, lc.since_sat + 1.0)
    since_flip = jnp.where(any_flip, 0.0, lc.since_flip + 1.0)
    engaged = active & (since_sat <= gap) & (since_flip <= gap)
    run = jnp.where(engaged, lc.run + 1.0, 0.0)
    flag = jnp.where(run >= window, 1.0, lc.flag)
    return LimitCycle(last_sign=last_sign, since_sat=since_sat.astype(lc.since_sat.dtype),
                      since_flip=since_flip.astype(lc.since_flip.dtype),
                      run=run.astype(lc.run.dtype), flag=flag.astype(lc.flag.dtype))



def failure_value(name: str) -> float:
    """The value a statistic uses for a non-finite sample of metric ``name`` (a diverged
    instance, or a reach_time that never came): the worst end of the metric's range."""
    return -np.inf if name in HIGHER_IS_BETTER else np.inf


def as_failures(name: str, values: np.ndarray) -> np.ndarray:
    """``values`` (NumPy, any shape) with every non-finite sample replaced by
    :func:`failure_value` (``diverge_time`` is returned unchanged: NaN there means "did not
    diverge")."""
    v = np.asarray(values, float)
    if name in FAILURE_FIELDS or name in OPTIONAL_FIELDS:
        return v
    return np.where(np.isfinite(v), v, failure_value(name))


class Accumulator(NamedTuple):
    """Running sums of one instance (all scalars except ``hist`` and the per-axis chatter sums)."""

    count: jax.Array
    sum_e2: jax.Array
    max_e: jax.Array
    hist: jax.Array  # (HIST_BINS,)
    sum_pos2: jax.Array
    sum_ref2: jax.Array
    sum_res2: jax.Array
    tv: jax.Array
    hp_state: jax.Array  # (2, n_t) biquad state
    sum_hp2: jax.Array  # (n_t,)
    sum_u: jax.Array  # (n_t,)
    sum_u2: jax.Array  # (n_t,)
    reach_time: jax.Array
    in_layer: jax.Array
    outside: jax.Array
    violations: jax.Array
    sum_conserv: jax.Array
    overspeed: jax.Array
    passivity: jax.Array
    torque_peak: jax.Array
    saturated: jax.Array
    out_of_range: jax.Array
    diverge_time: jax.Array
    cycle: LimitCycle
    # last step's values that the next step's differences need
    u_prev: jax.Array  # (n,) N, N·m
    V_prev: jax.Array  # ½σᵀH_wσ
    sigma_prev: jax.Array  # (n,)
    outside_prev: jax.Array  # bool: σ was outside the layer
    coupled: Any = None  # interaction.Coupled: the coupled human–robot–environment metrics
    # per task row (n,), and the AFC margin
    in_layer_rows: Any = None
    outside_rows: Any = None
    violations_rows: Any = None
    sum_conserv_rows: Any = None
    V_rows_prev: Any = None
    outside_rows_prev: Any = None
    q_margin: Any = None
    # steps on which the told friction bound covered the true friction (plant friction only:
    # None without it, where every step is covered)
    covered: Any = None
    covered_rows: Any = None  # (n,) the same per task row


def init(n: int, n_translational: int, dtype, n_joints: int = 0,
         coupled: bool = False, friction: bool = False) -> Accumulator:
    """An empty accumulator; ``coupled`` (static) adds the coupled-system metrics of
    :mod:`vacjax.sim.interaction` (runs with the human profile or a surface; NaN otherwise),
    ``friction`` (static: the plant has joint friction) the friction coverage's counts."""
    z = jnp.zeros((), dtype)
    zt = jnp.zeros((n_translational,), dtype)
    zn = jnp.zeros((n,), dtype)
    return Accumulator(
        count=z, sum_e2=z, max_e=z, hist=jnp.zeros((HIST_BINS,), dtype), sum_pos2=z,
        sum_ref2=z, sum_res2=z, tv=z, hp_state=jnp.zeros((2, n_translational), dtype),
        sum_hp2=zt, sum_u=zt, sum_u2=zt, reach_time=jnp.full((), -1.0, dtype), in_layer=z,
        outside=z, violations=z, sum_conserv=z, overspeed=z, passivity=z, torque_peak=z,
        saturated=z, out_of_range=z, diverge_time=jnp.full((), -1.0, dtype),
        cycle=limit_cycle_init(n_joints, dtype),
        u_prev=zn, V_prev=z, sigma_prev=zn, outside_prev=jnp.zeros((), bool),
        coupled=interaction.init(n_translational, dtype) if coupled else None,
        in_layer_rows=zn, outside_rows=zn, violations_rows=zn, sum_conserv_rows=zn,
        V_rows_prev=zn, outside_rows_prev=jnp.zeros((n,), bool),
        q_margin=jnp.full((), jnp.inf, dtype),
        covered=z if friction else None, covered_rows=zn if friction else None,
    )


class StepTerms(NamedTuple):
    """What the metrics read beside the step's :class:`vacjax.types.Record`: the step index,
    ẍ_r, both models' task dynamics (true plant, believed model), the passivity margin of eq. 6,
    last step's K_d, and whether this step went bad / the instance had diverged before."""

    k: jax.Array
    xdd_r: jax.Array
    td_true: Any
    td_hat: Any
    margin: jax.Array
    K_d_prev: jax.Array
    bad: jax.Array
    diverged_prev: jax.Array
    x_target: Any = None  # (n,) the human's target (human profile only)
    contact: Any = None  # environment.Contact of the step
    friction: Any = None  # (n,) the true joint friction's task-space force (plant friction and a
    # told bound only)
    friction_bound: Any = None  # (n,) δ_F, the told friction bound per row (None: unknown)


def update(acc: Accumulator, rec, terms: StepTerms, setup, plant, params) -> Accumulator:
    """Fold one step into the accumulator (SPEC §7), on the true plant's signals.

    ``rec`` is the step's :class:`vacjax.types.Record`; samples count after the transient and
    while the instance has not diverged."""
    dtype = plant.dtype
    dt = setup.dt
    trans = np.array(plant.spec.translational)
    live = ~rec.diverged
    active = live & (terms.k >= setup.transient_steps)
    w = active.astype(dtype)
    rows_t = [int(i) for i in np.flatnonzero(trans)]

    def norm_t(v):  # Euclidean norm of the translational rows (finite gradient at 0)
        return safe_sqrt(R.add([v[i] * v[i] for i in rows_t]))

    e = jnp.where(live, norm_t(rec.xdot - rec.xdot_c), 0.0)
    pos_e = norm_t(rec.x - rec.x_c)
    # x_c − x_r is defined in human-following only (leading has no reference): 0 there
    ref_e = options.choose(setup, params, "mode", lambda mode: norm_t(rec.x_c - rec.x_r)
                           if mode == "following" else jnp.zeros((), dtype))
    residual = (params.M * (rec.xdd - terms.xdd_r) + rec.D * (rec.xdot - rec.xdot_r)
                + rec.K_d * (rec.x - rec.x_r) - rec.f_h)
    res = norm_t(residual)
    u_t = jnp.where(live, jnp.stack([rec.u[i] for i in rows_t]), 0.0)
    b0, b1, b2, a1, a2 = highpass_coefficients(setup.hf_cutoff, dt)
    z1, z2 = acc.hp_state[0], acc.hp_state[1]
    hp = b0 * u_t + z1
    hp_state = jnp.stack([b1 * u_t - a1 * hp + z2, b2 * u_t - a2 * hp])
    sigma = rec.sigma
    in_layer = R.all_of(R.entries(jnp.abs(sigma) <= rec.phi))
    V = 0.5 * R.add(R.entries(sigma * mm(terms.td_true.H_w, sigma)))
    Vdot = (V - acc.V_prev) / dt
    viol = acc.outside_prev & (Vdot > -R.add(R.entries(params.eta * jnp.abs(acc.sigma_prev))))
    dH = terms.td_hat.H_w - terms.td_true.H_w
    dSG = terms.td_hat.SG_w - terms.td_true.SG_w
    mismatch = mm(dH, rec.xdd_s) + dSG
    if terms.friction is not None and terms.friction_bound is not None:
        # the friction of the rows the controller was told of (a bound of 0: unknown, left out)
        mismatch = mismatch + jnp.where(terms.friction_bound > 0, terms.friction, 0.0)
    K_req = jnp.abs(mismatch) + params.eta
    covered_rows = _friction_covered(terms) if acc.covered is not None else None
    ratio_rows = rec.K / jnp.maximum(K_req, 1e-9)
    ratio = R.minimum(R.entries(ratio_rows))
    in_rows = jnp.abs(sigma) <= rec.phi
    V_rows = 0.5 * jnp.diagonal(terms.td_true.H_w) * sigma * sigma
    viol_rows = acc.outside_rows_prev & (
        (V_rows - acc.V_rows_prev) / dt > -params.eta * jnp.abs(acc.sigma_prev))
    def afc_margin(afc):
        if not (afc and setup.fidelity.accel == "delayed"):
            return acc.q_margin

        def sampled(q):  # the step counter is shared by the batch, so this stays a branch
            M = linalg.spd_solve(terms.td_true.H_w, terms.td_hat.H_w * params.Q[None, :])
            margin = 1.0 / jnp.maximum(afc_loop.spectral_radius(M), 1e-30)
            # a non-finite margin (the step that blew up) never replaces the last finite one
            return jnp.where(active & jnp.isfinite(margin), jnp.minimum(q, margin), q)

        return jax.lax.cond(terms.k % MARGIN_EVERY == 0, sampled, lambda q: q, acc.q_margin)

    q_margin = options.choose(setup, params, "afc", afc_margin)
    speed_over = R.maximum([(jnp.abs(rec.xdot) - params.xdot_max)[i] for i in rows_t])
    limit = params.torque_limit
    saturated = R.any_of(R.entries((limit > 0) & (jnp.abs(rec.tau_cmd) >= limit)))
    lo, hi = plant.jnt_range[:, 0], plant.jnt_range[:, 1]
    ranged = [j for j in range(plant.nv) if not np.isnan(lo[j])]
    q = rec.q
    out_of_range = R.any_of([(q[j] < lo[j]) | (q[j] > hi[j]) for j in ranged])
    # K̇ = (K_k − K_{k−1})/Δt loses ~eps·|K|/Δt to rounding; don't count that as a violation
    x_tilde = rec.x_c - rec.x_r
    slack = (2.0 * jnp.finfo(dtype).eps * (jnp.abs(rec.K_d) + jnp.abs(terms.K_d_prev)) / dt
             * x_tilde**2)
    passivity_bad = jnp.any(terms.margin < -slack - 1e-12)
    after_first = (terms.k > 0).astype(dtype)
    t = rec.t
    return Accumulator(
        count=acc.count + w,
        sum_e2=acc.sum_e2 + w * e**2,
        max_e=jnp.where(active, jnp.maximum(acc.max_e, e), acc.max_e),
        hist=acc.hist.at[histogram_bin(e)].add(w),
        sum_pos2=acc.sum_pos2 + w * pos_e**2,
        sum_ref2=acc.sum_ref2 + w * ref_e**2,
        sum_res2=acc.sum_res2 + w * res**2,
        tv=acc.tv + w * after_first * jnp.sum(jnp.abs(u_t - acc.u_prev[trans])),
        hp_state=jnp.where(live, hp_state, acc.hp_state),
        sum_hp2=acc.sum_hp2 + w * hp**2,
        sum_u=acc.sum_u + w * u_t,
        sum_u2=acc.sum_u2 + w * u_t**2,
        reach_time=jnp.where((acc.reach_time < 0) & in_layer & live, t, acc.reach_time),
        in_layer=acc.in_layer + w * in_layer,
        outside=acc.outside + w * acc.outside_prev,
        violations=acc.violations + w * viol,
        sum_conserv=acc.sum_conserv + w * jnp.where(active, ratio, 0.0),
        overspeed=jnp.where(active, jnp.maximum(acc.overspeed, speed_over), acc.overspeed),
        passivity=acc.passivity + w * passivity_bad,
        torque_peak=jnp.where(
            active, jnp.maximum(acc.torque_peak, R.maximum(R.entries(jnp.abs(rec.tau_cmd)))),
            acc.torque_peak,
        ),
        saturated=acc.saturated + w * saturated,
        out_of_range=acc.out_of_range + w * out_of_range,
        diverge_time=jnp.where(terms.bad & ~terms.diverged_prev, t, acc.diverge_time),
        cycle=limit_cycle_update(acc.cycle, rec.tau_cmd, limit, active, dt),
        u_prev=jnp.where(live, rec.u, acc.u_prev),
        V_prev=V,
        sigma_prev=sigma,
        outside_prev=~in_layer,
        coupled=None if acc.coupled is None else interaction.update(
            acc.coupled, rec, terms, setup, rows_t, live, active,
            highpass_coefficients(min(setup.osc_cutoff, 0.45 / dt), dt)),
        in_layer_rows=acc.in_layer_rows + w * in_rows,
        outside_rows=acc.outside_rows + w * acc.outside_rows_prev,
        violations_rows=acc.violations_rows + w * viol_rows,
        sum_conserv_rows=acc.sum_conserv_rows + w * jnp.where(active, ratio_rows, 0.0),
        V_rows_prev=V_rows,
        outside_rows_prev=~in_rows,
        q_margin=q_margin,
        covered=None if acc.covered is None else (
            acc.covered + w * R.all_of(R.entries(covered_rows))),
        covered_rows=None if acc.covered is None else acc.covered_rows + w * covered_rows,
    )


def _friction_covered(terms: StepTerms) -> jax.Array:
    """(n,) bool, with plant friction: the told bound covers the true friction's task-space force
    on each row (no row with friction the controller was not told of)."""
    if terms.friction is None:
        return jnp.zeros(terms.xdd_r.shape, bool)
    return jnp.abs(terms.friction) <= terms.friction_bound


def highpass_coefficients(f_c: float, dt: float) -> tuple[float, ...]:
    """2nd-order Butterworth high-pass, Tustin with prewarping (host-side, static f_c)."""
    w = 2.0 / dt * np.tan(np.pi * f_c * dt)
    k = w * dt / 2.0
    q = 1.0 / np.sqrt(2.0)
    norm = 1.0 + k / q + k * k
    b0 = 1.0 / norm
    b1 = -2.0 / norm
    b2 = 1.0 / norm
    a1 = 2.0 * (k * k - 1.0) / norm
    a2 = (1.0 - k / q + k * k) / norm
    return b0, b1, b2, a1, a2


def histogram_bin(e: jax.Array) -> jax.Array:
    loge = jnp.log10(jnp.maximum(e, 10.0**HIST_LO))
    idx = jnp.floor((loge - HIST_LO) / (HIST_HI - HIST_LO) * HIST_BINS)
    return jnp.clip(idx, 0, HIST_BINS - 1).astype(jnp.int32)


def percentile_from_hist(hist: jax.Array, q: float) -> jax.Array:
    """The q-quantile, interpolated log-linearly inside the bin where the cumulative count
    crosses q·total (works batched on (..., B)); within one bin width (0.9 %) of the exact
    quantile of the samples."""
    total = jnp.sum(hist, axis=-1, keepdims=True)
    cdf = jnp.cumsum(hist, axis=-1)
    target = q * total
    idx = jnp.argmax(cdf >= target, axis=-1)
    count = jnp.take_along_axis(hist, idx[..., None], axis=-1)[..., 0]
    below = jnp.take_along_axis(cdf, idx[..., None], axis=-1)[..., 0] - count
    frac = jnp.clip((target[..., 0] - below) / jnp.maximum(count, 1e-30), 0.0, 1.0)
    edges = HIST_LO + (idx + frac) * (HIST_HI - HIST_LO) / HIST_BINS
    return jnp.where(total[..., 0] > 0, 10.0**edges, jnp.nan)


def safe_sqrt(x: jax.Array) -> jax.Array:
    """√x with the same values as ``jnp.sqrt`` for x ≥ 0 and a zero (not NaN) gradient at x = 0:
    an arm at rest has zero error, and d√x/dx = ∞ there times a zero inner gradient is NaN."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), jnp.zeros_like(x))


def per_row(a: jax.Array, n: jax.Array) -> jax.Array:
    """``a / n[..., None]`` as one division per row by the instance's own count: divided by
    the broadcast, the per-row metrics of a sweep on two XLA:CPU devices differed from one
    device's in the last bit (XLA compiles the broadcast's division its own way per program);
    divided row by row they agree bit for bit (``tests/test_sharding.py``)."""
    return jnp.stack([a[..., i] / n for i in range(a.shape[-1])], axis=-1)


def _coverage(acc: Accumulator, n: jax.Array) -> dict[str, jax.Array]:
    """friction_covered(_rows) = covered steps / n; 1 without plant friction, with no division
    (the last bits of chatter_hf follow XLA's fusion of the other divisions by n, see below,
    and a program without friction must keep them)."""
    if acc.covered is None:
        return {"friction_covered": jnp.ones_like(acc.count),
                "friction_covered_rows": jnp.ones_like(acc.in_layer_rows)}
    return {"friction_covered": acc.covered / n,
            "friction_covered_rows": per_row(acc.covered_rows, n)}


def finalize(acc: Accumulator, diverged: jax.Array, dt: float) -> dict[str, jax.Array]:
    """Named metrics from an accumulator (works on batched accumulators too); NaN for every
    metric of a diverged instance except those in :data:`FAILURE_FIELDS` (module docstring)."""
    n = jnp.maximum(acc.count, 1.0)
    T = n * dt
    # by the broadcast, unlike per_row: divided row by row, chatter_hf's last bit depended on
    # whether a sweep call held one sub-batch of lanes or several
    var_u = acc.sum_u2 - acc.sum_u**2 / n[..., None]
    hf = jnp.sum(acc.sum_hp2, axis=-1) / jnp.maximum(jnp.sum(var_u, axis=-1), 1e-30)
    nan = jnp.nan
    out = {
        "vel_rmse": safe_sqrt(acc.sum_e2 / n),
        "vel_max_abs": acc.max_e,
        "vel_p95_abs": percentile_from_hist(acc.hist, 0.95),
        "pos_rmse": safe_sqrt(acc.sum_pos2 / n),
        "ref_pos_rmse": safe_sqrt(acc.sum_ref2 / n),
        "admittance_residual_rms": safe_sqrt(acc.sum_res2 / n),
        "chatter_tv": acc.tv / T,
        "chatter_hf": jnp.clip(hf, 0.0, 1.0),
        "reach_time": jnp.where(acc.reach_time >= 0, acc.reach_time, nan),
        "in_layer_frac": acc.in_layer / n,
        "reachability_violation_frac": jnp.where(
            acc.outside > 0, acc.violations / jnp.maximum(acc.outside, 1.0), 0.0
        ),
        "gain_conservatism": acc.sum_conserv / n,
        "overspeed_max": acc.overspeed,
        "passivity_violations": acc.passivity,
        "torque_peak": acc.torque_peak,
        "saturation_frac": acc.saturated / n,
        "joint_range_frac": acc.out_of_range / n,
        "diverged": diverged.astype(jnp.float32),
        "diverge_time": jnp.where(acc.diverge_time >= 0, acc.diverge_time, nan),
        "limit_cycle": acc.cycle.flag.astype(jnp.float32),
        **(interaction.finalize(acc.coupled, diverged) if acc.coupled is not None
           else {k: jnp.full_like(acc.count, nan) for k in interaction.METRIC_NAMES}),
        "afc_q_margin": jnp.where(jnp.isfinite(acc.q_margin), acc.q_margin, nan),
        "in_layer_rows": per_row(acc.in_layer_rows, n),
        "reachability_violation_rows": jnp.where(
            acc.outside_rows > 0, acc.violations_rows / jnp.maximum(acc.outside_rows, 1.0), 0.0
        ),
        "gain_conservatism_rows": per_row(acc.sum_conserv_rows, n),
        **_coverage(acc, n),
    }
    # What an instance accumulated before it diverged describes a run that did not finish:
    # reporting it (an early divergence scores vel_rmse ≈ 0) would count a failure as good.
    return {k: v if k in FAILURE_FIELDS or k in EXPLAINING_FIELDS
            else jnp.where(diverged, nan, v) for k, v in out.items()}
