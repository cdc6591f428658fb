"""``vacjax simulate``: one scenario → trajectory.nc, summary.json, figure.png."""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time
from typing import Any

import jax
import numpy as np

from vacjax import cf, compile_progress, outputs, provenance
from vacjax.plant import own
from vacjax.setup import assemble
from vacjax.setup import config as config_lib
from vacjax.sim import metrics as met
from vacjax.sim import rollout
from vacjax.setup.scenarios import DEFAULT_SCENARIO, list_scenarios

TRAJECTORY_VARS = {
    # name: (record key, dims, units, description)
    "x": ("x", ("time", "axis"), "m | rad", "handle task position"),
    "xdot": ("xdot", ("time", "axis"), "m/s | rad/s", "handle task velocity"),
    "x_c": ("x_c", ("time", "axis"), "m | rad", "admittance command x_c"),
    "xdot_c": ("xdot_c", ("time", "axis"), "m/s | rad/s", "desired admittance velocity"),
    "xdot_s": ("xdot_s", ("time", "axis"), "m/s | rad/s", "integral of x_s acceleration"),
    "x_r": ("x_r", ("time", "axis"), "m | rad", "reference trajectory (following)"),
    "sigma": ("sigma", ("time", "axis"), "m/s | rad/s", "sliding variable"),
    "u": ("u", ("time", "axis"), "N | N·m", "task-space control force"),
    "tau": ("tau", ("time", "joint"), "N·m", "applied joint torque (saturated)"),
    "f_h": ("f_h", ("time", "axis"), "N | N·m", "true human wrench at the handle"),
    "f_meas": ("f_meas", ("time", "axis"), "N | N·m", "F/T sensor reading"),
    "K": ("K", ("time", "axis"), "N | N·m", "sliding gain in use"),
    "K0": ("K0", ("time", "axis"), "N | N·m", "gain of eq. 31 before the layer filter"),
    "phi": ("phi", ("time", "axis"), "m/s | rad/s", "boundary layer thickness"),
    "D": ("D", ("time", "axis"), "N·s/m | N·m·s/rad", "admittance damping"),
    "K_d": ("K_d", ("time", "axis"), "N/m | N·m/rad", "admittance stiffness"),
    "xdd": ("xdd", ("time", "axis"), "m/s² | rad/s²", "true handle acceleration"),
    "xdd_meas_f": ("xdd_meas_f", ("time", "axis"), "m/s² | rad/s²",
                   "filtered measured acceleration"),
    "xdd_s": ("xdd_s", ("time", "axis"), "m/s² | rad/s²", "equivalent acceleration (eq. 25)"),
    "xdd_s_f": ("xdd_s_f", ("time", "axis"), "m/s² | rad/s²",
                "filtered equivalent acceleration"),
    "q": ("q", ("time", "joint"), "rad", "joint angles"),
    "manipulability": ("manipulability", ("time",), "1", "sqrt det(J Jᵀ)"),
    "x_int": ("x_int", ("time", "axis"), "m | rad", "human's intended handle position"),
    "f_env": ("f_env", ("time", "axis"), "N | N·m", "contact force of the surface on the handle"),
}


