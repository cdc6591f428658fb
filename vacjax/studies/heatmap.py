"""``vacjax heatmap`` and ``vacjax report``: read a sweep store (plain ``xarray.open_zarr``).

A heatmap shows one statistic of one metric over two grid axes (``--x``, ``--y``), optionally as
small multiples over a third (``--facet``). Every other grid axis must be fixed with
``--sel AXIS=VALUE`` (axes of length 1 are fixed implicitly), or pooled into the per-cell sample
with ``--pool`` (then a cell's statistic is over instances × the pooled axes' values). Cells in
which any instance diverged are hatched; cells with no finished instance are grey.

Statistics over a cell's sample: ``mean``, ``median``, ``p95``, ``max``, ``min``, and
``frac_gt:T`` / ``frac_lt:T`` — the fraction of finished instances whose value exceeds / falls
below T. A diverged instance has NaN metrics (:mod:`vacjax.sim.metrics`); every statistic counts
a non-finite value (a diverged instance, a ``reach_time`` that never came) as the worst value of
its metric (+inf; −inf where higher is better), so a failure can only make a cell look worse:
``frac_gt``/``frac_lt`` compare that worst value with T (a diverged instance exceeds T on an
error metric and falls short of it on a higher-is-better one), and ``min``/``max`` of a cell
with a failure are the failure value (an extreme that picks the one best instance would hide
it). The heatmap colours an infinite statistic with the worst end of the colour scale,
hatched; ``report`` writes it as ``inf`` and gives each cell's diverged fraction.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import sys
from typing import Sequence

import numpy as np

from vacjax.setup import config as config_lib
from vacjax.setup.config import ConfigError
from vacjax.studies import labels

STATS = ("mean", "median", "p95", "max", "min", "frac_gt:T", "frac_lt:T")
FRACTIONS = ("frac_gt", "frac_lt")
REPORT_METRICS = ("vel_rmse", "chatter_tv", "chatter_hf", "in_layer_frac",
                  "reachability_violation_frac", "gain_conservatism")


class HeatmapError(ConfigError):
    """Bad heatmap/report arguments (printed cleanly by the CLI)."""


def _open(store: str, verify: bool = True):
    """The store as a Dataset, after checking it is a complete vacjax sweep store and (unless
    ``verify`` is False) that every finished chunk matches its checksum."""
    import xarray as xr

    from vacjax.studies import sweep

    path = pathlib.Path(store)
    why = sweep.describe_husk(path)
    if why is not None:
        raise HeatmapError(f"STORE {store!r}: {why}")
    if verify:
        ver = sweep.verify_store(path)
        if not ver.ok:
            raise HeatmapError(
                f"STORE {store!r} fails verification ({ver.summary()}); recompute with "
                f"`vacjax verify {store} --repair`, or pass --no-verify to read it as it is")
        finished = ver.good
    else:
        finished = sweep.done_chunks(path)
    try:
        layout = sweep.Layout.from_attrs(sweep._open_attrs(path))
    except (KeyError, ValueError, TypeError) as e:
        raise HeatmapError(f"STORE {store!r}: its attributes are damaged ({type(e).__name__}: "
                           f"{e}); `vacjax verify {store} --repair` restores them") from None
    try:
        ds = xr.open_zarr(str(path))
    except Exception as e:  # noqa: BLE001 — report what zarr said
        raise HeatmapError(f"STORE {store!r}: not a readable Zarr store ({e})") from None
    # The completion markers, not the values, say which instances finished: a chunk written
    # but never marked (a kill between the two) is not a result.
    mask = np.zeros(layout.grid + (layout.instances,), bool)
    for j in finished:
        if j[0] < layout.n_cells and j[1] < layout.chunks_per_cell:
            mask[layout.region(*j)] = True
    ds[FINISHED] = (ds["diverged"].dims, mask)
    return ds


FINISHED = "_finished"


def metric_names(ds) -> list[str]:
    """The metrics of a store (its data variables, less the completion mask :func:`_open`
    adds)."""
    return sorted(str(v) for v in ds.data_vars if v != FINISHED)


def _grid_dims(ds) -> list[str]:
    return [d for d in ds["diverged"].dims if d != "instance"]


def _match(ds, dim: str, text: str):
    """The coordinate value of ``dim`` written as ``text`` (string or number)."""
    values = ds[dim].values
    for v in values:
        if str(v) == text:
            return v
        try:
            if math.isclose(float(v), float(text), rel_tol=1e-9, abs_tol=1e-12):
                return v
        except (TypeError, ValueError):
            pass
    raise HeatmapError(f"--sel {dim}={text}: not a value of {dim}; expected one of "
                       f"{[str(v) for v in values]}")


def parse_stat(stat: str):
    """``(name, threshold)``; raises on an unknown statistic or a threshold that is not a
    finite number."""
    name, sep, rest = stat.partition(":")
    if name in FRACTIONS:
        try:
            thr = float(rest) if sep else math.nan
        except ValueError:
            thr = math.nan
        if not math.isfinite(thr):
            raise HeatmapError(f"--stat {stat!r}: expected {name}:NUMBER with a finite number "
                               f"(e.g. {name}:0.05)")
        return name, thr
    if stat not in ("mean", "median", "p95", "max", "min"):
        raise HeatmapError(f"--stat {stat!r}: expected one of {list(STATS)}")
    return stat, None


def is_fraction(stat: str) -> bool:
    """Whether ``stat`` is a fraction of instances (``frac_gt:T``, ``frac_lt:T``): a number in
    [0, 1] that is printed as it is, not in the metric's reading unit."""
    return stat.partition(":")[0] in FRACTIONS


