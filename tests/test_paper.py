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


def test_an_effect_within_its_equivalence_margin_is_no_measurable_difference():
    rng = np.random.default_rng(3)
    tiny = 0.004 + 0.002 * rng.standard_normal(64)  # C7's size: 0.004 N/s of ≈ 2.5 N/s
    t = paper.Test("x", "chatter_tv", tiny, "<", margin=0.025).evaluate()
    assert t["status"] == paper.claims.NO_DIFFERENCE and t["p_equivalence"] < paper.claims.ALPHA
    big = paper.Test("x", "chatter_tv", -0.5 + 0.01 * rng.standard_normal(64), "<",
                     margin=0.025).evaluate()
    assert big["status"] == "holds"
    # an effect that may be larger than the margin is not declared equivalent
    wide = paper.Test("x", "chatter_tv", rng.normal(0.0, 0.5, 64), "<", margin=0.025)
    assert wide.evaluate()["status"] == "inconclusive"
    holds = paper.Test("a", "m", np.ones(20), ">")
    same = paper.Test("b", "m", tiny, "<", margin=0.025)
    assert paper.Claim("C", "t", "f", [holds, same]).verdict()[0] == \
        paper.claims.NO_DIFFERENCE


def _results(**metrics):
    from vacjax.studies.paper.result import Result

    return {name: Result(None, {k: np.asarray(v, float) for k, v in m.items()}, {}, {})
            for name, m in metrics.items()}


def test_c6_third_test_can_fail():
    ok = {"vel_rmse": [0.001] * 8, "chatter_tv": [1.0] * 8, "in_layer_frac": [0.9] * 8}
    thin = {"vel_rmse": [0.001] * 8, "chatter_tv": [3.0] * 8, "in_layer_frac": [1.0] * 8}
    r = _results(**{"paper-fig7": ok, "paper-fig6": thin})
    (c6,) = paper.build_claims(r, partial=True)
    assert c6.id == "C6" and c6.verdict()[0] == "holds"
    r["paper-fig7"].metrics["in_layer_frac"] = np.zeros(8)  # σ never inside its layer
    (c6,) = paper.build_claims(r, partial=True)
    verdict, rows = c6.verdict()
    assert verdict != "holds" and rows[2]["status"] == "opposite"


def test_claim_scenarios_are_read_off_the_claims():
    from vacjax.studies.paper import claims

    needed = claims.claim_scenarios()
    assert tuple(needed) == CLAIMS
    assert sorted(needed["C8"]) == ["paper-fig10", "paper-fig9"]
    assert "paper-fig8-following-noafc" in needed["C7"]
    assert all(n in ps.ALL for names in needed.values() for n in names)


def test_idealised_ft_noise_has_the_experiment_like_density():
    from vacjax.studies.paper import readings, run

    exp = config.load("paper-fig12")
    ideal = readings.idealised_configs({"paper-fig12": exp})["paper-fig12"]
    a = np.asarray(paper.draw_instances(exp, 4, seed=1).ft_noise_std)[:, 0]
    b = np.asarray(paper.draw_instances(ideal, 4, seed=1).ft_noise_std)[:, 0]
    rate_exp, rate_ideal = exp["sensor.ft_rate_hz"], 1.0 / ideal["sim.dt"]
    # one-sided density σ/√(f_s/2), the same draw in both readings
    np.testing.assert_allclose(a / np.sqrt(rate_exp / 2), b / np.sqrt(rate_ideal / 2), rtol=1e-6)
    assert run.ft_noise_density() == pytest.approx(0.1 / np.sqrt(50.0))


