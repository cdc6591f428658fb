"""Heatmaps and reports from a sweep store. The store is built by the sweep's own
``create_store`` and filled with known synthetic values (no simulation: nothing compiles), so
the statistics can be checked against NumPy."""

from __future__ import annotations

import pathlib
import warnings

import numpy as np
import pytest
import zarr

from vacjax.studies import heatmap as hm
from vacjax.studies import labels
from vacjax.studies import sweep

HEAD = """
[sweep]
scenario = "paper-fig7"
instances = 8
chunk = 8
[config]
sim.duration = 0.3
metrics.transient = 0.1
[axes]
"""
SPEC = HEAD + """
"plant.mass_error_scale" = [0.0, 0.5, 1.0]
"controller.bound" = ["paper", "corrected"]
layer = [
  { label = "phi=0.03", "controller.switching" = "saturation", "controller.phi" = 0.03 },
  { label = "lam=250", "controller.switching" = "variable", "controller.lam" = 250.0 },
]
"""


def _empty_store(d: pathlib.Path, text: str):
    """An empty sweep store of the spec ``text`` in ``d``: (path, plan, spec, open group)."""
    (d / "spec.toml").write_text(text)
    spec = sweep.load_spec(d / "spec.toml")
    plan = sweep.make_plan(spec)
    path = d / "store.zarr"
    sweep.create_store(path, plan)
    return path, plan, spec, zarr.open_group(str(path), mode="r+")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path, plan, spec, g = _empty_store(tmp_path_factory.mktemp("hm"), SPEC)
    rng = np.random.default_rng(0)
    shape = spec.shape + (spec.instances,)
    vel = rng.uniform(0.0, 1.0, shape).astype(np.float32)
    vel[2] += 10.0  # large model error: large error
    div = np.zeros(shape, np.float32)
    div[2, 0, 1, 3] = 1.0  # one diverged instance in one cell
    vel[1, 1, 0, :] = np.nan  # an unfinished cell
    div[1, 1, 0, :] = np.nan
    for m in spec.metrics:
        if m in sweep.FLAG_METRICS:  # int8 flags: -1 (the fill value) marks "not computed"
            g[m][...] = np.where(np.isnan(div), -1, div).astype(g[m].dtype)
        else:  # per-row metrics carry a trailing row axis: the same value on every row
            g[m][...] = np.broadcast_to(vel.reshape(vel.shape + (1,) * (g[m].ndim - vel.ndim)),
                                        g[m].shape)
    _mark_finished(path, plan, g)
    return path, vel, div


def _mark_finished(path, plan, g):
    """Completion markers with checksums, as the sweep writes them, for every chunk whose
    ``diverged`` flags are all written (the others stay "not computed")."""
    layout = plan.layout
    for cell in range(layout.n_cells):
        for block in range(layout.chunks_per_cell):
            region = layout.region(cell, block)
            if np.all(np.asarray(g["diverged"][region]) >= 0):  # -1: the fill, not written
                digests = {m: sweep.chunk_digest(g[m][region]) for m in layout.metrics}
                sweep._write_marker(path, cell, block, digests, 0, "test")


def _diverge(path, plan, cell_index, instances):
    """Make ``instances`` of one cell diverged the way finalize reports them: diverged = 1,
    a diverge_time, every other metric NaN."""
    g = zarr.open_group(str(path), mode="r+")
    for m in plan.spec.metrics:
        a = g[m][...]
        for i in instances:
            a[cell_index + (i,)] = {"diverged": 1.0, "diverge_time": 0.05,
                                    "limit_cycle": 0.0}.get(m, np.nan)
        g[m][...] = a
    _mark_finished(path, plan, g)