def quantile(v: np.ndarray, q: float) -> np.ndarray:
    """``np.nanpercentile(v, 100 q, axis=-1)`` (linear method, the same arithmetic) that also
    takes ±inf samples: interpolating towards an infinite neighbour gives that infinity, where
    NumPy gives NaN (inf − inf). NaN marks a missing sample."""
    n = np.sum(~np.isnan(v), axis=-1)
    s = np.sort(v, axis=-1)  # NaN last, -inf first, +inf just before NaN
    h = np.maximum(n - 1, 0) * q
    lo = np.floor(h).astype(int)
    hi = np.minimum(lo + 1, np.maximum(n - 1, 0))
    a = np.take_along_axis(s, lo[..., None], -1)[..., 0]
    b = np.take_along_axis(s, hi[..., None], -1)[..., 0]
    t = h - lo
    with np.errstate(invalid="ignore"):
        d = b - a
        lerp = np.where(t >= 0.5, b - d * (1 - t), a + d * t)  # numpy's _lerp
    out = np.where(t == 0, a, np.where(np.isinf(a), a, np.where(np.isinf(b), b, lerp)))
    return np.where(n > 0, out, np.nan)


def reduce_stat(values: np.ndarray, done: np.ndarray, stat: str,
                metric: str | None = None) -> np.ndarray:
    """Statistic over the last axis. ``done``: which samples were computed (False: missing).

    A computed sample that is not finite — every metric of a diverged instance, a reach_time
    that never came — counts as the metric's worst value (``metrics.failure_value``: +inf, or
    −inf where higher is better), so a failure can only make a statistic worse: a mean over a
    cell with a diverged instance is ±inf, a median once half diverged, ``min`` and ``max`` as
    soon as one did. ``frac_gt:T``/``frac_lt:T`` compare the worst value with T: a diverged
    instance exceeds any T on an error metric and falls below it on a higher-is-better one.
    ``diverge_time`` (NaN: did not diverge) and the optional metrics are taken over their
    finite samples only."""
    from vacjax.sim import metrics as met

    name, thr = parse_stat(stat)
    v = np.where(done, values, np.nan).astype(float)
    n_done = done.sum(-1)
    finite = np.isfinite(v)
    optional = metric in met.FAILURE_FIELDS or metric in met.OPTIONAL_FIELDS
    if optional:
        v = np.where(finite, v, np.nan)
    else:
        v = np.where(done & ~finite, met.failure_value(metric or ""), v)
    if name in FRACTIONS:
        counted = done & ~np.isnan(v)
        with np.errstate(invalid="ignore"):
            hit = (v > thr if name == "frac_gt" else v < thr) & counted
        n = counted.sum(-1)
        return np.where(n > 0, hit.sum(-1) / np.maximum(n, 1), np.nan)
    import warnings

    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        if name == "median":
            out = quantile(v, 0.5)
        elif name == "p95":
            out = quantile(v, 0.95)
        else:
            out = {"mean": np.nanmean, "max": np.nanmax, "min": np.nanmin}[name](v, axis=-1)
            if not optional:  # an extreme of a sample holding a failure is that failure
                failed = np.any(done & ~finite, axis=-1)
                out = np.where(failed, met.failure_value(metric or ""), out)
    return np.where(n_done > 0, out, np.nan)


