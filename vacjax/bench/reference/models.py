"""The MuJoCo C models a reference simulates: the handle and the links of a model, and copies
with per-instance link masses."""

from __future__ import annotations

import copy

import mujoco
import numpy as np


def _model_facts(mj: mujoco.MjModel):
    site = int(mj.site("handle").id)
    body = int(mj.site_bodyid[site])
    links = np.nonzero(mj.body_jntnum > 0)[0]
    if np.any(mj.jnt_type > 2):
        pass  # hinge (3) and slide (2) only below
    return site, body, links


def _load(model: str) -> mujoco.MjModel:
    from vacjax.plant.models import load_mj_model

    return load_mj_model(model)


def scaled_model(mj: mujoco.MjModel, links: np.ndarray, scale: np.ndarray) -> mujoco.MjModel:
    """A copy of ``mj`` whose link masses and inertias are scaled by ``scale`` (n_links,) — the
    C counterpart of vacjax's cinert scaling (SPEC §2: centre of mass kept)."""
    m = copy.copy(mj)
    m.body_mass[links] = mj.body_mass[links] * scale
    m.body_inertia[links] = mj.body_inertia[links] * scale[:, None]
    return m
