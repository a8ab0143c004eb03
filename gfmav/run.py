"""What a run is: the time series of every state, observer, output and force of a mission.

The offline simulator, the live runtime and the recording reader all produce a
:class:`RunData`; metrics, figures and reports take nothing else, so an offline run and a
live one are handled by the same code.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["RunData", "LEADER_MEASURED", "VERTICAL"]

VERTICAL = "vertical_slots"
"""Key of :attr:`RunData.extra`: True when the followers flew altitude slots
(:mod:`gfmav.core.vertical`); their distances are then taken in three dimensions, with
:attr:`RunData.follower_alt_m`."""
LEADER_MEASURED = "leader_y_measured"
"""Key of :attr:`RunData.extra`: (T, N, p) where the leader vehicles were in a live run (the
leaders' ``y0`` is their reference, which the followers track)."""


@dataclass(eq=False)
class RunData:
    """Time series of one run. ``T`` samples, ``M`` followers, ``N`` leaders.

    Follower states of different sizes are stored padded to ``n_max`` with NaN.
    Positions are in the mission frame: ``[north, east]`` metres, altitude up from the origin.
    """

    mission: str
    """Mission name."""
    source: str
    """``simulate``, ``run`` or ``demo``."""
    safety: bool
    """Law (21) (True) or law (5) (False)."""
    follower_ids: list[str]
    leader_ids: list[str]
    follower_group: list[str]
    """Group id of each follower."""
    leader_group: list[str]
    """Group id of each leader."""
    t: np.ndarray
    """(T,) mission time, s."""
    y: np.ndarray
    """(T, M, p) follower outputs (horizontal position)."""
    h_y: np.ndarray
    """(T, M, p) output formation offsets ``C0 h_i``."""
    x0: np.ndarray
    """(T, N, n0) leader states."""
    y0: np.ndarray
    """(T, N, p) leader outputs."""
    eta: np.ndarray
    """(T, M, n0) leader-observer states ``η̂_i``."""
    x: np.ndarray
    """(T, M, n_max) follower states (NaN-padded)."""
    xhat: np.ndarray
    """(T, M, n_max) state-observer states ``x̂_i`` (NaN-padded)."""
    u: np.ndarray
    """(T, M, m_max) control inputs as computed by the law (before any bound)."""
    F: np.ndarray
    """(T, M, p) potential-field force sums ``F_i``."""
    follower_alt_m: np.ndarray
    """(T, M) follower altitudes."""
    leader_alt_m: np.ndarray
    """(T, N) leader altitudes."""
    pairs: np.ndarray
    """(P, 2) follower index pairs that carry potential fields."""
    D_CA_min: float
    D_CM_max: float
    wall_time_s: float = 0.0
    extra: dict = field(default_factory=dict)
    """Free-form run information (loop statistics, solver figures, ...), JSON-serialisable."""

    @property
    def M(self) -> int:
        return len(self.follower_ids)

    def leader_index(self) -> np.ndarray:
        """For every follower, the index of its group's leader."""
        return np.array([self.leader_group.index(g) for g in self.follower_group])

    def tracking_error(self) -> np.ndarray:
        """(T, M) ``‖y_i − h_yi − y_0g‖`` (Eq. 3)."""
        return np.linalg.norm(self.y - self.h_y - self.y0[:, self.leader_index()], axis=2)

    def leader_observer_error(self) -> np.ndarray:
        """(T, M) ``‖η̂_i − x_0g‖``."""
        return np.linalg.norm(self.eta - self.x0[:, self.leader_index()], axis=2)

    def state_observer_error(self) -> np.ndarray:
        """(T, M) ``‖x̂_i − x_i‖``."""
        diff = self.xhat - self.x
        known = ~np.isnan(diff)
        sq = np.where(known, diff, 0.0) ** 2
        return np.where(known.any(axis=2), np.sqrt(sq.sum(axis=2)), np.nan)

    def pair_distances(self) -> np.ndarray:
        """(T, P) distances of the safety pairs."""
        return np.concatenate([D for _, D in self.pair_distance_chunks()], axis=1) \
            if len(self.pairs) else np.zeros((len(self.t), 0))

    def pair_distance_chunks(self, pairs: np.ndarray | None = None, values: int = 1 << 22):
        """``(start, D)`` for consecutive blocks of ``pairs`` (default: the safety pairs),
        ``D`` (T, block) their distances, each block at most about ``values`` numbers: the
        distances of a large swarm without holding all of them at once."""
        pairs = self.pairs if pairs is None else np.asarray(pairs, dtype=int).reshape(-1, 2)
        block = max(1, values // max(1, len(self.t)))
        coords = [np.ascontiguousarray(self.y[:, :, c]) for c in range(self.y.shape[2])]
        if self.extra.get(VERTICAL):
            coords.append(np.ascontiguousarray(self.follower_alt_m, dtype=float))
        for s in range(0, len(pairs), block):
            I, J = pairs[s:s + block, 0], pairs[s:s + block, 1]
            sq = sum((np.take(c, I, axis=1) - np.take(c, J, axis=1)) ** 2 for c in coords)
            yield s, np.sqrt(sq)

    def group_pairs(self, group: str) -> np.ndarray:
        """(K, 2) indices of every same-group follower pair of ``group``."""
        idx = np.array([k for k, g in enumerate(self.follower_group) if g == group], dtype=int)
        a, b = np.triu_indices(len(idx), 1)
        return np.stack([idx[a], idx[b]], axis=1).reshape(-1, 2)

    def groups(self) -> list[str]:
        return list(dict.fromkeys(self.leader_group))
