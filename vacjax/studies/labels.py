"""Human names and reading units of metrics and config keys, for figures, tables and listings.

Data files keep SI units (``m/s``); what people read is scaled to a unit where the numbers of a
typical study sit between 0.1 and 1000 (``mm/s``). :func:`metric` and :func:`config_key` give a
:class:`Label`; ``label.axis`` is an axis title (``RMS velocity error [mm/s]``) and
``label.format(v)`` a value in the reading unit with three significant digits.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


@dataclasses.dataclass(frozen=True)
class Label:
    """``text``: what the quantity is; ``units``: its stored (SI) unit; ``display``/``scale``:
    the reading unit and the factor from stored to reading (``mm/s``, 1e3); ``doc``: one line
    saying how it is computed."""

    text: str
    units: str = ""
    display: str | None = None
    scale: float = 1.0
    doc: str = ""
    short: str = ""  # a column header (falls back to text)

    @property
    def shown_units(self) -> str:
        return self.units if self.display is None else self.display

    @property
    def axis(self) -> str:
        u = self.shown_units
        return f"{self.text} [{u}]" if u and u != "1" else self.text

    def value(self, v):
        """A stored value (or array) in the reading unit."""
        return np.asarray(v, float) * self.scale if np.ndim(v) else float(v) * self.scale

    def tick(self, v) -> str:
        """A compact coordinate text in the reading unit (``0.5``, ``30``, ``1e-05``)."""
        x = self.value(v)
        return "n/a" if not np.isfinite(x) else f"{x:.3g}"

    def format(self, v, digits: int = 3) -> str:
        """Three significant digits in the reading unit, no exponent for 1e-3 ≤ |v| < 1e5."""
        return fmt(self.value(v), digits)


def fmt(v: float, digits: int = 3) -> str:
    """A number for reading: ``0.0425``, ``4.25``, ``4250``, ``1.2e-05``; ``n/a`` if not finite."""
    if v is None or not np.isfinite(v):
        return "n/a"
    a = abs(v)
    if a == 0:
        return "0"
    if a < 1e-3 or a >= 1e5:
        return f"{v:.{digits - 1}e}"
    decimals = max(digits - 1 - int(math.floor(math.log10(a))), 0)
    return f"{v:.{decimals}f}"


_MM = dict(display="mm", scale=1e3)
_MMS = dict(display="mm/s", scale=1e3)
_PCT = dict(display="%", scale=100.0)

METRICS: dict[str, Label] = {
    "vel_rmse": Label("RMS velocity error", "m/s", **_MMS, short="vel RMS",
                      doc="RMS of ‖ẋ − ẋ_c‖ over translational axes after the transient"),
    "vel_max_abs": Label("max velocity error", "m/s", **_MMS, short="vel max",
                         doc="max of ‖ẋ − ẋ_c‖"),
    "vel_p95_abs": Label("95th-percentile velocity error", "m/s", **_MMS, short="vel p95",
                         doc="95th percentile of ‖ẋ − ẋ_c‖ (256-bin log histogram, "
                             "±3.2 %)"),
    "pos_rmse": Label("RMS position error", "m", **_MM, short="pos RMS",
                      doc="RMS of ‖x − x_c‖"),
    "ref_pos_rmse": Label("RMS reference error", "m", **_MM, short="ref RMS",
                          doc="RMS of ‖x_c − x_r‖ (following; 0 in leading)"),
    "admittance_residual_rms": Label(
        "RMS admittance residual", "N", short="adm. resid.",
        doc="RMS of ‖M_d(ẍ − ẍ_r) + D_d(ẋ − ẋ_r) + K_d(x − x_r) − f_h‖"),
    "chatter_tv": Label("control total variation", "N/s", short="chatter TV",
                        doc="Σ_k Σ_i |u_{k+1,i} − u_{k,i}| / T over translational axes"),
    "chatter_hf": Label("high-frequency control energy", "1", **_PCT, short="chatter HF",
                        doc="fraction of the energy of u (mean removed) above metrics.hf_cutoff"),
    "reach_time": Label("reaching time", "s", display="ms", scale=1e3, short="reach",
                        doc="first time every |σ_i| ≤ φ_i (NaN if never)"),
    "in_layer_frac": Label("time in the boundary layer", "1", **_PCT, short="in layer",
                           doc="fraction of steps with every |σ_i| ≤ φ_i"),
    "reachability_violation_frac": Label(
        "η-reachability violations", "1", **_PCT, short="reach. viol.",
        doc="fraction of steps outside the layer where the true-plant V̇ > −Σ η_i|σ_i|"),
    "gain_conservatism": Label("gain conservatism K/K_req", "1", short="K/K_req",
                               doc="time mean of min_i K_i / K_required,i (< 1: short of "
                                   "reaching)"),
    "overspeed_max": Label("max overspeed", "m/s", **_MMS, short="overspeed",
                           doc="max_i (|ẋ_i| − ẋ_max,i)⁺"),
    "passivity_violations": Label("passivity violations", "1", display="steps", short="pass. viol.",
                                  doc="steps where ½K̇x̃² > μDx̃̇² on some axis"),
    "torque_peak": Label("peak joint torque", "N·m", short="τ peak", doc="max |τ_cmd|"),
    "saturation_frac": Label("time in torque saturation", "1", **_PCT, short="saturated",
                             doc="fraction of steps with some joint at its torque limit"),
    "joint_range_frac": Label("time outside joint range", "1", **_PCT, short="out of range",
                              doc="fraction of steps with some joint outside the real arm's range"),
    "diverged": Label("diverged", "1", display="", short="diverged",
                      doc="1 if NaN or runaway (|ẋ| or |q̇| beyond the metrics limits)"),
    "diverge_time": Label("divergence time", "s", short="div. time",
                          doc="when the instance diverged (NaN if it did not)"),
    "afc_q_margin": Label("AFC stability margin", "1", short="AFC margin",
                          doc="min over time of 1/(Q·ρ(H_w⁻¹Ĥ_w)) with a delayed accelerometer: "
                              "> 1 is stable (NaN without delayed-sensor AFC)"),
    "friction_covered": Label("friction covered", "1", **_PCT, short="friction cov.",
                              doc="fraction of steps on which the told friction bound "
                                  "(controller.friction_bound) covers the true joint friction on "
                                  "every task row; 0 where friction is not told: then "
                                  "gain_conservatism leaves it out"),
    "in_layer_rows": Label("time in the layer, per row", "1", **_PCT, short="in layer/row",
                           doc="fraction of samples with |σ_i| ≤ φ_i, per task row"),
    "reachability_violation_rows": Label(
        "η-reachability violations, per row", "1", **_PCT, short="reach. viol./row",
        doc="per task row, of the samples outside the layer, the fraction violating reaching"),
    "gain_conservatism_rows": Label("gain conservatism, per row", "1", short="conserv./row",
                                    doc="time mean of K_i / K_required,i per task row"),
    "friction_covered_rows": Label("friction covered, per row", "1", **_PCT,
                                   short="friction cov./row",
                                   doc="per task row, fraction of steps on which the told "
                                       "friction bound covers the true friction"),
    "coupled_oscillation": Label("coupled oscillation index", "1", short="osc. index",
                                 doc="peak windowed share of the measured force's power above "
                                     "metrics.osc_cutoff (vacjax.sim.interaction)"),
    "human_energy": Label("human energy", "J", short="human energy",
                          doc="∫ f_h·ẋ dt: work the human did on the handle"),
    "human_effort": Label("human effort", "N·s", short="effort",
                          doc="∫ |f_h| dt over the translational rows"),
    "target_error": Label("final target error", "m", **_MM, short="target err.",
                          doc="|x − x_target| at the end of the run"),
    "time_to_target": Label("time to target", "s", short="t to target",
                            doc="first time within metrics.target_tol of the target (NaN: never)"),
    "contact_force_peak": Label("peak contact force", "N", short="contact peak",
                                doc="largest surface contact force"),
    "contact_penetration_peak": Label("peak penetration", "m", **_MM, short="penetration",
                                      doc="deepest penetration into the surface"),
    "contact_bounces": Label("contact bounces", "1", display="", short="bounces",
                             doc="contact losses after the first contact"),
    "limit_cycle": Label("limit cycle", "1", display="", short="limit cycle",
                         doc="1 if the torque was held in a saturated, sign-alternating "
                             "oscillation (≥ 25 Hz for 0.2 s): bounded, so never 'diverged'"),
}

# Keys a study sweeps or tunes, named as a paper would name them; the rest fall back to the
# schema's text.
_CONFIG: dict[str, Label] = {
    "plant.mass_error_scale": Label("model-error exponent s", "1"),
    "plant.ft_noise_std": Label("F/T noise std", "N"),
    "plant.acc_noise_std": Label("accelerometer noise std", "m/s²"),
    "plant.torque_limit_scale": Label("torque-limit scale", "1"),
    "admittance.M": Label("desired inertia M_d", "kg"),
    "admittance.f_n": Label("nominal force f_n", "N"),
    "admittance.xdot_max": Label("speed limit ẋ_max", "m/s", **_MMS),
    "admittance.xdot_min": Label("low-speed threshold ẋ_min", "m/s", **_MMS),
    "controller.K": Label("sliding gain K", "N"),
    "controller.phi": Label("boundary layer φ", "m/s", **_MMS),
    "controller.lam": Label("layer slope λ = K/φ", "N·s/m"),
    "controller.Lambda": Label("surface slope Λ", "1/s"),
    "controller.Q": Label("acceleration-feedback gain Q", "1"),
    "controller.filter_fc": Label("filter cut-off", "Hz"),
    "controller.psmf_R": Label("PSMF bound R", "m/s⁴"),
    "controller.delta_scale": Label("uncertainty-bound scale", "1"),
    "controller.eta": Label("reachability margin η", "N"),
    "controller.surface": Label("sliding surface"),
    "controller.gain": Label("gain law"),
    "controller.bound": Label("‖ẍ_s‖ bound"),
    "controller.switching": Label("switching function"),
    "controller.filter": Label("acceleration filter"),
    "sim.dt": Label("time step", "s", display="ms", scale=1e3),
    "sim.duration": Label("duration", "s"),
}


def metric(name: str) -> Label:
    """The label of a metric (unknown names label themselves)."""
    return METRICS.get(name, Label(name))


def config_key(key: str | None, fallback: str = "") -> Label:
    """The label of a config key: a curated name, else the first clause of its schema doc."""
    if key is None:
        return Label(fallback)
    if key in _CONFIG:
        return _CONFIG[key]
    from vacjax.setup import config as config_lib

    field = config_lib.SCHEMA.get(key)
    if field is None:
        return Label(key)
    text = field.doc.split(" (")[0].split(";")[0]
    if field.units and text.endswith(f", {field.units}"):
        text = text[: -len(field.units) - 2]
    return Label(text, field.units)


def statistic(stat: str, name: str) -> Label:
    """The label of ``stat`` (mean, median, p95, max, min, frac_gt:T) of a metric."""
    lab = metric(name)
    if stat.startswith("frac_gt:"):
        thr = float(stat.split(":", 1)[1])
        unit = f" {lab.shown_units}" if lab.shown_units not in ("", "1") else ""
        shown = lab.format(thr) + unit
        return Label(f"fraction with {lab.text} > {shown}", "1", **_PCT)
    words = {"mean": "mean", "median": "median", "p95": "95th pct. of", "max": "max of",
             "min": "min of"}.get(stat, stat)
    return dataclasses.replace(lab, text=f"{words} {lab.text}")