def _png(path: pathlib.Path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return len(data)


def test_heatmap_numeric_x_categorical_y(store, tmp_path):
    path, _, _ = store
    out = tmp_path / "num_cat.png"
    hm.heatmap(str(path), x="plant.mass_error_scale", y="controller.bound", metric="vel_rmse",
               out=str(out), sel=["layer=lam=250"], annotate=True)
    assert 1000 < _png(out) < 150_000


def test_heatmap_facet_and_threshold_stat(store, tmp_path):
    path, _, _ = store
    out = tmp_path / "facet.png"
    hm.heatmap(str(path), x="layer", y="controller.bound", metric="vel_rmse", out=str(out),
               facet="plant.mass_error_scale", stat="frac_gt:0.5", annotate=True)
    assert _png(out) < 150_000


@pytest.mark.parametrize("fmt", ["png", "svg", "pdf"])
def test_same_heatmap_same_bytes(store, tmp_path, fmt):
    """A figure drawn twice is the same file: no creation date, no random SVG ids."""
    path, _, _ = store
    outs = [tmp_path / f"{k}.{fmt}" for k in "ab"]
    for out in outs:
        hm.heatmap(str(path), x="layer", y="controller.bound", metric="vel_rmse",
                   out=str(out), facet="plant.mass_error_scale", annotate=True)
    assert outs[0].read_bytes() == outs[1].read_bytes()


def test_cell_statistics_match_numpy(store):
    path, vel, div = store
    ds = sweep.open_store(path)
    values, done, n_div, chosen = hm.cell_table(ds, "vel_rmse", ["plant.mass_error_scale",
                                                                 "controller.bound"],
                                                sel=["layer=phi=0.03"])
    assert chosen == {"layer": "phi=0.03"}
    z = hm.reduce_stat(values, done, "mean")
    with warnings.catch_warnings():  # the unfinished cell: NaN (NumPy warns of the empty mean)
        warnings.simplefilter("ignore", RuntimeWarning)
        expected = np.nanmean(vel[:, :, 0, :], axis=-1)
    np.testing.assert_allclose(z, expected, rtol=1e-6)
    p95 = hm.reduce_stat(values, done, "p95")
    np.testing.assert_allclose(p95[0, 0], np.percentile(vel[0, 0, 0], 95), rtol=1e-6)
    frac = hm.reduce_stat(values, done, "frac_gt:0.5")
    np.testing.assert_allclose(frac[0, 1], np.mean(vel[0, 1, 0] > 0.5))
    assert np.isnan(z[1, 1])  # unfinished cell stays empty, not zero
    _, _, n_div2, _ = hm.cell_table(ds, "vel_rmse", ["plant.mass_error_scale", "layer"],
                                    sel=["controller.bound=paper"])
    assert n_div2[2, 1] == 1 and n_div2.sum() == 1  # the diverged cell is found (and hatched)


def test_unplotted_axis_must_be_selected_or_pooled(store, tmp_path):
    path, vel, _ = store
    with pytest.raises(hm.HeatmapError, match=r"\['layer'\] are neither plotted nor selected"):
        hm.heatmap(str(path), x="plant.mass_error_scale", y="controller.bound",
                   metric="vel_rmse", out=str(tmp_path / "x.png"))
    with pytest.raises(hm.HeatmapError, match="not a value of layer"):
        hm.heatmap(str(path), x="plant.mass_error_scale", y="controller.bound",
                   metric="vel_rmse", out=str(tmp_path / "x.png"), sel=["layer=thick"])
    with pytest.raises(hm.HeatmapError, match="--metric 'speed'"):
        hm.heatmap(str(path), x="plant.mass_error_scale", y="controller.bound",
                   metric="speed", out=str(tmp_path / "x.png"), pool=True)
    with pytest.raises(hm.HeatmapError, match="--stat 'p99'"):
        hm.parse_stat("p99")
    ds = sweep.open_store(path)
    values, done, _, _ = hm.cell_table(ds, "vel_rmse", ["plant.mass_error_scale",
                                                        "controller.bound"], pool=True)
    assert values.shape == (3, 2, 16)  # instances × the pooled layer axis
    out = tmp_path / "pooled.png"
    hm.heatmap(str(path), x="plant.mass_error_scale", y="controller.bound", metric="vel_rmse",
               out=str(out), pool=True)
    assert _png(out)


def test_cli_heatmap_and_report(store, tmp_path, capsys):
    from vacjax import cli

    path, vel, _ = store
    out = tmp_path / "cli.png"
    assert cli.main(["--no-cache", "heatmap", str(path), "--x", "layer", "--y",
                     "plant.mass_error_scale", "--metric", "vel_rmse", "--sel",
                     "controller.bound=corrected", "--annotate", "--out", str(out)]) == 0
    assert _png(out)
    assert cli.main(["--no-cache", "report", str(path), "--metrics", "vel_rmse"]) == 0
    text = capsys.readouterr().out
    rows = [line for line in text.splitlines() if line.startswith(("0 ", "0.5 ", "1 "))]
    assert len(rows) == 12  # one row per cell
    assert "0/8" in text  # the unfinished cell
    # values in reading units (vel_rmse in mm/s), three significant digits
    assert labels.metric("vel_rmse").format(np.mean(vel[0, 0, 0])) in text
    assert max(len(line) for line in text.splitlines()) <= 120


# --- failure is a result ----------------------------------------------------------------------

ALL_DIVERGED = (0, 0, 0)  # mass_error_scale 0.0, bound paper, phi=0.03
MIXED = (1, 0, 0)
MIXED_DIVERGED = (0, 3, 5)


@pytest.fixture(scope="module")
def failing(tmp_path_factory):
    path, plan, spec, g = _empty_store(tmp_path_factory.mktemp("fail"), SPEC)
    rng = np.random.default_rng(1)
    shape = spec.shape + (spec.instances,)
    for m in spec.metrics:
        v = (np.zeros(shape) if m in ("diverged", "limit_cycle") else
             np.full(shape, np.nan) if m == "diverge_time" else
             rng.uniform(0.0, 1.0, shape)).astype(np.float32)
        g[m][...] = np.broadcast_to(v.reshape(v.shape + (1,) * (g[m].ndim - v.ndim)), g[m].shape)
    _diverge(path, plan, ALL_DIVERGED, range(spec.instances))
    _diverge(path, plan, MIXED, MIXED_DIVERGED)
    return path, spec


def _numpy_stat(v: np.ndarray, stat: str, higher_is_better: bool) -> float:
    """The statistic with every NaN (diverged) sample taken as the worst: a NumPy computation
    on a finite sentinel beyond every value, mapped back to ±inf."""
    big = 1e300
    w = np.where(np.isnan(v), -big if higher_is_better else big, v.astype(float))
    if stat.startswith("frac_gt:"):
        return float(np.mean(w > float(stat[8:])))
    if stat.startswith("frac_lt:"):
        return float(np.mean(w < float(stat[8:])))
    if stat in ("min", "max") and np.isnan(v).any():  # one failure makes the extreme a failure
        return -np.inf if higher_is_better else np.inf
    out = {"mean": np.mean, "median": np.median, "max": np.max, "min": np.min,
           "p95": lambda a: np.percentile(a, 95)}[stat](w)
    return float(np.inf if out > 1e299 else -np.inf if out < -1e299 else out)


@pytest.mark.parametrize("metric", ["vel_rmse", "in_layer_frac"])
@pytest.mark.parametrize("stat", ["mean", "median", "p95", "max", "min", "frac_gt:0.5",
                                  "frac_lt:0.5"])
def test_every_statistic_treats_diverged_as_failure(failing, metric, stat):
    path, spec = failing
    ds = hm._open(str(path))
    dims = ["plant.mass_error_scale", "controller.bound", "layer"]
    values, done, n_div, _ = hm.cell_table(ds, metric, dims)
    z = hm.reduce_stat(values, done, stat, metric)
    raw = ds[metric].values
    higher = metric == "in_layer_frac"
    for cell in (ALL_DIVERGED, MIXED, (2, 1, 1)):
        expected = _numpy_stat(raw[cell], stat, higher)
        if np.isfinite(expected):
            np.testing.assert_allclose(z[cell], expected, rtol=1e-6, err_msg=f"{cell} {stat}")
        else:
            assert z[cell] == expected, (cell, stat, z[cell])
    assert n_div[ALL_DIVERGED] == spec.instances and n_div[MIXED] == len(MIXED_DIVERGED)
    # the all-diverged cell is the worst of the grid by every statistic, in the direction of
    # the metric and of the statistic (a fraction below T is bad for an error metric's frac_lt
    # only in that it is small)
    higher_worse = (not higher) != stat.startswith("frac_lt")
    worst, best = (np.nanmax(z), np.nanmin(z)) if higher_worse else (np.nanmin(z), np.nanmax(z))
    assert z[ALL_DIVERGED] == worst
    if stat in ("min", "max", "mean"):  # one divergence makes these the worst too
        assert z[MIXED] == worst
    assert z[MIXED] != best or np.all(z == best)


def test_all_diverged_cell_is_drawn_worst_and_reported(failing, tmp_path, capsys):
    path, spec = failing
    z = np.array([[np.inf, 0.2], [0.4, np.nan]])
    drawn = hm.drawn_values(z, 0.2, 0.4)
    assert drawn[0, 0] == 0.4 and np.isnan(drawn[1, 1])  # worst end; unfinished stays grey
    assert hm.drawn_values(np.array([-np.inf]), 0.1, 0.9)[0] == 0.1
    out = tmp_path / "fail.png"
    hm.heatmap(str(path), x="plant.mass_error_scale", y="controller.bound", metric="vel_rmse",
               out=str(out), sel=["layer=phi=0.03"], annotate=True)
    assert _png(out)
    hm.report(str(path), metrics=["vel_rmse"])
    rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith("0 ")]
    row = next(r for r in rows if "paper" in r and "phi=0.03" in r)
    assert f"{spec.instances}/{spec.instances}" in row.split()[4] and "inf / inf" in row


