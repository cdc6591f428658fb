"""Law options traced per row (vacjax.control.options): one program for scenarios that differ
only in mode, surface, gain, bound or switching, each row equal to its own static program."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from conftest import OTHER_COMPILER_ATOL_OF_MAX, PINNED_COMPILER, assert_close_to_rounding
from vacjax.control import options
from vacjax.setup import assemble, config
from vacjax.sim import rollout
from vacjax.studies.paper import run as paper_run

N = 3  # instances per scenario
DURATION = 0.25  # s


def _scenario(name):
    cfg = config.load(name, overrides={"sim.duration": DURATION})
    setup = dataclasses.replace(paper_run._setup(cfg, 0), record_every=1)
    return setup, assemble.params_from_config(cfg), paper_run.draw_instances(cfg, N, seed=3)


def _run(setup, params, inst):
    fn = jax.jit(jax.vmap(lambda p, i: rollout.run(setup, p, i)[:2],
                          in_axes=(rollout.all_batched(params), rollout.all_batched(inst))))
    return jax.tree.map(np.asarray, fn(params, inst))


# Selecting a branch returns its value exactly, but XLA:CPU fuses the program that computes
# every branch differently from the one-branch program where a branch's constants fold (the
# human-leading reference is zero): rows with a traced mode differ by float32 rounding, carried
# over the horizon (seen ≤ 3.8e-6 of a trajectory's largest value in 250 steps for planar2,
# 1.3e-5 for Fig. 8c without AFC); gen3_planar3's leading rows (Figs. 5, 7, 8b: gain, bound,
# switching, AFC and its filter traced) keep the static program's bits. Those figures are the
# pinned jaxlib's (jaxlib 0.11 gives Fig. 7's chattering x-double-dot 1.1e-4 of its largest value).
OPTIONS_RTOL = 1e-4
OPTIONS_ATOL_OF_MAX = 5e-5


@pytest.mark.parametrize("names,traced,bits", [
    (("paper-fig1e", "paper-fig1f", "paper-fig2", "paper-fig3c"), {"mode", "surface"}, False),
    (("paper-fig5-constant", "paper-fig7"), {"gain", "bound", "switching"}, True),
    (("paper-fig7", "paper-fig8-leading", "paper-fig8-following-noafc"),
     {"mode", "afc", "filter"}, False),
])
def test_traced_options_equal_each_rows_static_program(names, traced, bits):
    scenarios = {n: _scenario(n) for n in names}
    groups = options.group({n: s for n, (s, _, _) in scenarios.items()})
    assert list(groups.values()) == [list(names)], "one program for the whole group"
    (merged,) = groups
    assert {n for n in options.NAMES if getattr(merged, n) == options.TRACED} == traced
    P = assemble.concat_rows([assemble.repeat_rows(p, N) for _, p, _ in scenarios.values()])
    inst = assemble.concat_rows([i for _, _, i in scenarios.values()])
    metrics, traj = _run(merged, P, inst)
    for j, (name, (setup, params, i)) in enumerate(scenarios.items()):
        ref = _run(setup, assemble.repeat_rows(params, N), i)
        rows = slice(j * N, (j + 1) * N)
        for got, want in zip((metrics, traj), ref):
            assert set(got) == set(want)
            for key in want:
                a, b = got[key][rows], want[key]
                if a.dtype == bool or bits and PINNED_COMPILER:
                    np.testing.assert_array_equal(a, b, err_msg=f"{name} {key}")
                else:
                    assert_close_to_rounding(a, b, f"{name} {key}", rtol=OPTIONS_RTOL,
                                             atol_of_max=OPTIONS_ATOL_OF_MAX if PINNED_COMPILER
                                             else OTHER_COMPILER_ATOL_OF_MAX)


def test_static_options_trace_one_branch():
    calls = []
    setup = dataclasses.replace(assemble.setup_from_config(config.load("paper-fig7")))
    out = options.choose(setup, None, ("gain", "switching"),
                         lambda g, s: calls.append((g, s)) or 1.0)
    assert out == 1.0 and calls == [("reachability", "variable")]


def test_traced_options_select_the_rows_combination():
    setup = dataclasses.replace(assemble.setup_from_config(config.load("paper-fig7")),
                                gain=options.TRACED, mode=options.TRACED)
    base = assemble.params_from_config(config.load("paper-fig7"))

    def value(gain, mode):
        p = base.replace(law_options=options.codes(
            {"mode": mode, "surface": "proposed", "gain": gain, "bound": "paper",
             "switching": "variable", "afc": False, "filter": "lowpass"}))
        return float(options.choose(setup, p, ("gain", "mode"),
                                    lambda g, m: 10.0 * (g == "reachability") + (m == "following")))

    assert [value(g, m) for g in ("constant", "reachability") for m in ("leading", "following")] \
        == [0.0, 1.0, 10.0, 11.0]


def test_merging_refuses_setups_that_differ_in_more_than_the_options():
    a = assemble.setup_from_config(config.load("paper-fig7"))
    with pytest.raises(ValueError, match="more than the law options"):
        options.merged([a, dataclasses.replace(a, transient_steps=7)])
    assert options.merged([a, a]) == a, "identical Setups stay static"


def test_codes_refuse_an_unknown_choice_naming_the_key():
    with pytest.raises(ValueError, match=r"controller\.surface = 'sliding': expected "
                                         r"conventional\|velocity\|proposed"):
        options.codes({"mode": "leading", "surface": "sliding", "gain": "constant",
                       "bound": "paper", "switching": "sign", "afc": False, "filter": "none"})
    with pytest.raises(ValueError, match=r"controller\.afc = 1: expected False\|True"):
        options.codes({"mode": "leading", "surface": "proposed", "gain": "constant",
                       "bound": "paper", "switching": "sign", "afc": 1, "filter": "none"})


def test_a_traced_option_without_codes_is_refused():
    setup = dataclasses.replace(assemble.setup_from_config(config.load("paper-fig7")),
                                gain=options.TRACED)
    params = assemble.params_from_config(config.load("paper-fig7")).replace(law_options=None)
    with pytest.raises(ValueError, match=r"Setup.gain = 'traced': expected Params.law_options"):
        options.choose(setup, params, "gain", lambda g: 0.0)


def test_a_known_program_that_serves_a_group_is_reused():
    setups = {n: paper_run._setup(config.load(n), 0)
              for n in ("paper-fig14", "paper-fig16", "paper-fig18")}
    (every,) = options.group(setups)
    assert every.mode == options.TRACED
    # the leading-mode scenarios alone would be static; with the program of all three known
    # they run on it (the ablation re-runs Figs. 14 and 16 with the experiment-like programs)
    alone = {n: setups[n] for n in ("paper-fig14", "paper-fig16")}
    (static,) = options.group(alone)
    assert static.mode == "leading"
    assert options.group(alone, known=[every]) == {every: ["paper-fig14", "paper-fig16"]}
    assert options.group(alone, known=[every, static]) == {static: ["paper-fig14", "paper-fig16"]}
