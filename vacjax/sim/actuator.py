"""The joint actuators between the controller's torque command and the plant: a latency of a
whole number of steps (a ring buffer sized by the static maximum) followed by a first-order
lag of the torque loop. Both ideal by default (the command is applied in its own step)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vacjax.sim.sensing import FidelityState, lag_pole


def apply(models, draw, sensors: FidelityState | None, tau_cmd: jax.Array, first: jax.Array,
          k: jax.Array, dt: float) -> tuple[jax.Array, FidelityState | None]:
    """(applied torque (nv,) N·m, the sensor and actuator state after the step) of the
    actuator models ``models`` (:class:`vacjax.types.Fidelity`, static) with this instance's
    numbers ``draw`` (:class:`vacjax.types.FidelityDraw`); the command itself when both are
    ideal."""
    if not (models.actuator_buffer or models.actuator_lag):
        return tau_cmd, sensors
    tau, sensors, _ = actuate(models, draw, sensors, tau_cmd, first, k, dt)
    return tau, sensors


def actuate(models, draw, sensors: FidelityState, tau_cmd: jax.Array, first: jax.Array,
            k: jax.Array, dt: float) -> tuple[jax.Array, FidelityState, jax.Array]:
    """(applied torque (nv,) N·m, the state after the step, feedthrough g): the applied torque
    changes by g·Δτ when this step's command changes by Δτ (g = 1 − a with no delay, 0 with a
    delay of a step or more), which the exact accelerometer's loop solve needs.

    Before t = 0 the actuators are taken to have held the first command (delay line and lag
    filled with it), as if the controller had held the arm at rest."""
    tau = tau_cmd
    g = jnp.ones((), tau.dtype)
    if models.actuator_buffer:
        L = sensors.tau_buf.shape[0]
        buf = jnp.where(first, jnp.broadcast_to(tau_cmd, sensors.tau_buf.shape), sensors.tau_buf)
        buf = buf.at[jnp.mod(k, L)].set(tau_cmd)
        tau = buf[jnp.mod(k - draw.actuator_delay, L)]
        g = jnp.where(draw.actuator_delay == 0, g, 0.0)
        sensors = sensors._replace(tau_buf=buf)
    if models.actuator_lag:
        a = lag_pole(draw.actuator_bandwidth, dt)
        prev = jnp.where(first, tau, sensors.tau_lag)
        tau = a * prev + (1.0 - a) * tau
        g = g * (1.0 - a)
        sensors = sensors._replace(tau_lag=tau)
    return tau, sensors, g


def feedthrough(models, draw, dt: float, dtype) -> jax.Array:
    """g of :func:`actuate` without stepping it: ∂τ_applied/∂τ_cmd of this step."""
    g = jnp.ones((), dtype)
    if models.actuator_buffer:
        g = jnp.where(draw.actuator_delay == 0, g, 0.0)
    if models.actuator_lag:
        g = g * (1.0 - lag_pole(draw.actuator_bandwidth, dt))
    return g
