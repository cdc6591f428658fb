"""What the sensitivity study writes: per claim the ranked factors with their indices and CIs,
the region where its verdict holds and a one-line deciding-factor statement (SENSITIVITY.md,
sensitivity.json, samples.npz), a bar chart of the indices per claim (indices.png) and the
verdict over each claim's two top factors (verdict_maps.png)."""

from __future__ import annotations

import json
import math
import pathlib
from typing import Any

import numpy as np

from . import analysis

AGREE = 0.8  # a threshold "decides" a verdict where this fraction of the points agree with it
BINS = 4


def _fmt(x: float) -> str:
    return f"{x:.3g}" if x == 0 or abs(x) >= 1e-3 else f"{x:.2e}"


def _run_value(f, u: float, dt: float):
    """The value a point at ``u`` ran with (latencies in whole steps of ``dt``)."""
    from .spec import _snap

    v = f.value(u)
    return v if isinstance(v, str) or f.relative else _snap(f.base_key, v, dt)


def _value_text(f, u: float, dt: float = 1e-3) -> str:
    v = _run_value(f, u, dt)
    return str(v) if isinstance(v, str) else f"{_fmt(v)}{' ' + f.units if f.units else ''}"


def _text(f, v) -> str:
    return str(v) if isinstance(v, str) else f"{_fmt(v)}{' ' + f.units if f.units else ''}"


def deciding(cid: str, c: dict, factors, U_m, sobol_factors, U_s,
             dt: float = 1e-3) -> dict[str, Any]:
    """The claim's deciding factor, its verdict region and the one-line statement (the
    threshold on the values the points ran with: ``dt`` the scenarios' step)."""
    by_key = {f.key: f for f in factors}
    top = c["ranking"][0]
    f = by_key[top]
    col = [g.key for g in factors].index(top)
    u = list(U_m[:, col])
    ok = list(c["held_morris"])
    if U_s is not None and top in [g.key for g in sobol_factors]:
        u += list(U_s[:, [g.key for g in sobol_factors].index(top)])
        ok += list(c["held_sobol"])
    ok = np.asarray(ok, bool)
    ran = [_run_value(f, x, dt) for x in u]
    levels = list(f.levels)
    u = np.asarray([levels.index(v) for v in ran] if f.discrete else ran, float)
    n, k = ok.size, int(ok.sum())
    mor = c["morris"][top]
    influence = f"μ* {_fmt(mor['mu_star'])} ± {_fmt(mor['mu_star_conf'])}"
    if "sobol" in c and top in c["sobol"]:
        s = c["sobol"][top]
        influence += f", S_T {_fmt(s['ST'])} ± {_fmt(s['ST_conf'])}"
    region: dict[str, Any] = {}
    for g in [by_key[key] for key in c["ranking"][:3]]:
        j = [h.key for h in factors].index(g.key)
        x = U_m[:, j]
        bins = np.minimum((x * BINS).astype(int), BINS - 1)
        region[g.key] = [
            dict(lo=_value_text(g, i / BINS), hi=_value_text(g, (i + 1) / BINS),
                 held=float(np.mean(np.asarray(c["held_morris"])[bins == i]))
                 if np.any(bins == i) else None) for i in range(BINS)]
    split = analysis.threshold_split(u, ok)
    if k == n:
        text = (f"{cid} holds over the whole studied region ({n} points); most influential "
                f"{top} ({influence})")
    elif k == 0:
        text = (f"{cid} fails over the whole studied region ({n} points); most influential "
                f"{top} ({influence})")
    elif split["agree"] >= AGREE:
        at = split["last_held"]
        if f.discrete:
            held_levels = sorted({levels[int(x)] for x in u[ok]}, key=str)
            text = (f"{cid} holds for {top} = {', '.join(map(str, held_levels))} "
                    f"({split['agree']:.0%} of {n} points agree)")
        else:
            below = split["holds"] == "below"
            rel, other = ("≤", "above") if below else ("≥", "below")
            fails = u[~ok]
            fails = fails[fails > split["at"]] if below else fails[fails < split["at"]]
            first = (f" (from {_text(f, fails.min() if below else fails.max())})"
                     if fails.size else "")
            text = (f"{cid} holds for {top} {rel} {_text(f, at)} and fails {other}{first} "
                    f"({split['agree']:.0%} of {n} points agree; {influence})")
        text += f"; {f.paper}"
    else:
        text = (f"{cid}: no single factor decides it — holds at {k} of {n} points; most "
                f"influential {top} ({influence}), then "
                f"{', '.join(c['ranking'][1:3])}")
    return dict(deciding_factor=top, statement=text, split=split, held_fraction=k / n,
                points=n, region=region)