LONG_SPEC = HEAD + """
"plant.mass_error_scale" = [0.0, 1.0]
layer = [
  { label = "saturation phi=0.03", "controller.switching" = "saturation", "controller.phi" = 0.03 },
  { label = "saturation phi=0.1", "controller.switching" = "saturation", "controller.phi" = 0.1 },
  { label = "variable lam=100", "controller.switching" = "variable", "controller.lam" = 100.0 },
  { label = "variable lam=250", "controller.switching" = "variable", "controller.lam" = 250.0 },
]
"""


def test_annotations_fit_their_cells_and_labels_do_not_overlap(tmp_path, monkeypatch):
    """Values printed as "2.68e-04" and column labels of 18 characters: every annotation lies
    inside its own cell and no two x tick labels overlap, as drawn."""
    from vacjax.studies import figures

    path, plan, spec, g = _empty_store(tmp_path, LONG_SPEC)
    shape = spec.shape + (spec.instances,)
    # vel_rmse reads in mm/s: 2.7e-7 m/s prints as an 8-character value such as "2.68e-04"
    vel = np.random.default_rng(1).uniform(2e-7, 9e-7, shape).astype(np.float32)
    for m in spec.metrics:
        value = np.zeros(shape, np.float32) if m in sweep.FLAG_METRICS else vel
        g[m][...] = np.broadcast_to(value.reshape(value.shape + (1,) * (g[m].ndim - value.ndim)),
                                    g[m].shape).astype(g[m].dtype)
    _mark_finished(path, plan, g)
    drawn = {}
    save = figures.save

    def keep(fig, out, *args, **kw):
        fig.canvas.draw()
        r = fig.canvas.get_renderer()
        ax = fig.axes[0]
        cells = ax.transData
        boxes = []
        for t in ax.texts:
            i, j = t.get_position()
            (x0, y0), (x1, y1) = cells.transform([(i - 0.5, j - 0.5), (i + 0.5, j + 0.5)])
            boxes.append((t.get_text(), t.get_window_extent(r), (x0, y0, x1, y1)))
        drawn["cells"] = boxes
        ticks = [t for t in ax.get_xticklabels() if t.get_text()]
        drawn["ticks"] = [t.get_window_extent(r) for t in ticks]
        drawn["rotation"] = ticks[0].get_rotation()
        drawn["line_px"] = ticks[0].get_fontsize() * fig.dpi / 72
        drawn["column_px"] = abs(cells.transform((1, 0))[0] - cells.transform((0, 0))[0])
        return save(fig, out, *args, **kw)

    monkeypatch.setattr(figures, "save", keep)
    hm.heatmap(str(path), x="layer", y="plant.mass_error_scale", metric="vel_rmse",
               out=str(tmp_path / "long.png"), annotate=True)
    assert len(drawn["cells"]) == 8 and all("e-04" in txt for txt, _, _ in drawn["cells"])
    for txt, box, (x0, y0, x1, y1) in drawn["cells"]:
        assert x0 <= box.x0 and box.x1 <= x1 and y0 <= box.y0 and box.y1 <= y1, txt
    ticks = drawn["ticks"]
    assert len(ticks) == 4
    if drawn["rotation"] == 0:
        for a, b in zip(ticks, ticks[1:]):
            assert not a.overlaps(b), (a, b)
    else:  # parallel slanted lines: one column apart, their gap across the text is Δx·sin θ
        gap = drawn["column_px"] * np.sin(np.radians(drawn["rotation"]))
        assert gap >= drawn["line_px"], (gap, drawn["line_px"])