def simulate(cfg: config_lib.Config, record_every: int | None = None, draw=None):
    """Run one configured instance. Returns (metrics as floats, trajectory as numpy, timing).

    ``draw``: ``(dist, seed, index)`` runs instance ``index`` of cell 0 of the randomised batch
    ``randomize.cell_keys(seed, 0, ·)`` of the distribution ``dist`` (a ``[random]`` table)
    instead of the config's nominal instance — the draw a sweep, a tuning or a certificate ran."""
    import dataclasses

    from vacjax.setup import randomize

    rec = cfg["sim.record_every"] if record_every is None else record_every
    setup, params, inst = assemble.from_config(cfg, record_every=max(rec, 1))
    if draw is not None:
        dist, seed, index = draw
        setup = dataclasses.replace(setup, noisy=randomize.is_noisy(cfg, dist),
                                    fidelity=randomize.fidelity_setup(cfg, dist))
        batch = randomize.draw_batch(cfg, dist, randomize.cell_keys(int(seed), 0,
                                                                    np.array([int(index)])))
        inst = jax.tree.map(lambda a: a[0], batch)
    t0 = time.perf_counter()
    fn = compile_progress.compile_program(
        jax.jit(lambda p, i: rollout.run(setup, p, i)[:2]), params, inst,
        what=f"closed loop for {compile_progress.describe_batch(1, setup)}")
    with compile_progress.timed(f"simulating {cfg['sim.duration']} s"):
        metrics, traj = jax.block_until_ready(fn(params, inst))
    elapsed = time.perf_counter() - t0
    # scalars as floats; the per-row metrics (metrics.ROW_METRIC_NAMES) as lists, one per task row
    metrics = {k: float(v) if np.ndim(v) == 0 else [float(x) for x in np.asarray(v)]
               for k, v in metrics.items()}
    traj = {k: np.asarray(v) for k, v in traj.items() if v is not None}
    return metrics, traj, elapsed


def _json_safe(metrics: dict[str, float]) -> dict[str, Any]:
    safe = lambda v: None if not math.isfinite(v) else v
    return {k: [safe(x) for x in v] if isinstance(v, list) else safe(v) for k, v in metrics.items()}


def summary_dict(cfg: config_lib.Config, metrics: dict[str, float]) -> dict[str, Any]:
    return {
        "scenario": cfg.scenario,
        "metrics": _json_safe(metrics),
        "units": met.UNITS,
        "config": cfg.to_dict(),
        "seed": cfg.seed,
        **({"arm": cfg.arm} if cfg.arm else {}),  # what loading and fitting the arm chose
        "files": own.input_files(cfg.spec, cfg["force.file"] if cfg["force.profile"] == "file"
                                 else ""),
        **provenance.provenance(),
    }


def trajectory_dataset(cfg: config_lib.Config, traj: dict[str, np.ndarray], metrics=None):
    import xarray as xr

    spec = cfg.spec
    data_vars = {}
    for name, (key, dims, units, desc) in TRAJECTORY_VARS.items():
        if key in traj:
            attrs = (cf.axis_variable_attrs(units, spec.rotational) if "axis" in dims
                     else {"units": cf.udunits(units)})
            data_vars[name] = (dims, traj[key], {**attrs, "long_name": desc})
    from vacjax.plant.models import load_mj_model

    mj = load_mj_model(spec)  # the resolved spec: a user's file, never a shipped name
    joints = [mj.joint(j).name for j in range(mj.njnt)]
    prov = provenance.provenance()
    attrs = {
        "Conventions": cf.CONVENTIONS,
        "title": f"vacjax simulate {cfg.scenario or 'custom'}",
        "source": f"vacjax {prov['versions'].get('vacjax', '')}",
        "git_commit": (prov["git"] or {}).get("commit", ""),
        "scenario": cfg.scenario or "",
        "config_toml": cfg.to_toml(),
        "seed": cfg.seed,
        "provenance": json.dumps(prov),
    }
    if metrics is not None:
        attrs["metrics"] = json.dumps(_json_safe(metrics))
    return xr.Dataset(
        data_vars,
        coords={"time": ("time", traj["t"], {"units": "s", "standard_name": "time",
                                             "long_name": "simulated time"}),
                "axis": ("axis", list(spec.axes), {"long_name": "task-space axis"}),
                "joint": ("joint", joints, {"long_name": "joint name"})},
        attrs=attrs,
    )


