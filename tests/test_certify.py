"""vacjax certify: the Clopper–Pearson bound against scipy, the zero-failure plan, bad input
refused before any work, and (slow: compiles the closed loop) a distribution built to fail —
unfiltered delayed acceleration feedback, unstable where Q·ρ(H_w⁻¹Ĥ_w) > 1 (docs/fidelity.md),
with a believed-mass error wide enough that ~10 % of the draws cross it — refused at
ε = 10⁻³, stopped after its first batch, and one of its failure seeds replayed through
``vacjax simulate --draw`` to the same failure.
"""

from __future__ import annotations

import json
import math
import shlex

import numpy as np
import pytest
import scipy.stats

from vacjax import cli, provenance
from vacjax.setup.config import ConfigError
from vacjax.studies import certify


# binomtest finds the interval's ends by root finding (brentq at its default tolerance); ours is
# the Beta quantile in closed form: they agree to the root finder's ~1e-9 relative
ROOT_FINDER_RTOL = 1e-8


@pytest.mark.parametrize("k, n", [(0, 2995), (0, 10), (1, 3000), (3, 50), (7, 7), (12, 400)])
@pytest.mark.parametrize("beta", [0.05, 0.01, 0.2])
def test_upper_bound_equals_scipy_clopper_pearson(k, n, beta):
    ours = certify.upper_bound(k, n, beta)
    one_sided = scipy.stats.binomtest(k, n, alternative="less").proportion_ci(
        confidence_level=1 - beta, method="exact").high
    # the one-sided bound at 1 − β is the upper end of the two-sided interval at 1 − 2β
    two_sided = scipy.stats.binomtest(k, n).proportion_ci(confidence_level=1 - 2 * beta,
                                                          method="exact").high
    np.testing.assert_allclose(ours, one_sided, rtol=ROOT_FINDER_RTOL)
    np.testing.assert_allclose(ours, two_sided, rtol=ROOT_FINDER_RTOL)
    lo = scipy.stats.binomtest(k, n, alternative="greater").proportion_ci(
        confidence_level=1 - beta, method="exact").low
    np.testing.assert_allclose(certify.lower_bound(k, n, beta), lo, rtol=ROOT_FINDER_RTOL, atol=1e-15)


def test_zero_failure_plan():
    n = certify.zero_failure_n(1e-3, 0.05)
    assert n == math.ceil(math.log(0.05) / math.log(1 - 1e-3)) == 2995
    assert certify.upper_bound(0, n, 0.05) <= 1e-3 < certify.upper_bound(0, n - 1, 0.05)
    assert certify.max_failures(n, 1e-3, 0.05) == 0
    assert certify.max_failures(n - 1, 1e-3, 0.05) == -1
    # 1 − β^(1/n): the zero-failure bound in closed form
    np.testing.assert_allclose(certify.upper_bound(0, n, 0.05), 1 - 0.05 ** (1 / n))


def _spec(**certify_table):
    return {
        "scenario": "paper-fig13",
        "config": {"sensor.accel": "delayed", "plant.torque_limit_scale": 0.0,
                   "controller.Q": 1.2, "metrics.transient": 0.05},
        "random": {"model_error": 2.5},
        "certify": {"epsilon": 1e-3, "beta": 0.05, "batch": 16, "duration": 0.5, "seed": 5,
                    **certify_table},
        "failure": {"divergence": True, "limit_cycle": True, "overspeed": 0.05},
    }


@pytest.mark.parametrize("edit, words", [
    (lambda s: s["certify"].update(epsilon=0.0), ["certify.epsilon", "0.0", "(0, 1)"]),
    (lambda s: s["certify"].update(epsilon=1.0), ["certify.epsilon", "(0, 1)"]),
    (lambda s: s["certify"].update(beta=1.5), ["certify.beta", "1.5", "(0, 1)"]),
    (lambda s: s["certify"].update(beta=-0.1), ["certify.beta", "(0, 1)"]),
    (lambda s: s["certify"].update(instances=100), ["certify.instances", "2995"]),
    (lambda s: s["failure"].update(wobble=1.0), ["failure.wobble", "unknown"]),
    (lambda s: s["failure"].update(coupled_oscillation=0.2), ["coupled_oscillation", "human"]),
    (lambda s: s.update(failure={"divergence": False, "limit_cycle": False}), ["no failure mode"]),
    (lambda s: s.update(gains="nowhere/gains.toml"), ["gains", "not found"]),
    (lambda s: s["random"].update(model_eror=2.0), ["random.model_eror"]),
])
def test_bad_spec_fails_clearly(edit, words):
    spec = _spec()
    edit(spec)
    with pytest.raises(ConfigError) as e:
        certify.load_spec(spec)
    for w in words:
        assert w in str(e.value), str(e.value)


def test_cli_refuses_bad_input_before_any_work(tmp_path, capsys):
    import tomli_w

    spec = _spec(beta=1.0)
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(spec))
    out = tmp_path / "out"
    assert cli.main(["--no-cache", "certify", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "certify.beta = 1.0" in err and "(0, 1)" in err
    assert not out.exists()


@pytest.mark.slow
def test_failing_distribution_is_refused_and_a_failure_replays(tmp_path, capsys):
    import tomli_w

    provenance.enable_compilation_cache()
    path = tmp_path / "fail.toml"
    path.write_text(tomli_w.dumps(_spec()))
    out = tmp_path / "cert"
    assert cli.main(["certify", str(path), "--out", str(out), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "needs n ≥ ln β / ln(1 − ε)" in err and "2995" in err  # the plan, shown first
    assert err.index("plan:") < err.index("REFUSED")
    cert = json.loads((out / "certificate.json").read_text())
    assert cert["status"] == "refused" and not cert["certified"]
    assert cert["n"] == 16 and cert["stopped"]  # one batch: the failures rule it out at once
    k = cert["failures"]
    assert 1 <= k <= 8, k  # ~10 % of the draws cross the loop's stability boundary
    assert cert["upper_bound"] == certify.upper_bound(k, 16, 0.05) > 1e-3
    assert cert["per_mode"]["divergence"]["failures"] >= 1
    for key in ("gains", "distribution", "n", "failures", "upper_bound", "confidence", "git"):
        assert key in cert
    report = (out / "report.md").read_text()
    ex = next(e for e in cert["failure_examples"] if "divergence" in e["modes"])
    assert f"instance {ex['index']} (seed 5)" in report and ex["replay"] in report
    # the replay command, run as written (its first two words are `vacjax simulate`)
    argv = shlex.split(ex["replay"])
    assert argv[:2] == ["vacjax", "simulate"]
    assert cli.main(argv[1:]) == 0
    summary = json.loads((out / "replay" / f"instance_{ex['index']}" / "summary.json")
                         .read_text())
    assert summary["metrics"]["diverged"] == 1.0
    # a rerun resumes: nothing is recomputed, the same certificate comes back
    assert cli.main(["certify", str(path), "--out", str(out), "--no-progress"]) == 0
    again = json.loads((out / "certificate.json").read_text())
    assert again["failures"] == k and again["n"] == 16
