"""The figure gallery laid out like the paper's: one column of panels per scenario (force,
velocity, position, σ, gain), and Fig. 17's boxplots of the three methods."""

from __future__ import annotations

import numpy as np

from .result import Result, abs_vel_error


PANEL_LETTERS = "abcdefgh"


def _plot_columns(results: dict[str, Result], names, path, title, fmt: str = "png",
                  dpi: int | None = None):
    """Paper-like panels: one column per scenario; rows force, velocity (actual vs admittance,
    with the 5–95 % band of ẋ over the recorded instances), position (following), σ with ±φ,
    the sliding gain (and K⁰). Drawn at print size: 3.4 in per column (one journal column),
    velocities in mm/s. Returns the written path."""
    from vacjax.studies import figures

    plt = figures.pyplot()
    with figures.style():
        return _draw_columns(plt, figures, results, names, path, title, fmt, dpi)


def _draw_columns(plt, figures, results, names, path, title, fmt, dpi):
    following = any(results[n].cfg["sim.mode"] == "following" for n in names)
    rows = ["force", "velocity"] + (["position"] if following else []) + ["sigma", "gain"]
    ncol = len(names)
    twins = []  # (column, K_d axes) of the following columns' position rows
    fig, axes = plt.subplots(len(rows), ncol, figsize=(3.5 * ncol, 1.3 * len(rows) + 0.9),
                             sharex="col", squeeze=False)
    for c, name in enumerate(names):
        res = results[name]
        cfg, tr = res.cfg, res.traj
        i = cfg["force.axis"]
        ax_name = cfg.spec.axes[i]
        t = tr["t"][0]
        stride = max(1, t.size // 2000)  # keep the PNGs small; chatter is still visible
        sl = slice(None, None, stride)
        for r_, row in enumerate(rows):
            ax = axes[r_, c]
            if row == "force":
                if not np.allclose(tr["f_meas"][0, :, i], tr["f_h"][0, :, i]):
                    ax.plot(t[sl], tr["f_meas"][0, sl, i], color="0.65", lw=0.4, label="F/T")
                ax.plot(t, tr["f_h"][0, :, i], "k", lw=1.1, label="$f_h$")
                ax.set_ylabel(f"$f_{{{ax_name}}}$ [N]")
            elif row == "velocity":
                if tr["xdot"].shape[0] > 2:
                    lo, hi = np.percentile(tr["xdot"][1:, :, i], [5, 95], axis=0)
                    ax.fill_between(t[sl], 1e3 * lo[sl], 1e3 * hi[sl], color="tab:blue",
                                    alpha=0.18, lw=0,
                                    label="ẋ 5–95 %")
                ax.plot(t[sl], 1e3 * tr["xdot_c"][0, sl, i], "r--", lw=1.2, label=r"$\dot x_c$")
                ax.plot(t[sl], 1e3 * tr["xdot"][0, sl, i], "b", lw=0.7, label=r"$\dot x$")
                if cfg["sim.mode"] == "following":
                    ax.plot(t[sl], 1e3 * tr["xdot_r"][0, sl, i], "g:", lw=1.0, label=r"$\dot x_r$")
                vmax = cfg["admittance.xdot_max"][i]
                for s in (-vmax, vmax):
                    ax.axhline(1e3 * s, color="0.5", lw=0.5, ls=":")
                ax.set_ylabel(rf"$\dot x_{{{ax_name}}}$ [mm/s]")
            elif row == "position":
                if cfg["sim.mode"] == "following":
                    ax.plot(t[sl], tr["x_r"][0, sl, i], "g:", lw=1.1, label="$x_r$")
                ax.plot(t[sl], tr["x_c"][0, sl, i], "r--", lw=1.1, label="$x_c$")
                ax.plot(t[sl], tr["x"][0, sl, i], "b", lw=0.7, label="$x$")
                ax.set_ylabel(f"${ax_name}$ [m]")
                if cfg["sim.mode"] == "following":
                    a2 = ax.twinx()
                    a2.plot(t[sl], tr["K_d"][0, sl, i], color="tab:orange", lw=0.8)
                    a2.set_ylabel("$K_d$ [N/m]", color="tab:orange")
                    twins.append((c, a2))
            elif row == "sigma":
                ax.plot(t[sl], 1e3 * tr["sigma"][0, sl, i], "b", lw=0.6, label=r"$\sigma$")
                if cfg["controller.switching"] != "sign":
                    ax.plot(t[sl], 1e3 * tr["phi"][0, sl, i], "k--", lw=0.7, label=r"$\pm\phi$")
                    ax.plot(t[sl], -1e3 * tr["phi"][0, sl, i], "k--", lw=0.7)
                ax.set_ylabel(rf"$\sigma_{{{ax_name}}}$ [mm/s]")
            elif row == "gain":
                if cfg["controller.gain"] == "reachability":
                    ax.plot(t[sl], tr["K0"][0, sl, i], color="0.6", lw=0.5, label="$K^0$ (31)")
                ax.plot(t[sl], tr["K"][0, sl, i], "m", lw=1.0, label="$K_{smc}$")
                ax.set_ylabel(f"$K_{{{ax_name}}}$ [N]")
                ax.set_xlabel("time [s]")
            if c == 0 or row != "force":
                ax.legend(loc="best", frameon=False, handlelength=1.5, borderaxespad=0.2)
        m = res.metrics
        axes[0, c].set_title(
            f"({PANEL_LETTERS[c + 1] if ncol > 1 else 'a'}) {name}\n"
            f"median vel_rmse {np.nanmedian(m['vel_rmse']) * 1e3:.2f} mm/s, "
            f"chatter_tv {np.nanmedian(m['chatter_tv']):.3g} N/s", fontsize=figures.MIN_FONT)
    title_top = 0.05  # inches: the wrapped title, then the two-line column titles
    lines = figures.suptitle(fig, title, fontsize=9, top=title_top)
    # below the panels: tick labels and the time label
    figures.place_grid(fig, axes, twins, bottom=0.42, top=title_top + 0.16 * lines + 0.42,
                       hspace=0.14)
    return figures.save(fig, path, fmt, dpi or figures.DPI)


FIG_TITLES = {
    "fig1": "Fig. 1e/f — conventional surface (eq. 9), planar2: leading vs following",
    "fig2": "Fig. 2 — velocity surface (eq. 11), planar2, human-leading",
    "fig3": "Fig. 3b/c — proposed surface (eq. 26), planar2: leading and following",
    "fig5": "Fig. 5b/c — constant K vs reachability gain (eqs. 30–32), large mass error",
    "fig6": "Fig. 6 — thin boundary layer φ = 0.03 (chattering)",
    "fig7": "Fig. 7 — variable boundary layer (eqs. 48–50), λ = 250 1/s",
    "fig8": "Fig. 8b/c — variable layer + AFC (Q = 3): leading and following",
    "fig9": "Fig. 9 — experiment-like, constant K = 20 N, exact model, noisy sensors",
    "fig10": "Fig. 10 — constant K = 70 N",
    "fig11": "Fig. 11 — constant K = 20 N, believed m₁ = 2.3, m₃ = 0.65 kg",
    "fig12": "Fig. 12 — reachability gain + variable layer, no AFC",
    "fig13": "Fig. 13 — AFC Q = 3 on the unfiltered accelerometer",
    "fig14": "Fig. 14 — AFC with low-pass + PSMF filter",
    "fig16": "Fig. 16 — believed m₃ = 2.75 kg, filtered AFC",
    "fig18": "Fig. 18 — human-following, filtered AFC",
}

FIG17 = (("constant K\n(Fig. 9)", "paper-fig9"), ("variable K, no AFC\n(Fig. 12)", "paper-fig12"),
         ("variable K + filtered AFC\n(Fig. 14)", "paper-fig14"))


def plot_fig17(results: dict[str, Result], path, fmt: str = "png", dpi: int | None = None):
    """Fig. 17: boxplot of |ẋ − ẋ_c| of the three methods — (a) all samples of the recorded
    instances pooled (like the paper's five runs), (b) per-instance RMS over the N instances."""
    from vacjax.studies import figures

    plt = figures.pyplot()
    with figures.style():
        fig, ax = plt.subplots(1, 2, figsize=(7.0, 3.2), constrained_layout=True)
        return _draw_fig17(figures, fig, ax, results, path, fmt, dpi)


def _draw_fig17(figures, fig, ax, results, path, fmt, dpi):
    labels = [lab for lab, _ in FIG17]
    pooled = [abs_vel_error(results[s]) * 1e3 for _, s in FIG17]
    ax[0].boxplot(pooled, showfliers=True, flierprops=dict(markersize=1, alpha=0.2),
                  whis=1.5)
    ax[0].set_xticks([1, 2, 3], labels)
    n_sub = results[FIG17[0][1]].traj["xdot"].shape[0] - 1
    ax[0].set_title(f"(a) |ẋ − ẋ_c| samples, {n_sub} recorded instances")
    ax[0].set_ylabel("|ẋ − ẋ_c| [mm/s]")
    ax[0].set_yscale("log")
    per = [results[s].metrics["vel_rmse"] * 1e3 for _, s in FIG17]
    ax[1].boxplot(per, showfliers=True, flierprops=dict(markersize=2))
    ax[1].set_xticks([1, 2, 3], labels)
    ax[1].set_title(f"(b) per-instance RMS, N = {per[0].size}")
    ax[1].set_ylabel("RMS velocity error [mm/s]")
    ax[1].set_yscale("log")
    figures.suptitle(fig, "Fig. 17 — absolute velocity-tracking error of the three methods",
                     fontsize=9)
    return figures.save(fig, path, fmt, dpi or figures.DPI)