def plot(cfg: config_lib.Config, traj: dict[str, np.ndarray], path: pathlib.Path,
         fmt: str | None = None) -> pathlib.Path:
    """Force, velocity vs the desired admittance response, σ with the layer, the sliding gain —
    in the manner of the paper's Figs. 5, 7 and 8 (the pushed axis). Velocities in mm/s (rad/s
    on a rotational axis). Returns the written path (suffix from ``fmt``)."""
    from vacjax.studies import figures

    if cfg["force.profile"] == "human" or cfg["env.wall"]:
        return plot_interaction(cfg, traj, path, fmt)
    plt = figures.pyplot()
    with figures.style():
        return _plot(plt, figures, cfg, traj, path, fmt)


def _plot(plt, figures, cfg, traj, path, fmt):
    spec = cfg.spec
    i = cfg["force.axis"]
    name = spec.axes[i]
    rot = spec.rotational[i]
    v_scale, v_unit = (1.0, "rad/s") if rot else (1e3, "mm/s")  # reading units
    f_unit = "N·m" if rot else "N"
    following = cfg["sim.mode"] == "following"
    t = traj["t"]
    rows = 5 if following else 4
    fig, ax = plt.subplots(rows, 1, figsize=(7.0, 1.6 * rows + 0.5), sharex=True,
                           constrained_layout=True)
    ax[0].plot(t, traj["f_h"][:, i], "k", lw=1.2, label="$f_h$ (true)")
    if not np.allclose(traj["f_meas"][:, i], traj["f_h"][:, i]):
        ax[0].plot(t, traj["f_meas"][:, i], color="0.6", lw=0.5, label="F/T reading")
    ax[0].set_ylabel(f"force {name} [{f_unit}]")
    ax[0].legend(loc="best")
    ax[1].plot(t, v_scale * traj["xdot_c"][:, i], "r--", lw=1.4, label=r"$\dot x_c$ (admittance)")
    ax[1].plot(t, v_scale * traj["xdot"][:, i], "b", lw=1.0, label=r"$\dot x$ (actual)")
    if following:
        ax[1].plot(t, v_scale * traj["xdot_r"][:, i], "g:", lw=1.2, label=r"$\dot x_r$")
    ax[1].axhline(-v_scale * cfg["admittance.xdot_max"][i], color="0.5", lw=0.6, ls=":")
    ax[1].axhline(v_scale * cfg["admittance.xdot_max"][i], color="0.5", lw=0.6, ls=":")
    ax[1].set_ylabel(f"velocity {name} [{v_unit}]")
    ax[1].legend(loc="best")
    k = 2
    if following:
        ax[2].plot(t, traj["x_r"][:, i], "g:", lw=1.2, label="$x_r$")
        ax[2].plot(t, traj["x_c"][:, i], "r--", lw=1.2, label="$x_c$")
        ax[2].plot(t, traj["x"][:, i], "b", lw=1.0, label="$x$")
        ax2 = ax[2].twinx()
        ax2.plot(t, traj["K_d"][:, i], color="tab:orange", lw=0.8)
        ax2.set_ylabel("$K_d$ [N/m]", color="tab:orange")
        ax[2].set_ylabel(f"position {name} [m]")
        ax[2].legend(loc="best")
        k = 3
    ax[k].plot(t, v_scale * traj["sigma"][:, i], "b", lw=0.8, label=r"$\sigma$")
    if cfg["controller.switching"] != "sign":
        ax[k].plot(t, v_scale * traj["phi"][:, i], "k--", lw=0.8, label=r"$\pm\phi$")
        ax[k].plot(t, -v_scale * traj["phi"][:, i], "k--", lw=0.8)
    ax[k].set_ylabel(r"$\sigma$ " + f"{name} [{v_unit}]")
    ax[k].legend(loc="best")
    ax[k + 1].plot(t, traj["K"][:, i], "m", lw=1.0, label="$K_{smc}$")
    if cfg["controller.gain"] == "reachability":
        ax[k + 1].plot(t, traj["K0"][:, i], color="0.6", lw=0.6, label="$K^0$ (eq. 31)")
    ax[k + 1].set_ylabel(f"gain {name} [{f_unit}]")
    ax[k + 1].set_xlabel("time [s]")
    ax[k + 1].legend(loc="best")
    figures.suptitle(fig, f"{cfg.scenario or 'custom'} — {spec.name}, {cfg['sim.mode']}")
    return figures.save(fig, path, fmt)