def dumps(obj) -> str:
    return json.dumps(obj, indent=1, default=_default) + "\n"


def _default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, tuple):
        return list(x)
    raise TypeError(f"not JSON: {type(x)}")


def write(out: pathlib.Path, meta, claims, factors, U_m, sobol_factors, U_s) -> None:
    (out / "sensitivity.json").write_text(dumps({"meta": meta, "claims": claims}))
    np.savez_compressed(
        out / "samples.npz", morris_u=U_m,
        **({"sobol_u": U_s} if U_s is not None else {}),
        **{f"{cid}/Y_morris": np.asarray(c["Y_morris"]) for cid, c in claims.items()},
        **{f"{cid}/held_morris": np.asarray(c["held_morris"]) for cid, c in claims.items()})
    _markdown(out, meta, claims, factors)
    _bars(out / "indices.png", claims, factors)
    _maps(out / "verdict_maps.png", claims, factors, U_m, sobol_factors, U_s)


def _markdown(out, meta, claims, factors) -> None:
    tp = meta["throughput"]
    lines = [
        "# Which assumptions decide the paper's claims", "",
        f"Generated by `vacjax sensitivity {meta['spec_path']}`"
        f"{' --quick (a smoke run: few instances, short horizons; rankings rough)' if meta['quick'] else ''}"
        f": {meta['spec']['instances']} randomised instances per scenario and point, seed "
        f"{meta['seed']}, {meta['wall_s']:.0f} s on {meta['provenance']['device']}; "
        f"{tp['instance_steps'] / 1e6:.1f} M instance-steps at "
        f"{tp['instance_steps_per_s'] / 1e3:.0f} k/s (compiling {tp['compile_s']:.0f} s). "
        f"Commit {meta['commit'] or '?'}, sources {meta['source_digest']}, spec sha256 "
        f"{meta['spec_sha256'][:16]}."
        + (f" Held as shipped in this quick run (static: a program per level): "
           f"{', '.join(meta['spec']['held'])}." if meta['spec']['held'] else ""), "",
        "Statistic of a claim: its normalised margin (the test nearest to failing; "
        "`vacjax/studies/sensitivity/analysis.py`). Morris μ* is per unit of a factor's range; "
        "Sobol' indices over the factors listed, the others as shipped. 95 % CIs (SALib's "
        "bootstrap).", "",
        "## Deciding factors", ""]
    for cid, c in claims.items():
        lines.append(f"* {c['statement']}")
    lines += ["", "## Factors", "", "| factor | range | source | the paper |", "|---|---|---|---|"]
    for f in factors:
        span = (", ".join(map(str, f.levels)) if f.discrete
                else f"{_fmt(f.lo)} – {_fmt(f.hi)}{' (log)' if f.scale == 'log' else ''}")
        lines.append(f"| `{f.key}` | {span} {f.units} | {f.source} | {f.paper} |")
    for cid, c in claims.items():
        lines += ["", f"## {cid}", "", f"Tests: {'; '.join(c['labels'])}. Verdict holds at "
                  f"{c['held_fraction']:.0%} of {c['points']} points.", "",
                  "| factor | μ* [95 % CI] | μ | σ | S1 [CI] | ST [CI] |", "|---|---|---|---|---|---|"]
        for key in c["ranking"]:
            m = c["morris"][key]
            s = c.get("sobol", {}).get(key)
            sob = (f"{_fmt(s['S1'])} ± {_fmt(s['S1_conf'])} | {_fmt(s['ST'])} ± "
                   f"{_fmt(s['ST_conf'])}" if s else " | ")
            lines.append(f"| `{key}` | {_fmt(m['mu_star'])} ± {_fmt(m['mu_star_conf'])} | "
                         f"{_fmt(m['mu'])} | {_fmt(m['sigma'])} | {sob} |")
        for key, bins in c["region"].items():
            cells = ", ".join(f"{b['lo']}–{b['hi']}: "
                              f"{'–' if b['held'] is None else format(b['held'], '.0%')}"
                              for b in bins)
            lines.append(f"\nHeld by `{key}` (Morris points): {cells}")
    lines += ["", "![indices](indices.png)", "", "![verdict maps](verdict_maps.png)", ""]
    (out / "SENSITIVITY.md").write_text("\n".join(lines))