def cell_table(ds, metric: str, dims: Sequence[str], sel: Sequence[str] = (), pool: bool = False):
    """(stat-ready values of shape (*dims, S), done mask, diverged counts (*dims), coords)."""
    if metric not in metric_names(ds):
        raise HeatmapError(f"--metric {metric!r}: not a metric of the store; expected one of "
                           f"{metric_names(ds)}")
    grid = _grid_dims(ds)
    for d in dims:
        if d not in grid:
            raise HeatmapError(f"axis {d!r}: not a grid axis of the store; expected one of {grid}")
    if len(set(dims)) != len(dims):
        raise HeatmapError(f"axes {list(dims)}: --x, --y and --facet must differ")
    chosen = {}
    for s in sel:
        if "=" not in s:
            raise HeatmapError(f"--sel {s!r}: expected AXIS=VALUE")
        k, v = (t.strip() for t in s.split("=", 1))
        if k not in grid:
            raise HeatmapError(f"--sel {s!r}: {k!r} is not a grid axis; expected one of {grid}")
        if k in dims:
            raise HeatmapError(f"--sel {s!r}: {k!r} is plotted; select only the other axes")
        chosen[k] = _match(ds, k, v)
    rest = [d for d in grid if d not in dims and d not in chosen]
    free = [d for d in rest if ds.sizes[d] > 1]
    if free and not pool:
        desc = "; ".join(f"{d} = {[str(v) for v in ds[d].values]}" for d in free)
        raise HeatmapError(
            f"grid axes {free} are neither plotted nor selected ({desc}): fix them with "
            f"--sel AXIS=VALUE, or pool them into each cell's sample with --pool"
        )
    sub = ds[[metric, "diverged"]].sel(chosen) if chosen else ds[[metric, "diverged"]]
    sample = [d for d in sub[metric].dims if d not in dims]
    da = sub[metric].transpose(*dims, *sample).values
    dv = sub["diverged"].transpose(*dims, *sample).values
    if FINISHED in ds:
        fin = (ds[FINISHED].sel(chosen) if chosen else ds[FINISHED]).transpose(*dims, *sample).values
    else:  # a Dataset opened without the markers: every written value counts
        fin = np.ones(dv.shape, bool)
    shape = da.shape[: len(dims)] + (-1,)
    da, dv, fin = da.reshape(shape), dv.reshape(shape), fin.reshape(shape)
    done = np.isfinite(dv) & fin
    n_div = np.where(done, dv > 0, False).sum(-1)
    return da, done, n_div, chosen


def _axis_label(ds, dim: str) -> "labels.Label":
    """The label of a grid axis: its config key's (``long_name`` holds the key), or the
    variant axis's name."""
    key = ds[dim].attrs.get("long_name", dim)
    lab = labels.config_key(key if key in config_lib.SCHEMA else None, fallback=dim)
    if ds[dim].dtype.kind in "US":  # categorical: no units
        return labels.Label(lab.text)
    return lab


def _label(ds, dim: str) -> str:
    return _axis_label(ds, dim).axis


def _ticks(ds, dim: str) -> list[str]:
    """Tick texts of a grid axis in its reading unit (``0.03 m/s`` → ``30``)."""
    values = ds[dim].values
    if values.dtype.kind in "US":
        return [str(v) for v in values]
    lab = _axis_label(ds, dim)
    return [lab.tick(float(v)) for v in values]


def colour_norm(finite: np.ndarray, scale: str = "auto"):
    """Colour normalisation of the finite cell values. ``log`` only where the data span at
    least a decade (below that a log bar shows ticks like "8.8×10¹" and no more contrast);
    ``auto`` takes log from two decades up."""
    from matplotlib.colors import LogNorm, Normalize

    pos = finite[finite > 0]
    span = pos.max() / pos.min() if pos.size and pos.size == finite.size else 0.0
    if (scale == "log" and span >= 10.0) or (scale == "auto" and span >= 100.0):
        return LogNorm(vmin=pos.min(), vmax=pos.max())
    lo, hi = (finite.min(), finite.max()) if finite.size else (0.0, 1.0)
    return Normalize(vmin=lo, vmax=hi if hi > lo else lo + 1e-12)