def plot_interaction(cfg: config_lib.Config, traj: dict[str, np.ndarray],
                     path: pathlib.Path, fmt: str | None = None) -> pathlib.Path:
    """Human and environment in the loop, on the axis of the reach (or of the surface normal):
    intention vs handle (and the surface), the human's force, the F/T reading and the contact
    force, the velocity, and the coupled-oscillation index (:mod:`vacjax.sim.interaction`)."""
    from vacjax.sim import interaction
    from vacjax.studies import figures

    plt = figures.pyplot()

    spec = cfg.spec
    rows = [j for j, tr in enumerate(spec.translational) if tr]
    target = np.abs(np.asarray(cfg["human.target"]))
    if cfg["force.profile"] == "human" and target.max() > 0:
        i = int(np.argmax(target))
    elif cfg["env.wall"]:
        i = rows[int(np.argmax(np.abs(cfg["env.normal"])))]
    else:
        i = cfg["force.axis"]
    name = spec.axes[i]
    t = traj["t"]
    dt = float(t[1] - t[0]) if t.size > 1 else cfg["sim.dt"]
    highpass = met.highpass_coefficients(min(cfg["metrics.osc_cutoff"], 0.45 / dt), dt)
    index = interaction.index_series(traj["f_meas"][:, rows], dt, cfg["metrics.osc_window"],
                                     highpass)
    fig, ax = plt.subplots(4, 1, figsize=(7.5, 8.0), sharex=True, constrained_layout=True)
    if cfg["force.profile"] == "human":
        ax[0].plot(t, traj["x_int"][:, i], "g--", lw=1.2, label="$x_{int}$ (intention)")
    ax[0].plot(t, traj["x"][:, i], "b", lw=1.0, label="$x$ (handle)")
    ax[0].plot(t, traj["x_c"][:, i], "r:", lw=1.0, label="$x_c$ (admittance)")
    if cfg["env.wall"]:
        normal = np.zeros(spec.n)
        normal[rows] = np.asarray(cfg["env.normal"]) / np.linalg.norm(cfg["env.normal"])
        if abs(normal[i]) > 1e-6:  # the surface's coordinate on this axis, others at the start
            ax[0].axhline(traj["x"][0, i] + cfg["env.offset"] / normal[i], color="k", lw=1.5,
                          label="surface")
    ax[0].set_ylabel(f"position {name} [m]")
    ax[0].legend(loc="best", fontsize=8)
    ax[1].plot(t, traj["f_h"][:, i], "k", lw=1.2, label="$f_h$ (hand, applied)")
    ax[1].plot(t, traj["f_meas"][:, i], color="0.55", lw=0.7, label="F/T reading")
    if cfg["env.wall"]:
        ax[1].plot(t, traj["f_env"][:, i], "tab:orange", lw=1.0, label="$f_{env}$ (surface)")
    ax[1].set_ylabel(f"force {name} [N]")
    ax[1].legend(loc="best", fontsize=8)
    ax[2].plot(t, traj["xdot_c"][:, i], "r--", lw=1.2, label=r"$\dot x_c$")
    ax[2].plot(t, traj["xdot"][:, i], "b", lw=1.0, label=r"$\dot x$")
    ax[2].set_ylabel(f"velocity {name} [m/s]")
    ax[2].legend(loc="best", fontsize=8)
    ax[3].plot(t, index, "m", lw=1.0, label="oscillation index $I$")
    ax[3].axhline(interaction.OSC_THRESHOLD, color="0.5", lw=0.6, ls=":",
                  label=f"flag ({interaction.OSC_THRESHOLD:g})")
    ax[3].set_ylim(-0.02, 1.02)
    ax[3].set_ylabel(f"$I$ (> {cfg['metrics.osc_cutoff']:g} Hz)")
    ax[3].set_xlabel("time [s]")
    ax[3].legend(loc="best", fontsize=8)
    K = f"{cfg['human.K'][i]:g}"
    if cfg["human.stiffen_time"] > 0:
        K += f" → {cfg['human.K_final'][i]:g}"
    who = f"human K = {K} N/m" if cfg["force.profile"] == "human" else cfg["force.profile"]
    wall = f", surface {cfg['env.K']:g} N/m" if cfg["env.wall"] else ""
    fig.suptitle(f"{cfg.scenario or 'custom'} — {spec.name}, {who}{wall}, "
                 f"M_d = {cfg['admittance.M'][i]:g} kg", fontsize=10)
    return figures.save(fig, path, fmt)