def test_fraction_of_healthier_cell_beats_a_cell_with_divergences(failing):
    """frac_gt on a higher-is-better metric: a diverged instance is not a success (it used to
    count as one, so a cell with divergences showed a larger fraction than a healthy one)."""
    v = np.array([[0.9] * 7 + [np.nan], [0.9] * 5 + [0.1] * 3])
    done = np.ones(v.shape, bool)
    in_layer = hm.reduce_stat(v, done, "frac_gt:0.5", "in_layer_frac")
    np.testing.assert_allclose(in_layer, [7 / 8, 5 / 8])
    np.testing.assert_allclose(hm.reduce_stat(v, done, "frac_lt:0.5", "in_layer_frac"),
                               [1 / 8, 3 / 8])
    # on an error metric the diverged instance exceeds every threshold
    np.testing.assert_allclose(hm.reduce_stat(v, done, "frac_gt:0.5", "vel_rmse"), [8 / 8, 5 / 8])
    np.testing.assert_allclose(hm.reduce_stat(v, done, "frac_lt:0.5", "vel_rmse"), [0, 3 / 8])
    for stat in ("min", "max"):
        assert hm.reduce_stat(v, done, stat, "vel_rmse")[0] == np.inf
        assert hm.reduce_stat(v, done, stat, "in_layer_frac")[0] == -np.inf


@pytest.mark.parametrize("bad", ["frac_gt:nan", "frac_gt:inf", "frac_lt:", "frac_gt", "p50"])
def test_stat_threshold_must_be_a_finite_number(bad):
    with pytest.raises(hm.HeatmapError, match="--stat"):
        hm.parse_stat(bad)


def test_report_prints_fractions_as_fractions(failing, capsys):
    path, spec = failing
    hm.report(str(path), metrics=["vel_rmse"], stat="frac_gt:0.5")
    out = capsys.readouterr().out
    row = next(r for r in out.splitlines() if r.startswith("0 ") and "paper" in r
               and "phi=0.03" in r)
    # the all-diverged cell: every instance exceeds, a fraction of 1 (not 1000 mm/s)
    assert float(row.split()[-3]) == 1.0, row
    assert "frac_gt:0.5/p95 [1/mm/s]" in out


def test_report_refuses_the_internal_completion_mask(failing):
    path, _ = failing
    with pytest.raises(hm.HeatmapError, match="_finished"):
        hm.report(str(path), metrics=["_finished"])