def _fmt(v: float) -> str:
    if np.isinf(v):
        return "inf" if v > 0 else "-inf"
    return labels.fmt(v)


FIGURE_SUFFIXES = (".png", ".pdf", ".svg")


def drawn_values(z: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """The values a heatmap colours: ±inf (failures dominate the cell; +inf only for metrics
    where lower is better, −inf where higher is) at that end of the colour scale, which is the
    worst one; NaN (nothing finished) stays NaN and is drawn grey."""
    return np.where(np.isposinf(z), vmax, np.where(np.isneginf(z), vmin, z))


def check_cmap(cmap: str) -> None:
    import matplotlib

    if cmap not in matplotlib.colormaps:
        import difflib

        close = difflib.get_close_matches(cmap, list(matplotlib.colormaps), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise HeatmapError(f"--cmap {cmap!r}: not a matplotlib colour map{hint}")


PAGE_WIDTH = 7.2  # in: a two-column page


def heatmap(store: str, x: str, y: str, metric: str, out: str, stat: str = "mean",
            facet: str | None = None, sel: Sequence[str] = (), pool: bool = False,
            annotate: bool = False, log: bool = False, title: str | None = None,
            cmap: str = "viridis", scale: str | None = None,
            fmt: str | None = None, verify: bool = True) -> pathlib.Path:
    """Write a heatmap of ``stat(metric)`` over (x, y) [× facet], values and ticks in reading
    units (mm/s …). ``scale``: ``auto`` | ``linear`` | ``log`` (``log=True`` means ``log``;
    either falls back to linear when the data span less than a decade). ``out`` ends in .png
    (300 dpi), .pdf or .svg; ``fmt``, if given, must agree with it. A cell whose statistic is
    infinite (its failures dominate: see :func:`reduce_stat`) takes the worst end of the
    colour scale and is hatched. Returns the written path."""
    from vacjax import outputs
    from vacjax.studies import figures

    out_path = outputs.check_file(out, FIGURE_SUFFIXES)
    if fmt is not None and out_path.suffix.lower() != f".{fmt}":
        raise HeatmapError(f"--format {fmt!r}: --out {str(out)!r} ends in {out_path.suffix!r}; "
                           f"expected a file name ending in .{fmt}")
    check_cmap(cmap)
    plt = figures.pyplot()
    scale = scale or ("log" if log else "auto")
    if scale not in ("auto", "linear", "log"):
        raise HeatmapError(f"--scale {scale!r}: expected one of ['auto', 'linear', 'log']")
    parse_stat(stat)
    ds = _open(store, verify=verify)
    dims = ([facet] if facet else []) + [y, x]
    values, done, n_div, chosen = cell_table(ds, metric, dims, sel, pool)
    zlab = labels.statistic(stat, metric)
    z = reduce_stat(values, done, stat, metric) * zlab.scale  # (F?, Y, X), reading units
    n_done = done.sum(-1)
    if not facet:
        z, n_div, n_done = z[None], n_div[None], n_done[None]
    n_f = z.shape[0]
    finite = z[np.isfinite(z)]
    norm = colour_norm(finite, scale)
    ny, nx = z.shape[1], z.shape[2]
    # facets wrap into rows so that every cell keeps room for its annotation at print size
    two_lines = annotate and np.any(n_div > 0)  # "value / k/n div" needs a wider cell
    cell_w = 0.75 if two_lines else 0.3  # in
    if annotate:  # and wider still where a value's text is longer than that
        widest = max(figures.text_width(_cell_text(z[idx], n_div[idx], n_done[idx]),
                                        figures.MIN_FONT) for idx in np.ndindex(z.shape))
        cell_w = max(cell_w, widest + CELL_PAD)
    w = 0.6 + cell_w * nx
    ncols = max(1, min(n_f, int((PAGE_WIDTH - 1.0) // w)))
    nrows = math.ceil(n_f / ncols)
    cell_h = 0.42 if two_lines else 0.35
    with figures.style():
        fig, axes = plt.subplots(nrows, ncols, squeeze=False, constrained_layout=True,
                                 figsize=(min(w * ncols + 1.2, PAGE_WIDTH),
                                          nrows * (0.9 + cell_h * ny) + 1.3))
        for ax in axes.flat[n_f:]:
            ax.set_visible(False)
        cells = _Cells(z, n_div, n_done)
        im = _draw_panels(fig, axes, ds, x, y, facet, cells, norm, cmap, annotate, cell_w)
        _finish(fig, axes, im, ds, cells, zlab, chosen, pool, title, store)
        return figures.save(fig, out_path)


CELL_PAD = 0.12  # in: white space between a cell's annotation and the next cell's


@dataclasses.dataclass(frozen=True)
class _Cells:
    """A heatmap's cells, (facet, y, x): the statistic in reading units (±inf: failures
    dominate), diverged and finished instances."""
    z: np.ndarray
    n_div: np.ndarray
    n_done: np.ndarray

    def failed(self, f: int, j: int, i: int) -> bool:
        """Hatched: an instance diverged, or failures dominate the statistic."""
        return bool(self.n_div[f, j, i] > 0 or np.isinf(self.z[f, j, i]))

    def any_failed(self) -> bool:
        return bool(np.any(self.n_div > 0) or np.any(np.isinf(self.z)))


def _cell_text(v: float, n_div: int, n_done: int) -> str:
    """A cell's annotation: its value and, where instances diverged, how many of how many."""
    txt = _fmt(v)
    if n_div > 0:
        txt += f"\n{n_div}/{n_done} div"
    return txt


def _draw_panels(fig, axes, ds, x: str, y: str, facet: str | None, cells: _Cells, norm,
                 cmap: str, annotate: bool, cell_w: float):
    """One panel per facet: the cells coloured, hatched where an instance diverged or failures
    dominate, annotated if asked. Returns the last image (for the colour bar)."""
    from matplotlib.patches import Rectangle

    from vacjax.studies import figures

    z, n_div, n_done = cells.z, cells.n_div, cells.n_done
    n_f, ny, nx = z.shape
    cm = figures.pyplot().get_cmap(cmap).with_extremes(bad="0.85")
    im = None
    ncols = axes.shape[1]
    xticks = _ticks(ds, x)
    # slanted where there are many columns or a label is wider than its column
    slant = nx > 4 or max(figures.text_width(str(t), figures.MIN_FONT) for t in xticks) > cell_w
    for f in range(n_f):
        ax = axes.flat[f]
        data = np.ma.masked_invalid(drawn_values(z[f], norm.vmin, norm.vmax))
        im = ax.imshow(data, origin="lower", aspect="auto", cmap=cm, norm=norm,
                       interpolation="nearest")
        ax.set_xticks(range(nx), xticks, rotation=30 if slant else 0)
        ax.set_yticks(range(ny), _ticks(ds, y))
        ax.set_xlabel(_label(ds, x))
        if f % ncols == 0:
            ax.set_ylabel(_label(ds, y))
        if facet:
            flab = _axis_label(ds, facet)
            fval = _ticks(ds, facet)[f]
            unit = flab.shown_units if flab.shown_units not in ("", "1") else ""
            ax.set_title(figures.wrap(f"{flab.text} = {fval} {unit}".strip(),
                                      fig.get_figwidth() / ncols, 9), fontsize=9)
        for j in range(ny):
            for i in range(nx):
                if cells.failed(f, j, i):
                    ax.add_patch(Rectangle((i - 0.5, j - 0.5), 1, 1, fill=False, hatch="////",
                                           edgecolor="red", lw=1.2))
                if annotate:
                    txt = _cell_text(z[f, j, i], n_div[f, j, i], n_done[f, j, i])
                    val = z[f, j, i]
                    dark = np.isfinite(val) and norm(val) < 0.5
                    ax.text(i, j, txt, ha="center", va="center", fontsize=figures.MIN_FONT,
                            color="white" if dark else "black")
    return im


def _finish(fig, axes, im, ds, cells: _Cells, zlab, chosen: dict, pool: bool,
            title: str | None, store: str) -> None:
    """Colour bar, the hatching's legend where any cell is hatched, and the title with the
    samples per cell and the fixed axes."""
    from matplotlib.patches import Patch

    from vacjax.studies import figures

    cb = fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.9)
    cb.set_label(figures.wrap(zlab.axis, 2.5, figures.MIN_FONT))
    if cells.any_failed():
        fig.legend(handles=[Patch(fill=False, hatch="////", edgecolor="red",
                                  label="≥ 1 instance diverged (±inf: failures dominate, "
                                        "drawn as the worst value)")],
                   loc="outside lower left", frameon=False)  # below the axes, no overlap
    fixed = ", ".join(f"{_axis_label(ds, k).text} = {v}" for k, v in chosen.items())
    n_per = int(np.max(cells.n_done)) if cells.n_done.size else 0
    sub = f"{n_per} samples/cell" + (f"; {fixed}" if fixed else "") + ("; pooled" if pool else "")
    figures.suptitle(fig, title or f"{ds.attrs.get('title', store)}: {zlab.text}\n{sub}",
                     fontsize=9)


def _fmt_scaled(lab, v: float) -> str:
    """``v`` in the label's reading units; ±inf (failures dominate) spelled out."""
    if np.isinf(v):
        return "inf" if v > 0 else "-inf"
    return lab.format(v)


REPORT_WIDTH = 120  # characters: a table wider than this is split into column blocks


def report(store: str, metrics: Sequence[str] | None = None, stat: str = "mean",
           file=None, width: int = REPORT_WIDTH, verify: bool = True) -> None:
    """Print one row per grid cell: its axis values, finished/total instances, diverged count,
    and ``stat`` / p95 of each metric in reading units (mm/s …; ``inf``: failures dominate,
    see :func:`reduce_stat`). Tables wider than ``width`` characters are split into blocks of
    metric columns, each repeating the cell columns."""
    file = sys.stdout if file is None else file
    parse_stat(stat)
    ds = _open(store, verify=verify)
    grid = _grid_dims(ds)
    names = list(metrics) if metrics else [m for m in REPORT_METRICS if m in ds.data_vars]
    for m in names:
        if m not in metric_names(ds):
            raise HeatmapError(f"--metrics {m!r}: not a metric of the store; expected some of "
                               f"{metric_names(ds)}")
    n_inst = ds.sizes["instance"]
    print(f"{ds.attrs.get('title', store)}  (spec {ds.attrs.get('spec_hash', '?')}, "
          f"seed {ds.attrs.get('seed', '?')}, device {ds.attrs.get('device', '?')})", file=file)
    tables = {m: cell_table(ds, m, grid)[:2] for m in names}
    _, done, n_div, _ = cell_table(ds, "diverged", grid)
    cells = list(np.ndindex(*[ds.sizes[d] for d in grid]))
    # cell columns: header = the axis's name (two lines: label, unit), values in reading units
    ticks = {d: _ticks(ds, d) for d in grid}
    left_heads = []
    for d in grid:
        lab = _axis_label(ds, d)
        unit = lab.shown_units if lab.shown_units not in ("", "1") else ""
        left_heads.append((d, f"[{unit}]" if unit else ""))
    left_heads += [("done", ""), ("div", "")]
    left_rows = [[ticks[d][i] for d, i in zip(grid, idx)]
                 + [f"{int(done[idx].sum())}/{n_inst}",
                    f"{int(n_div[idx])}/{int(done[idx].sum())}" if done[idx].sum() else "-"]
                 for idx in cells]
    cols = []  # (two header lines, values)
    for m in names:
        lab = labels.metric(m)
        v, dn = tables[m]
        vals = []
        frac = is_fraction(stat)
        for idx in cells:
            a = reduce_stat(v[idx][None], dn[idx][None], stat, m)[0]
            b = reduce_stat(v[idx][None], dn[idx][None], "p95", m)[0]
            # a fraction of instances is a plain number in [0, 1], not in the metric's unit
            vals.append(f"{labels.fmt(a) if frac else _fmt_scaled(lab, a)} / "
                        f"{_fmt_scaled(lab, b)}")
        unit = lab.shown_units if lab.shown_units not in ("", "1") else "1"
        cols.append(((lab.short or m, f"{stat}/p95 [{'1/' if frac else ''}{unit}]"), vals))

    def widths(heads, rows):
        return [max(len(h[0]), len(h[1]), *(len(r[k]) for r in rows)) for k, h in
                enumerate(heads)]

    lw = widths(left_heads, left_rows)
    blocks, current, used = [], [], sum(lw) + 2 * len(lw)
    for c in cols:
        cw = max(len(c[0][0]), len(c[0][1]), *(len(x) for x in c[1])) + 2
        if current and used + cw > width:
            blocks.append(current)
            current, used = [], sum(lw) + 2 * len(lw)
        current.append(c)
        used += cw
    blocks.append(current)
    for b, block in enumerate(blocks):
        heads = left_heads + [h for h, _ in block]
        rows = [left_rows[r] + [vals[r] for _, vals in block] for r in range(len(cells))]
        w = widths(heads, rows)
        if b:
            print("", file=file)
        for line in (0, 1):
            print("  ".join(h[line].ljust(x) for h, x in zip(heads, w)).rstrip(), file=file)
        print("  ".join("-" * x for x in w), file=file)
        for r in rows:
            print("  ".join(c.ljust(x) for c, x in zip(r, w)).rstrip(), file=file)
    total = int(done.sum())
    print(f"{total}/{done.size} instances finished, {int(n_div.sum())} diverged", file=file)


def register(sub) -> None:
    p = sub.add_parser("heatmap", help="heatmap of a sweep metric over two grid axes → PNG")
    p.add_argument("store", help="sweep Zarr store")
    p.add_argument("--x", required=True, help="grid axis on the horizontal")
    p.add_argument("--y", required=True, help="grid axis on the vertical")
    p.add_argument("--metric", required=True, help="metric name (vacjax.sim.metrics.METRIC_NAMES)")
    p.add_argument("--stat", default="mean",
                   help="mean | median | p95 | max | min | frac_gt:T | frac_lt:T")
    p.add_argument("--facet", default=None, help="grid axis drawn as small multiples")
    p.add_argument("--sel", action="append", default=[], metavar="AXIS=VALUE",
                   help="fix another grid axis at one value (repeatable)")
    p.add_argument("--pool", action="store_true",
                   help="pool unplotted, unselected axes into each cell's sample")
    p.add_argument("--annotate", action="store_true", help="write each cell's value")
    p.add_argument("--log", action="store_true",
                   help="logarithmic colour scale (same as --scale log)")
    p.add_argument("--scale", choices=("auto", "linear", "log"), default=None,
                   help="colour scale; auto: log when the data span two decades or more, log "
                        "and auto fall back to linear below a decade (default: auto)")
    p.add_argument("--title", default=None)
    p.add_argument("--cmap", default="viridis", help="matplotlib colour map")
    p.add_argument("--no-verify", action="store_true",
                   help="read the store without checking its chunks against their checksums")
    p.add_argument("--out", required=True, help="output figure (.png, .pdf or .svg)")
    p.add_argument("--format", choices=("png", "pdf", "svg"), default=None,
                   help="figure format: PNG at 300 dpi or vector PDF/SVG (must agree with the "
                        "suffix of --out)")
    p.set_defaults(func=main_heatmap)

    r = sub.add_parser("report", help="per-cell summary table of a sweep store")
    r.add_argument("store", help="sweep Zarr store")
    r.add_argument("--metrics", default=None, help="comma-separated metrics (default: the "
                                                    "study metrics present)")
    r.add_argument("--stat", default="mean",
                   help="mean | median | p95 | max | min | frac_gt:T | frac_lt:T")
    r.add_argument("--no-verify", action="store_true",
                   help="read the store without checking its chunks against their checksums")
    r.set_defaults(func=main_report)


def main_heatmap(args) -> int:
    path = heatmap(args.store, args.x, args.y, args.metric, args.out, stat=args.stat,
                   facet=args.facet, sel=args.sel, pool=args.pool, annotate=args.annotate,
                   log=args.log, title=args.title, cmap=args.cmap, scale=args.scale,
                   fmt=args.format, verify=not args.no_verify)
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} kB)", file=sys.stderr)
    return 0


def main_report(args) -> int:
    metrics = [m.strip() for m in args.metrics.split(",")] if args.metrics else None
    report(args.store, metrics, args.stat, verify=not args.no_verify)
    return 0
