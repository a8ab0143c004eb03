"""Followers stacked block-diagonally, so that the law and the observers are evaluated for
every follower at once (arrays over agents, no Python loop per agent).

Heterogeneous followers have different ``n_i`` and ``m_i``: their states are concatenated
into one vector with per-follower slices, and every per-follower matrix becomes one
block-diagonal matrix (dense for small swarms, CSR beyond :data:`SPARSE_ABOVE` rows).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from gfmav.core.design import Design, measurement_matrix

__all__ = ["Stack", "stack", "SPARSE_ABOVE"]

SPARSE_ABOVE = 200
"""Stacked dimension from which block-diagonal matrices are stored sparse."""


@dataclass(frozen=True, eq=False)
class Stack:
    """Block-diagonal matrices of all followers, in the order of ``Design.followers``."""

    M: int
    n0: int
    p: int
    x_slices: tuple[slice, ...]
    u_slices: tuple[slice, ...]
    A: object
    B: object
    C: object
    K1: object
    """The law's feedback of the observer state (:attr:`FollowerGains.K1_observer`)."""
    K2: object
    K3Ct: object
    L0: object
    R: object
    group: np.ndarray
    A_obs: object = None
    """The own-state observers' models (:attr:`FollowerGains.observer_model`): ``A``, ``B``,
    ``C`` where no follower estimates a disturbance."""
    B_obs: object = None
    C_obs: object = None
    C_meas: object = None
    """What each own-state observer measures of its vehicle's state
    (:func:`gfmav.core.design.measurement_matrix`)."""
    xhat_slices: tuple[slice, ...] = ()
    """Where each follower's ``x̂`` is in the stacked observer state (its ``d̂`` follows it)."""
    nxo: int = 0
    """Size of the stacked observer state."""

    @property
    def nx(self) -> int:
        return self.x_slices[-1].stop

    @property
    def nu(self) -> int:
        return self.u_slices[-1].stop


def _blockdiag(blocks: list[np.ndarray], sparse: bool):
    if sparse:
        return sp.block_diag(blocks, format="csr")
    rows = sum(b.shape[0] for b in blocks)
    cols = sum(b.shape[1] for b in blocks)
    out = np.zeros((rows, cols))
    r = c = 0
    for b in blocks:
        out[r:r + b.shape[0], c:c + b.shape[1]] = b
        r += b.shape[0]
        c += b.shape[1]
    return out


def _slices(sizes: list[int]) -> tuple[slice, ...]:
    ends = np.cumsum(sizes)
    return tuple(slice(int(e - s), int(e)) for s, e in zip(sizes, ends, strict=True))


def stack(d: Design, sparse: bool | None = None) -> Stack:
    """Stack the followers of a design."""
    fs = d.followers
    nx = sum(f.model.n for f in fs)
    if sparse is None:
        sparse = nx > SPARSE_ABOVE
    bd = lambda blocks: _blockdiag(blocks, sparse)  # noqa: E731
    obs = [f.observer_model for f in fs]
    o_slices = _slices([o.n for o in obs])
    return Stack(
        M=len(fs), n0=d.A0.shape[0], p=d.C0.shape[0],
        x_slices=_slices([f.model.n for f in fs]),
        u_slices=_slices([f.model.m for f in fs]),
        A=bd([f.model.A for f in fs]), B=bd([f.model.B for f in fs]),
        C=bd([f.model.C for f in fs]), K1=bd([f.K1_observer for f in fs]),
        K2=bd([f.K2 for f in fs]),
        K3Ct=bd([f.K3 @ f.model.C.T for f in fs]), L0=bd([f.L0 for f in fs]),
        R=bd([f.R for f in fs]), group=np.asarray(d.topology.group),
        A_obs=bd([o.A for o in obs]), B_obs=bd([o.B for o in obs]), C_obs=bd([o.C for o in obs]),
        C_meas=bd([measurement_matrix(f) for f in fs]),
        xhat_slices=tuple(slice(sl.start, sl.start + f.model.n)
                          for sl, f in zip(o_slices, fs, strict=True)),
        nxo=o_slices[-1].stop,
    )