OUTPUT_FILES = ("summary.json", "trajectory.nc", "figure.png", "figure.pdf", "figure.svg")


# float32 numbers of one recorded sample per model dimension (a generous count of the
# trajectory's (time, axis) and (time, joint) variables), and the copies a run holds of it
# (device result, host array, the NetCDF writer's buffer).
TRAJECTORY_COPIES = 3


def trajectory_bytes(cfg, record_every: int | None = None) -> int:
    """Upper estimate of the memory the recorded trajectory of one run takes."""
    rec = max(cfg["sim.record_every"] if record_every is None else record_every, 1)
    samples = cfg.n_steps // rec + 1
    width = max(cfg.spec.n, len(cfg.spec.q0), 1)
    return TRAJECTORY_COPIES * samples * len(TRAJECTORY_VARS) * width * 4


def check_trajectory_memory(cfg, record_every: int | None = None) -> None:
    """Refuse, before any tracing, a run whose trajectory cannot fit this machine's memory,
    with the estimate and the decimation that would fit."""
    from vacjax.studies.sweep.memory import available_memory_mb

    need = trajectory_bytes(cfg, record_every) / 2**20
    have = available_memory_mb(fraction=0.5, per_device=False)
    if need > have:
        rec = max(cfg["sim.record_every"] if record_every is None else record_every, 1)
        fit = int(rec * need / have) + 1
        raise config_lib.ConfigError(
            f"sim.duration = {cfg['sim.duration']!r}: the trajectory of {cfg.n_steps // rec + 1} "
            f"samples needs ≈ {need:.0f} MB, more than the ≈ {have:.0f} MB available; expected "
            f"a shorter run or --record-every {fit} or more")


def check_out(out: str | pathlib.Path) -> pathlib.Path:
    """``--out`` before any work: a writable directory that is absent, empty or holds only a
    previous run's outputs (the whole directory is replaced atomically)."""
    p = outputs.check_dir(out)
    if p.is_dir():
        foreign = sorted(x.name for x in p.iterdir() if x.name not in OUTPUT_FILES)
        if foreign:
            raise outputs.OutputError(
                f"--out {str(p)!r}: holds other files ({', '.join(foreign[:3])}"
                f"{' …' if len(foreign) > 3 else ''}); simulate replaces the whole directory, so "
                f"expected an absent, empty or previous simulate directory")
    return p


def write_outputs(out: pathlib.Path, cfg, metrics, traj, fmt: str = "png") -> None:
    """The three files, built in a hidden sibling and swapped in as one directory: a kill
    leaves the previous run's complete set or this one's, never a mix."""
    out = pathlib.Path(out)
    with outputs.exclusive(out, "simulate output"), outputs.staged_dir(out) as tmp:
        (tmp / "summary.json").write_text(json.dumps(summary_dict(cfg, metrics), indent=2) + "\n")
        ds = trajectory_dataset(cfg, traj, metrics)
        ds.to_netcdf(tmp / "trajectory.nc", engine="h5netcdf")
        plot(cfg, traj, tmp / "figure", fmt)


def add_config_args(p: argparse.ArgumentParser, default_scenario: str | None = None) -> None:
    p.add_argument("--scenario", default=default_scenario, help="named scenario (see --list)")
    p.add_argument("--config", action="append", default=[], metavar="FILE",
                   help="TOML file(s) layered over the scenario")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one key (repeatable), e.g. --set controller.K=70")


