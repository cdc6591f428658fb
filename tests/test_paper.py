"""Tests for the paper reproduction: scenarios, statistics, verdict logic, and the quick run."""

import json
import math

import numpy as np
import pytest

from vacjax import cli
from vacjax.setup import config
from vacjax.studies import paper
from vacjax.setup.scenarios import paper as ps
from vacjax.setup.scenarios import list_scenarios

PAPER_FIGURES = ("fig1", "fig2", "fig3", "fig5", "fig6", "fig7", "fig8", "fig9", "fig10",
                 "fig11", "fig12", "fig13", "fig14", "fig16", "fig18")
CLAIMS = tuple(f"C{i}" for i in range(1, 15))


def test_every_paper_figure_has_valid_scenarios():
    assert tuple(ps.FIGURES) == PAPER_FIGURES
    listed = {name for name, _ in list_scenarios()}
    for name in ps.ALL:
        assert name in listed
        cfg = config.load(name)  # validates every key
        assert cfg.scenario == name
    exp = config.load("paper-fig14")
    assert exp["plant.true_masses"] == tuple(ps.EXP_TRUE)
    assert exp["controller.filter"] == "lowpass_psmf" and exp["controller.afc"]
    assert config.load("paper-fig13")["controller.filter"] == "none"
    assert config.load("paper-fig16")["plant.model_masses"][2] == 2.75
    assert config.load("paper-fig10")["controller.K"][0] == 70.0
    assert config.load("paper-fig1e")["sim.model"] == "planar2"


def test_bootstrap_ci_brackets_the_mean_and_shrinks():
    rng = np.random.default_rng(1)
    small = rng.normal(2.0, 1.0, 30)
    large = rng.normal(2.0, 1.0, 3000)
    m, lo, hi = paper.bootstrap_ci(small)
    assert lo < m < hi
    m2, lo2, hi2 = paper.bootstrap_ci(large)
    assert (hi2 - lo2) < (hi - lo) / 3
    assert lo2 < 2.0 < hi2
    # NaN entries (e.g. a reach time that never happened) are ignored, not propagated.
    m3, lo3, hi3 = paper.bootstrap_ci(np.array([1.0, np.nan, 1.0]))
    assert m3 == lo3 == hi3 == 1.0
    assert all(math.isnan(x) for x in paper.bootstrap_ci(np.array([np.nan])))


def test_verdict_logic():
    pos = np.full(50, 1.0) + np.linspace(-0.1, 0.1, 50)
    mixed = np.linspace(-1.0, 1.0, 50)
    assert paper.Test("x", "m", pos, ">").evaluate()["status"] == "holds"
    assert paper.Test("x", "m", pos, "<").evaluate()["status"] == "opposite"
    assert paper.Test("x", "m", mixed, ">").evaluate()["status"] == "inconclusive"
    assert paper.Test("x", "m", np.zeros(5), "==0").evaluate()["status"] == "holds"
    assert paper.Test("x", "m", np.array([0.0, 3.0]), "==0").evaluate()["status"] != "holds"
    holds = paper.Test("a", "m", pos, ">")
    fails = paper.Test("b", "m", pos, "<")
    assert paper.Claim("C", "t", "f", [holds, holds]).verdict()[0] == "holds"
    assert paper.Claim("C", "t", "f", [holds, fails]).verdict()[0] == \
        "holds only under stated conditions"
    assert paper.Claim("C", "t", "f", [fails]).verdict()[0] == "does not hold"


def test_draws_are_paired_and_keep_the_believed_model():
    a = config.load("paper-fig11")
    b = config.load("paper-fig12")
    ia = paper.draw_instances(a, 4, seed=3)
    ib = paper.draw_instances(b, 4, seed=3)
    np.testing.assert_array_equal(np.asarray(ia.true_scale), np.asarray(ib.true_scale))
    np.testing.assert_array_equal(np.asarray(ia.key), np.asarray(ib.key))
    assert np.ptp(np.asarray(ia.true_scale)[:, 0]) > 0  # masses do vary across instances
    ms = np.asarray(ia.model_scale)
    np.testing.assert_allclose(ms, np.broadcast_to(ms[0], ms.shape))  # the model is fixed
    assert np.all(np.asarray(ia.ft_noise_std)[:, :2] >= 0.05)  # RANDOM_EXP: U(0.05, 0.15) N