def test_paper_sources_cover_the_modules_it_imports():
    # in a fresh interpreter: the modules the paper run imports, not those other tests loaded
    import json
    import pathlib
    import subprocess
    import sys

    import vacjax
    from vacjax.studies.paper import command

    code = ("import json, sys, vacjax.studies.paper.command, vacjax.studies.paper.run\n"
            "print(json.dumps({n: m.__file__ for n, m in list(sys.modules.items())\n"
            "                  if n.startswith('vacjax.') and getattr(m, '__file__', None)}))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    root = pathlib.Path(vacjax.__file__).parent
    covered = {p for pat in command.SOURCES for p in root.glob(pat)}
    for name, f in json.loads(proc.stdout.splitlines()[-1]).items():
        assert pathlib.Path(f) in covered, f"{name} is not in paper.command.SOURCES"


def test_committed_paper_report_was_made_by_the_current_sources():
    import pathlib

    from vacjax.studies.paper import command

    root = pathlib.Path(__file__).resolve().parent.parent
    meta = json.loads((root / "sweeps/paper/verdicts.json").read_text())["meta"]
    now = command.sources()["digest"]
    made = meta.get("sources", {}).get("digest")
    assert made == now, (
        f"sweeps/paper was made by other sources (digest {made}, the sources now {now}): "
        f"regenerate it with `{command.REGENERATE}` and commit the result")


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


def test_a_bad_sensitivity_result_is_refused_before_any_work(tmp_path, capsys):
    out = tmp_path / "never"
    bad = tmp_path / "sensitivity.json"
    bad.write_text("{}")
    assert cli.main(["--no-cache", "paper", "--out", str(out), "--sensitivity", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "--sensitivity" in err and "sensitivity.json" in err
    assert not out.exists()


def test_instances_beyond_memory_refused_before_any_work(tmp_path, capsys):
    # sized for the largest call: a group's scenarios run as one batch on its merged program
    out = tmp_path / "never"
    assert cli.main(["--no-cache", "paper", "--out", str(out), "--instances", "1000000000"]) == 2
    err = capsys.readouterr().err
    assert "--instances = 1000000000" in err and "MB of working memory" in err
    assert "instances in one call" in err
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
                                    "does not hold", "no measurable difference")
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


# On a launch-bound device a program's scenarios record as one batch; on the CPU they record
# one by one, because XLA:CPU compiles each batch size its own way: the two agree to float32
# rounding carried over the horizon (seen ≤ 1.2e-5 of a largest value at 0.6 s; the metrics-only
# batch is the same program either way, so the N instances' metrics are the same bits).
BATCHED_RTOL = 1e-3
BATCHED_ATOL_OF_MAX = 1e-4


def test_recordings_batched_per_program_equal_one_by_one():
    from conftest import assert_close_to_rounding

    cfgs = paper.load_configs(["paper-fig9", "paper-fig12", "paper-fig13"], quick=True)
    quiet = dict(log=lambda s: None, progress=False)
    one = paper.run_all(cfgs, 4, 2, 0, False, together=False, **quiet)
    both = paper.run_all(cfgs, 4, 2, 0, False, together=True, **quiet)
    assert list(both) == list(one) == list(cfgs)
    for name in cfgs:
        for what in ("metrics", "sub_metrics", "traj"):
            a, b = getattr(both[name], what), getattr(one[name], what)
            assert set(a) == set(b)
            for key in b:
                assert a[key].shape == b[key].shape, (name, what, key)
                assert_close_to_rounding(a[key], b[key], f"{name} {what} {key}",
                                         rtol=BATCHED_RTOL, atol_of_max=BATCHED_ATOL_OF_MAX)
        for key in both[name].metrics:
            np.testing.assert_array_equal(both[name].metrics[key], one[name].metrics[key])


@pytest.mark.parametrize("together", [False, True])
def test_ablation_runs_each_factor_or_all_in_one_batch_with_the_same_verdicts(together):
    import types

    from vacjax.studies.paper import readings

    cfgs = paper.load_configs(ps.ALL, quick=True)
    calls = []

    def run_all(c, n, n_record, seed, quick, log, prepare_also=()):
        calls.append(list(c))
        return {name: types.SimpleNamespace(cfg=cfg) for name, cfg in c.items()}

    class Claim:  # holds only without the torque lag (its pole reverted to the identity)
        id, figures, text = "C11", "13, 14", ""

        def __init__(self, r):
            self.r = r

        def verdict(self):
            lag = self.r["paper-fig13"].cfg["actuator.bandwidth_hz"]
            return ("holds" if lag >= readings.IDENTITY_HZ else "opposite"), []

    base = {name: types.SimpleNamespace(cfg=cfg) for name, cfg in cfgs.items()}
    out = readings.ablate(lambda *a, **kw: run_all(*a, **kw), lambda r: [Claim(r)], cfgs,
                          {"experiment-like": base}, {"idealised": {"C11": "holds"},
                                                      "experiment-like": {"C11": "opposite"}},
                          4, 2, 0, True, lambda s: None, together=together)
    assert out["C11"]["deciding"] == ["torque lag (100 Hz)"]
    assert out["C11"]["factors"]["joint friction"] == "opposite"
    assert len(calls) == (1 if together else len(readings.ABLATIONS))
    if together:  # each factor's scenarios under their own names, all in the one call
        assert len(calls[0]) == 2 * len(readings.ABLATIONS)
        assert {name.split("|")[0] for name in calls[0]} == {"paper-fig13", "paper-fig14"}
