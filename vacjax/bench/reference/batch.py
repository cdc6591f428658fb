"""(d): the plant and the believed model as ``mujoco.batch`` batches with the law vectorised
over them in NumPy; (e): ``mujoco.batch`` stepping alone, the native floor."""

from __future__ import annotations

import time

import mujoco
import numpy as np

from .law import Law
from .linalg import _T, _mv
from .models import _load, _model_facts
from .step import LawState, law_step
from .task import task_position


try:  # mujoco.batch is a recent addition; the GPU image may lack it
    from mujoco import batch as mj_batch
except ImportError:  # pragma: no cover - depends on the installed wheel
    mj_batch = None


def batch_available() -> bool:
    return mj_batch is not None


def _require_batch():
    if mj_batch is None:
        raise RuntimeError("mujoco.batch is not available in this mujoco build")


def _set_masses(b, mj, links, scale):
    """Per-simulation link masses and inertias (scale: (nsim, n_links))."""
    mass = b.expand("body_mass")
    inertia = b.expand("body_inertia")
    mass[:, links] = mj.body_mass[links] * scale
    inertia[:, links] = mj.body_inertia[links] * scale[..., None]


class BatchPeer:
    """(d): the plant and the believed model as two ``mujoco.batch.Batch`` of ``nsim``
    simulations; the law runs vectorised over the simulations in NumPy.

    Per control step: the believed model runs ``forward`` at the plant's state (its kinematics
    give J, J̇q̇ and the handle pose — mass-independent — and its M and C q̇ + G the controller's
    model), the law runs in NumPy, and the plant takes one ``mj_step`` with
    ``qfrc_applied = τ + Jᵀ f_h``. Both batches are non-persistent (one MjData per thread: about
    3× faster here than one per simulation). Every derived field is bound before the first call:
    a batch copies out only the fields bound when a call runs (one bound later reads as zero).
    """

    def __init__(self, law: Law, insts: dict[str, np.ndarray], nthread: int = 0):
        _require_batch()
        self.law = law
        mj = _load(law.model)
        self.mj = mj
        self.site, self.body, links = _model_facts(mj)
        nsim = len(insts["q0"])
        self.insts = insts
        self.plant = mj_batch.Batch(mj, nsim, nthread)
        self.model = mj_batch.Batch(mj, nsim, nthread)
        _set_masses(self.plant, mj, links, insts["true_scale"])
        _set_masses(self.model, mj, links, insts["model_scale"])
        # dofs acting on the handle (mj_jac's ancestor chain)
        chain = np.zeros(mj.nv, bool)
        b = int(mj.body_weldid[self.body])
        i = int(mj.body_dofadr[b] + mj.body_dofnum[b] - 1) if mj.body_dofnum[b] else -1
        while i >= 0:
            chain[i] = True
            i = int(mj.dof_parentid[i])
        if np.any(mj.jnt_type < 2):
            raise ValueError("BatchPeer: free/ball joints are not supported")
        self.chain = chain.astype(float)
        self.root = int(mj.body_rootid[self.body])
        # sparse M (CSR lower triangle) -> dense index map
        r, c, a = [], [], []
        for row in range(mj.nv):
            for j in range(mj.M_rownnz[row]):
                adr = mj.M_rowadr[row] + j
                r.append(row)
                c.append(mj.M_colind[adr])
                a.append(adr)
        self.m_rows, self.m_cols, self.m_adr = (np.array(v) for v in (r, c, a))
        for f in ("cdof", "cdof_dot", "cvel", "subtree_com", "site_xpos", "site_xmat", "M",
                  "qfrc_bias"):
            self.model.bind(f)
        self.plant.bind("qacc")
        self.reset()

    def reset(self):
        self.plant.bind("qpos")[:] = self.insts["q0"]
        self.plant.bind("qvel")[:] = 0.0
        self.plant.bind("qfrc_applied")[:] = 0.0
        self.st = None
        self.qacc_prev = np.zeros_like(self.insts["q0"])

    def _dense_M(self, Msp):
        H = np.zeros((Msp.shape[0], self.mj.nv, self.mj.nv))
        vals = Msp[:, self.m_adr]
        H[:, self.m_rows, self.m_cols] = vals
        H[:, self.m_cols, self.m_rows] = vals
        return H

    def _jacobians(self, qvel):
        """J, J̇q̇ and the handle pose from the plant's bound com-frame quantities
        (mj_jac / mj_jacDot, vectorised)."""
        pl = self.model  # kinematics are mass-independent: the believed model's serve
        cdof = pl.bind("cdof")  # (B, nv, 6) rot:lin
        cdof_dot = pl.bind("cdof_dot")
        point = pl.bind("site_xpos")[:, self.site]
        R = pl.bind("site_xmat")[:, self.site].reshape(-1, 3, 3)
        com = pl.bind("subtree_com")[:, self.root]
        cvel = pl.bind("cvel")[:, self.body]
        offset = point - com
        pvel_lin = cvel[:, 3:] + np.cross(cvel[:, :3], offset)
        mask = self.chain[None, :, None]
        jr = cdof[..., :3] * mask  # (B, nv, 3)
        jp = (cdof[..., 3:] + np.cross(cdof[..., :3], offset[:, None])) * mask
        jdr = cdof_dot[..., :3] * mask
        jdp = (cdof_dot[..., 3:] + np.cross(cdof_dot[..., :3], offset[:, None])
               + np.cross(cdof[..., :3], pvel_lin[:, None])) * mask
        full = np.concatenate([jp, jr], -1)  # (B, nv, 6)
        full_dot = np.concatenate([jdp, jdr], -1)
        rows = self.law.rows
        J = _T(full[..., rows])
        Jdq = np.einsum("bvi,bv->bi", full_dot[..., rows], qvel)
        return J, Jdq, point, R

    def step(self):
        pl, mb = self.plant, self.model
        qpos = pl.bind("qpos").copy()
        qvel = pl.bind("qvel").copy()
        mb.bind("qpos")[:] = qpos
        mb.bind("qvel")[:] = qvel
        mb.forward(stage=mujoco.mjtStage.mjSTAGE_VEL)
        J, Jdq, point, R = self._jacobians(qvel)
        if self.st is None:
            self.R0 = R.copy()
        x = task_position(self.law, point, R, self.R0)
        H_hat = self._dense_M(mb.bind("M"))
        bias_hat = mb.bind("qfrc_bias")
        if self.st is None:
            self.st = LawState(self.law, x, _mv(J, qvel))
        tau, f_true = law_step(self.law, self.st, self.insts, qpos, qvel, self.qacc_prev, x, J,
                               Jdq, H_hat, bias_hat)
        pl.bind("qfrc_applied")[:] = tau + _mv(_T(J), f_true)
        pl.step()
        self.qacc_prev = pl.bind("qacc").copy()  # the step's q̈ (derived fields lag one substep)
        return qpos

    def run(self, n_steps: int, record: bool = False):
        """Returns (recorded q (n_steps, B, nv) or None, wall seconds)."""
        qs = np.zeros((n_steps, *self.insts["q0"].shape)) if record else None
        t0 = time.perf_counter()
        for k in range(n_steps):
            q = self.step()
            if record:
                qs[k] = q
        return qs, time.perf_counter() - t0