def _grid(n: int):
    cols = min(4, n)
    return cols, math.ceil(n / cols)


def _bars(path, claims, factors) -> None:
    from vacjax.studies import figures

    plt = figures.pyplot()
    cols, rows = _grid(len(claims))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), squeeze=False,
                             layout="constrained")
    keys = [f.key for f in factors]
    for ax, (cid, c) in zip(axes.flat, claims.items()):
        mu = np.array([c["morris"][k]["mu_star"] for k in keys])
        ci = np.array([c["morris"][k]["mu_star_conf"] for k in keys])
        top = max(float(mu.max()), 1e-12)
        y = np.arange(len(keys))
        ax.barh(y, mu / top, xerr=ci / top, color="0.6", label="Morris μ* (scaled)")
        if "sobol" in c:
            st = np.array([c["sobol"].get(k, {}).get("ST", np.nan) for k in keys])
            s1 = np.array([c["sobol"].get(k, {}).get("S1", np.nan) for k in keys])
            ax.plot(st, y, "o", color="C3", ms=4, label="Sobol' S_T")
            ax.plot(s1, y, "x", color="C0", ms=4, label="Sobol' S1")
        ax.set_yticks(y, labels=[k.replace("controller.", "").replace("sensor.", "")
                                 .replace("actuator.", "act.") for k in keys], fontsize=6)
        ax.invert_yaxis()
        ax.set_xlim(-0.05, 1.25)
        ax.set_title(cid, fontsize=9)
        ax.tick_params(axis="x", labelsize=6)
    for ax in list(axes.flat)[len(claims):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=5, loc="lower right")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _maps(path, claims, factors, U_m, sobol_factors, U_s) -> None:
    from vacjax.studies import figures

    plt = figures.pyplot()
    cols, rows = _grid(len(claims))
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 2.8 * rows), squeeze=False,
                             layout="constrained")
    keys = [f.key for f in factors]
    skeys = [f.key for f in sobol_factors]
    by_key = {f.key: f for f in factors}
    for ax, (cid, c) in zip(axes.flat, claims.items()):
        a, b = c["ranking"][:2]
        x, y = U_m[:, keys.index(a)], U_m[:, keys.index(b)]
        ok = np.asarray(c["held_morris"], bool)
        if U_s is not None and a in skeys and b in skeys:  # the Sobol' points vary both too
            x = np.concatenate([x, U_s[:, skeys.index(a)]])
            y = np.concatenate([y, U_s[:, skeys.index(b)]])
            ok = np.concatenate([ok, np.asarray(c["held_sobol"], bool)])
        frac = analysis.binned(x, y, ok, BINS)
        im = ax.imshow(frac, origin="lower", extent=(0, 1, 0, 1), vmin=0, vmax=1,
                       cmap="RdYlGn", aspect="auto")
        ticks = [0, 0.5, 1]
        ax.set_xticks(ticks, labels=[_value_text(by_key[a], t) for t in ticks], fontsize=6)
        ax.set_yticks(ticks, labels=[_value_text(by_key[b], t) for t in ticks], fontsize=6)
        ax.set_xlabel(a, fontsize=7)
        ax.set_ylabel(b, fontsize=7)
        ax.set_title(f"{cid}: fraction of points held", fontsize=7)
    for ax in list(axes.flat)[len(claims):]:
        ax.axis("off")
    fig.colorbar(im, ax=list(axes.flat)[:len(claims)], shrink=0.6,
                 label="fraction of sample points where the claim holds (white: none)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