def test_bad_instances_fail_before_any_work(tmp_path):
    out = tmp_path / "never"
    assert cli.main(["--no-cache", "paper", "--out", str(out), "--instances", "1"]) == 2
    assert not out.exists()


@pytest.mark.slow
def test_quick_run_writes_gallery_and_all_claims(tmp_path):
    out = tmp_path / "paper"
    assert cli.main(["paper", "--quick", "--out", str(out)]) == 0
    for fig in PAPER_FIGURES + ("fig17",):
        png = out / f"{fig}.png"
        assert png.exists() and 0 < png.stat().st_size < 150_000, fig
    report = (out / "REPORT.md").read_text()
    verdicts = json.loads((out / "verdicts.json").read_text())["claims"]
    assert tuple(verdicts) == CLAIMS
    for cid in CLAIMS:
        assert f"**{cid}**" in report
        for reading in ("idealised", "experiment-like"):
            v = verdicts[cid][reading]
            assert v["verdict"] in ("holds", "holds only under stated conditions",
                                    "does not hold")
            for t in v["tests"]:  # a test whose instances all diverged has no sample (n = 0)
                assert math.isfinite(t["mean"]) or t["n"] == 0, (cid, reading, t["label"])
    for line in report.splitlines():  # table text escaped: no cell split by a bare |
        if line.startswith("| **C13**"):
            assert "\\|" in line or "|ẋ" not in line
    assert (out / "idealised" / "fig13.png").exists()
    from PIL import Image

    with Image.open(out / "fig7.png") as im:  # a quick run's gallery is a screen preview
        assert round(im.info["dpi"][0]) == paper.QUICK_DPI
    metrics = np.load(out / "metrics.npz")
    assert all(metrics[k].shape[0] == paper.QUICK_INSTANCES for k in metrics.files)


def _draw_or_fail(path, fail):
    from vacjax.studies import figures

    if fail:
        raise ValueError(f"cannot draw {path}")
    plt = figures.pyplot()
    fig, ax = plt.subplots(figsize=(2.0, 1.5))
    ax.plot([0, 1], [0, 1])
    return figures.save(fig, path, "png")


@pytest.mark.parametrize("workers", [1, 2])
def test_drawing_in_workers_returns_each_figure_in_order_and_raises_a_jobs_error(tmp_path,
                                                                                  workers):
    from vacjax.studies import figures

    paths = [tmp_path / f"f{i}" for i in range(5)]
    drawing = figures.Drawing([(_draw_or_fail, (p, False)) for p in paths[:3]], workers)
    drawing.submit([(_draw_or_fail, (p, False)) for p in paths[3:]])  # jobs added later
    out = drawing.wait()
    assert out == [p.with_suffix(".png") for p in paths]
    assert all(p.stat().st_size > 0 for p in out)
    bad = figures.Drawing([(_draw_or_fail, (tmp_path / "a", False)),
                           (_draw_or_fail, (tmp_path / "b", True))], workers)
    with pytest.raises(ValueError, match="cannot draw"):
        bad.wait()
    assert (tmp_path / "a.png").exists()  # the figures drawn before the failure are kept


def _die_in_a_worker(path):
    import multiprocessing
    import os

    if multiprocessing.parent_process() is not None:
        os._exit(1)  # the worker dies: the pool breaks
    return _draw_or_fail(path, False)


def test_drawing_falls_back_to_the_caller_when_the_workers_break(tmp_path):
    from vacjax.studies import figures

    paths = [tmp_path / "x", tmp_path / "y"]
    out = figures.Drawing([(_die_in_a_worker, (p,)) for p in paths], 2).wait()
    assert out == [p.with_suffix(".png") for p in paths] and all(p.exists() for p in out)