def run_batch_peer(law: Law, insts, n_steps: int, nthread: int = 0) -> dict[str, float]:
    """(d): controlled steps per second of :class:`BatchPeer` (set-up not counted)."""
    peer = BatchPeer(law, insts, nthread)
    _, wall = peer.run(n_steps)
    steps = len(insts["q0"]) * n_steps
    return {"steps_per_s": steps / wall, "steps": steps, "wall_s": wall,
            "nthread": peer.plant.nthread}


def run_batch_physics(model: str, insts, n_steps: int, nthread: int = 0) -> dict[str, float]:
    """(e): ``mujoco.batch`` stepping with no controller (one call of n_steps substeps)."""
    _require_batch()
    mj = _load(model)
    _, _, links = _model_facts(mj)
    nsim = len(insts["q0"])
    b = mj_batch.Batch(mj, nsim, nthread)
    _set_masses(b, mj, links, insts["true_scale"])
    b.bind("qpos")[:] = insts["q0"]
    b.bind("qvel")[:] = 0.0
    t0 = time.perf_counter()
    b.step(nstep=n_steps)
    wall = time.perf_counter() - t0
    return {"steps_per_s": nsim * n_steps / wall, "steps": nsim * n_steps, "wall_s": wall,
            "nthread": b.nthread}
