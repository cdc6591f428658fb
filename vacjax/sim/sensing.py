"""What the controller measures: the wrist F/T sensor and the handle accelerometer.

The F/T sensor reads the true human wrench plus a constant bias and white noise; the
accelerometer reads the handle's acceleration of the previous step (the acceleration this step's
torque produces is not known before the torque is applied) plus white noise. Noise is drawn
from the instance's key folded with the step index, so an instance's noise does not depend on
its batch.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from vacjax.sim import forces


class Measurement(NamedTuple):
    """Sensor readings of one step: f_meas (n,) N, N·m; xdd_meas (n,) m/s², rad/s²."""

    f_meas: jax.Array
    xdd_meas: jax.Array


def sense(noisy: bool, inst, k: jax.Array, f_true: jax.Array, xdd_prev: jax.Array,
          dtype) -> Measurement:
    """Readings at step ``k`` of the true wrench ``f_true`` and last step's true acceleration
    ``xdd_prev``. ``noisy`` (static) skips the draws entirely when every noise is zero."""
    f_meas = f_true + inst.ft_bias
    xdd_meas = xdd_prev
    if noisy:
        key = jax.random.fold_in(jax.random.wrap_key_data(inst.key), k)
        k_ft, k_acc = jax.random.split(key)
        f_meas = f_meas + inst.ft_noise_std * jax.random.normal(k_ft, f_meas.shape, dtype)
        xdd_meas = xdd_meas + inst.acc_noise_std * jax.random.normal(k_acc, xdd_prev.shape, dtype)
    return Measurement(f_meas=f_meas, xdd_meas=xdd_meas)


# --------------------------------------------------------------------------------------------
# Sensor dynamics beyond the ideal readings (selected by :class:`vacjax.types.Fidelity`)
# --------------------------------------------------------------------------------------------


class FidelityState(NamedTuple):
    """Carried state of the sensor and actuator models; a field is None where its model is off.

    acc_buf: (L, n) true handle accelerations of the last L steps (slot k mod L holds step k);
    acc_lp: (n,) accelerometer low-pass output (noise-free); tau_buf: (L, nv) N·m, commanded
    torques of the last L steps; tau_lag: (nv,) N·m, the lagged applied torque; ft_buf: (L, n)
    the wrenches the F/T could sample in the last L steps (a state-dependent wrench: the human)."""

    acc_buf: Any
    acc_lp: Any
    tau_buf: Any
    tau_lag: Any
    ft_buf: Any = None


def fidelity_init(models, n: int, nv: int, dtype) -> FidelityState | None:
    """Zero state (the arm at rest before t = 0) of the sensor and actuator ``models``
    (:class:`vacjax.types.Fidelity`); None when every model is ideal, so the default step
    carries nothing new."""
    if not (models.accel_buffer or models.accel_lag or models.actuator_buffer
            or models.actuator_lag or models.ft_buffer):
        return None
    zeros = lambda *shape: jnp.zeros(shape, dtype)
    return FidelityState(
        acc_buf=zeros(models.accel_buffer, n) if models.accel_buffer else None,
        acc_lp=zeros(n) if models.accel_lag else None,
        tau_buf=zeros(models.actuator_buffer, nv) if models.actuator_buffer else None,
        tau_lag=zeros(nv) if models.actuator_lag else None,
        ft_buf=zeros(models.ft_buffer, n) if models.ft_buffer else None,
    )


def accelerometer(models, draw, sensors: FidelityState | None, k: jax.Array,
                  xdd_last: jax.Array, dt: float) -> tuple[jax.Array, FidelityState | None]:
    """(the accelerometer's noise-free reading at step k (n,), the sensor state after it) of
    the accelerometer model ``models.accel`` (static) with this instance's numbers ``draw``;
    ``xdd_last`` is the previous step's true ẍ.

    * ``delayed``: the ẍ of ``draw.accel_delay`` steps ago (``xdd_last`` without a delay line),
      through the sensor's low-pass when it has one;
    * ``exact``: only the part that does not depend on this step's torque — the low-pass's
      memory a·y (zero without a lag); the step adds α ẍ of its own ẍ once the loop is closed
      (:mod:`vacjax.control.afc_loop`)."""
    if models.accel == "exact":
        xdd = jnp.zeros_like(xdd_last) if sensors is None or sensors.acc_lp is None else (
            lag_pole(draw.accel_bandwidth, dt) * sensors.acc_lp)
    elif models.accel_buffer:
        xdd = delayed_acceleration(sensors, draw, k)
    else:
        xdd = xdd_last
    if models.accel_lag and models.accel == "delayed":
        a_acc = lag_pole(draw.accel_bandwidth, dt)
        xdd = a_acc * sensors.acc_lp + (1.0 - a_acc) * xdd
        sensors = sensors._replace(acc_lp=xdd)
    return xdd, sensors


def hold_ft(setup, inst, sensors: FidelityState | None, k: jax.Array, f_true: jax.Array,
            meas: Measurement, dtype) -> tuple[Measurement, FidelityState | None]:
    """``meas`` with the F/T reading of the sensor's model (``setup.fidelity.ft``, static):
    sampled and held at the sensor's rate, ``ft_delay`` steps late, with its noise per sample;
    unchanged (every step, no latency) when the model is off."""
    if not setup.fidelity.ft:
        return meas, sensors
    k_ft = ft_sample_step(inst.fidelity, k)
    if setup.fidelity.ft_buffer:  # the human: the wrench it sampled then, from the delay line
        f_held = held_wrench(sensors, k_ft, k, f_true)
        sensors = push_wrench(sensors, k, f_true)
    else:  # a force curve: re-evaluated at the sample's time
        f_held = forces.human_wrench(inst, k_ft.astype(dtype) * setup.dt, dtype)
    return meas._replace(f_meas=sense_ft_noise(setup.noisy, inst, k_ft, f_held, dtype)), sensors


def lag_pole(bandwidth_hz: jax.Array, dt: float) -> jax.Array:
    """a = e^{−2π f Δt} of a first-order lag y⁺ = a y + (1 − a) x, discretised exactly for x
    held over the step; f = 0 means no lag (a = 0, y = x)."""
    f = jnp.asarray(bandwidth_hz)
    return jnp.where(f > 0, jnp.exp(-2.0 * jnp.pi * jnp.maximum(f, 0.0) * dt), 0.0)


def delayed_acceleration(sensors: FidelityState, draw, k: jax.Array) -> jax.Array:
    """The true ẍ of step k − d (d = draw.accel_delay ≥ 1 steps, at most the line's length);
    zero before t = 0 (the arm at rest)."""
    L = sensors.acc_buf.shape[0]
    j = k - draw.accel_delay
    return jnp.where(j >= 0, sensors.acc_buf[jnp.mod(j, L)], 0.0)


def push_acceleration(sensors: FidelityState, k: jax.Array, xdd: jax.Array) -> FidelityState:
    """Store step k's true ẍ in its slot of the delay line."""
    buf = sensors.acc_buf
    return sensors._replace(acc_buf=buf.at[jnp.mod(k, buf.shape[0])].set(xdd))


def ft_sample_step(draw, k: jax.Array) -> jax.Array:
    """Index of the step whose wrench the F/T reads at step k: the latest sample, taken every
    draw.ft_period steps, that is at least draw.ft_delay steps old (0 before the first one).

    A force curve is re-evaluated at the sample's time (:func:`vacjax.sim.forces.human_wrench` is
    a function of time); the arm-impedance human's wrench depends on the motion and is read from
    a delay line (:func:`held_wrench`)."""
    j = k - draw.ft_delay
    return jnp.maximum((j // draw.ft_period) * draw.ft_period, 0)


def held_wrench(sensors: FidelityState, k_sample: jax.Array, k: jax.Array,
                f_now: jax.Array) -> jax.Array:
    """The stored wrench of step ``k_sample`` (≤ k; ``f_now`` when it is this step's own sample)
    from the F/T delay line of a state-dependent wrench."""
    L = sensors.ft_buf.shape[0]
    return jnp.where(k_sample == k, f_now, sensors.ft_buf[jnp.mod(k_sample, L)])


def push_wrench(sensors: FidelityState, k: jax.Array, f: jax.Array) -> FidelityState:
    """Store step k's samplable wrench in its slot of the F/T delay line."""
    buf = sensors.ft_buf
    return sensors._replace(ft_buf=buf.at[jnp.mod(k, buf.shape[0])].set(f))


def sense_ft_noise(noisy: bool, inst, k_sample: jax.Array, f: jax.Array, dtype) -> jax.Array:
    """F/T reading of a held sample: bias plus noise drawn once per sample (keyed by the sample's
    step index, so a held reading holds its noise and the std is per sample at the sensor's
    rate)."""
    f = f + inst.ft_bias
    if noisy:
        key = jax.random.fold_in(jax.random.wrap_key_data(inst.key), k_sample)
        k_ft, _ = jax.random.split(key)
        f = f + inst.ft_noise_std * jax.random.normal(k_ft, f.shape, dtype)
    return f