def register(sub) -> None:
    p = sub.add_parser("simulate", help="run one scenario, write trajectory.nc, summary.json, figure.png")
    add_config_args(p, DEFAULT_SCENARIO)
    p.add_argument("--out", default="out/simulate", help="output directory")
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    from vacjax.studies import figures

    figures.add_format_argument(p)
    p.add_argument("--record-every", type=int, default=None,
                   help="trajectory decimation in steps (default: sim.record_every)")
    p.add_argument("--draw", default=None, metavar="FILE",
                   help="TOML whose [random] table is a distribution: run one of its draws "
                        "(--draw-seed, --draw-index) instead of the nominal instance")
    p.add_argument("--draw-seed", type=int, default=0, help="seed of the drawn batch")
    p.add_argument("--draw-index", type=int, default=0, help="index of the instance in it")
    p.set_defaults(func=main)


def _draw_arg(args, cfg):
    """(dist, seed, index) of --draw, validated (None without it)."""
    if getattr(args, "draw", None) is None:
        return None
    from vacjax.setup import randomize, schema

    path = pathlib.Path(args.draw)
    dist = schema.read_toml(path, "--draw")[1].get("random")
    if not isinstance(dist, dict):
        raise config_lib.ConfigError(f"--draw {args.draw!r}: expected a TOML file with a "
                                     f"[random] table")
    randomize.validate(dist, cfg)
    for name in ("draw_seed", "draw_index"):
        v = getattr(args, name)
        if not 0 <= v < 2**63:
            raise config_lib.ConfigError(f"--{name.replace('_', '-')} {v}: expected an integer "
                                         f"in [0, 2**63)")
    return dist, args.draw_seed, args.draw_index


def main(args) -> int:
    if args.list:
        for name, desc in list_scenarios():
            print(f"{name:28s} {desc}")
        return 0
    if args.record_every is not None and args.record_every < 1:
        raise config_lib.ConfigError(f"--record-every {args.record_every}: expected a positive "
                                     f"number of steps between recorded samples")
    cfg = config_lib.load(args.scenario, tuple(args.config), tuple(args.set))
    config_lib.check_scored(cfg)
    if args.record_every is not None and args.record_every > cfg.n_steps:
        raise config_lib.ConfigError(
            f"--record-every {args.record_every}: longer than the run ({cfg.n_steps} steps of "
            f"sim.dt); expected at most {cfg.n_steps}")
    check_trajectory_memory(cfg, args.record_every)
    draw = _draw_arg(args, cfg)
    out = check_out(args.out)
    print(f"vacjax simulate: scenario {cfg.scenario}, model {cfg['sim.model']}, "
          f"{cfg['sim.duration']} s at dt = {cfg['sim.dt']} s on {provenance.device()}"
          + (f", instance {args.draw_index} of the draws of {args.draw} (seed {args.draw_seed})"
             if draw else ""), file=sys.stderr)
    metrics, traj, elapsed = simulate(cfg, args.record_every, draw)
    write_outputs(out, cfg, metrics, traj, args.format)
    print(f"compile + run {elapsed:.1f} s; wrote {out}/trajectory.nc, summary.json, "
          f"figure.{args.format}", file=sys.stderr)
    from vacjax.studies import labels

    shown = ("vel_rmse", "vel_max_abs", "chatter_tv", "overspeed_max", "diverged")
    if cfg["force.profile"] == "human" or cfg["env.wall"]:
        shown += ("coupled_oscillation", "human_energy", "target_error", "time_to_target",
                  "contact_force_peak", "contact_bounces")
    for k in shown:
        lab = labels.metric(k)
        unit = "" if lab.shown_units in ("", "1") else f" {lab.shown_units}"
        print(f"  {lab.text:32s} {lab.format(metrics[k])}{unit}   ({k})")
    return 0
