"""The files of a tuning study: the tuned gains and full config (TOML), the training history
(netCDF) and its loss plot."""

from __future__ import annotations

import json
import pathlib

import numpy as np

from vacjax import cf, provenance
from vacjax.setup import config as config_lib

from .spec import TuneSpec
from .trainable import TRAINABLE, theta_of


def tuned_config(spec: TuneSpec, z) -> config_lib.Config:
    """The base config with the trained values substituted (rotational rows unchanged)."""
    over = {}
    for key, theta in theta_of(spec.params, z).items():
        p = next(p for p in spec.params if p.key == key)
        if p.index:
            v = list(spec.cfg[key])
            for i, t in zip(p.index, np.atleast_1d(theta)):
                v[i] = float(t)
            over[key] = v
        else:
            over[key] = float(theta)
    return spec.cfg.replace(**over), over


def write_gains(path: pathlib.Path, spec: TuneSpec, over: dict, note: str) -> None:
    nested: dict[str, dict] = {}
    for k, v in over.items():
        sec, name = k.split(".", 1)
        nested.setdefault(sec, {})[name] = v
    header = "".join(f"# {line}\n" for line in note.splitlines())
    path.write_text(header + config_lib.dumps_toml(nested))


def write_history(path: pathlib.Path, spec: TuneSpec, history: list[dict]) -> None:
    import xarray as xr

    steps = np.array([h["step"] for h in history], int)
    data = {
        "loss": ("step", np.array([h["loss"] for h in history]), {"units": "1"}),
        "grad_norm": ("step", np.array([h["grad_norm"] for h in history]),
                      {"long_name": "global norm of d loss / d z (unconstrained)"}),
        "accepted": ("step", np.array([h["accepted"] for h in history], np.int8),
                     {"long_name": "1: update applied; 0: rejected (non-finite)"}),
        "seconds": ("step", np.array([h["seconds"] for h in history]), {"units": "s"}),
    }
    units = {"vel_mse": "m²/s²", "chatter_tv": "N/s", "overspeed": "1", "torque": "1",
             "diverged": "1", "frac_low_speed": "1", "frac_envelope": "1"}
    for t in units:
        data[f"term_{t}"] = ("step", np.array([h[f"term_{t}"] for h in history]),
                             {"units": units[t]})
    for j, c in enumerate(spec.constraints):
        data[f"constraint_{c.metric}"] = (
            "step", np.array([h[f"constraint_{c.metric}"] for h in history]),
            {"units": cf.udunits(c.units), "long_name": f"{c.text} (worst training instance)",
             "bound": c.bound})
        data[f"multiplier_{c.metric}"] = (
            "step", np.array([h["multipliers"][j] for h in history]),
            {"long_name": f"augmented-Lagrangian multiplier of {c.text} at the step"})
    if spec.constraints:
        data["objective"] = ("step", np.array([h["objective"] for h in history]),
                             {"long_name": "risk measure f without the augmented-Lagrangian "
                                           "terms"})
        data["feasible"] = ("step", np.array([h["feasible"] for h in history], np.int8),
                            {"long_name": "1: every constraint held on the training batch"})
    for p in spec.params:
        vals = np.array([h[f"param_{p.key}"] for h in history], float)
        name = p.key.replace(".", "__")
        attrs = {"units": cf.udunits(TRAINABLE[p.key].units), "key": p.key, "lo": p.lo, "hi": p.hi,
                 "transform": p.transform}
        if p.index:
            data[name] = (("step", f"{name}_axis"), vals.reshape(len(steps), -1), attrs)
        else:
            data[name] = ("step", vals.reshape(len(steps)), attrs)
    coords = {"step": steps}
    for p in spec.params:
        if p.index:
            name = p.key.replace(".", "__")
            coords[f"{name}_axis"] = [spec.cfg.spec.axes[i] for i in p.index]
    prov = provenance.provenance()
    ds = xr.Dataset(data, coords=coords,
                    attrs={"Conventions": cf.CONVENTIONS, "title": "vacjax tune history",
                           "git_commit": (prov["git"] or {}).get("commit", ""),
                           "spec": spec.text, "provenance": json.dumps(prov)})
    ds.to_netcdf(path, engine="h5netcdf")


def plot_history(path: pathlib.Path, history: list[dict], fmt: str | None = None) -> pathlib.Path:
    """Training loss and gradient norm per optimiser step (rejected steps marked in red)."""
    from vacjax.studies import figures

    plt = figures.pyplot()
    step = np.array([h["step"] for h in history])
    with figures.style():
        fig, ax = plt.subplots(2, 1, figsize=(3.5, 3.6), sharex=True, constrained_layout=True)
        ax[0].plot(step, [h["loss"] for h in history], "k")
        ax[0].set_ylabel("training loss")
        ax[0].set_yscale("log")
        for s in (h["step"] for h in history if not h["accepted"]):
            ax[0].axvline(s, color="r", lw=0.5)
        ax[1].plot(step, [h["grad_norm"] for h in history], "C0")
        ax[1].set_yscale("log")
        ax[1].set_ylabel("‖∇_z loss‖")
        ax[1].set_xlabel("optimiser step")
        return figures.save(fig, path, fmt)
