"""The designs and the indices of the study, by SALib (Herman & Usher 2017): Morris elementary
effects (Morris 1991, with Campolongo et al. 2007's μ*) to screen every factor, Saltelli's
design on a Sobol' sequence for first- and total-order indices (Saltelli et al. 2010) of the few
that matter. Every design lives on the unit hypercube; :meth:`Factor.value` maps a coordinate to
the factor's value (log-uniform where ``scale = "log"``, a level's bin for a discrete factor),
so an elementary effect is per unit of the factor's range."""

from __future__ import annotations

from typing import Sequence

import numpy as np

CONFIDENCE = 0.95
RESAMPLES = 1000  # bootstrap resamples of SALib's confidence intervals


def problem(names: Sequence[str]) -> dict:
    return {"num_vars": len(names), "names": list(names), "bounds": [[0.0, 1.0]] * len(names)}


def morris_design(names: Sequence[str], trajectories: int, levels: int, seed: int) -> np.ndarray:
    """(trajectories·(k + 1), k) points of ``trajectories`` one-at-a-time paths on a grid of
    ``levels`` levels."""
    from SALib.sample import morris

    return morris.sample(problem(names), trajectories, num_levels=levels, seed=seed)


def morris_indices(names, X: np.ndarray, Y: np.ndarray, levels: int, seed: int) -> dict:
    """{name: (μ*, its CI half-width, μ, σ)} of the output ``Y`` over the design ``X``."""
    from SALib.analyze import morris

    res = morris.analyze(problem(names), X, np.asarray(Y, float), num_levels=levels,
                         num_resamples=RESAMPLES, conf_level=CONFIDENCE, seed=seed)
    return {n: dict(mu_star=float(res["mu_star"][i]), mu_star_conf=float(res["mu_star_conf"][i]),
                    mu=float(res["mu"][i]), sigma=float(res["sigma"][i]))
            for i, n in enumerate(names)}


def sobol_design(names: Sequence[str], samples: int, seed: int) -> np.ndarray:
    """(samples·(k + 2), k) points of Saltelli's design for first- and total-order indices."""
    from SALib.sample import sobol

    return sobol.sample(problem(names), samples, calc_second_order=False, seed=seed)


def sobol_indices(names, Y: np.ndarray, seed: int) -> dict:
    """{name: (S1, its CI half-width, ST, its CI half-width)} of ``Y`` over the design."""
    from SALib.analyze import sobol

    Y = np.asarray(Y, float)
    if not np.std(Y) > 0:  # an output that does not vary has no variance to apportion
        nan = float("nan")
        return {n: dict(S1=nan, S1_conf=nan, ST=nan, ST_conf=nan) for n in names}
    res = sobol.analyze(problem(names), np.asarray(Y, float), calc_second_order=False,
                        num_resamples=RESAMPLES, conf_level=CONFIDENCE, seed=seed)
    return {n: dict(S1=float(res["S1"][i]), S1_conf=float(res["S1_conf"][i]),
                    ST=float(res["ST"][i]), ST_conf=float(res["ST_conf"][i]))
            for i, n in enumerate(names)}
