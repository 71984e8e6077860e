"""Group metrics of a swarm from true positions and velocities: pure numpy, vectorised.

A *group* is a connected component of the graph that links two sails closer than
``link_m`` (single linkage: a chain of sails each within ``link_m`` of the next is one
group). For N sails at positions ``pos_m`` (N, 3), or a whole run (T, N, 3):

* ``n_groups`` — number of groups (a lone sail is a group of one);
* ``largest_share`` — the largest group's share of all sails (0 … 1);
* ``largest_radius_m`` — RMS distance of the largest group's sails to its centroid;
* ``largest_speed_m_s`` — RMS speed of its sails relative to its mean velocity (a group
  that is flying apart is not a group for long);
* ``nn_min_m`` / ``nn_mean_m`` — the smallest and the mean nearest-neighbour distance;
* ``in_contact`` — pairs closer than ``collision_m`` now.

Collisions are events: :class:`CollisionCounter` counts a pair once when it comes closer
than ``collision_m``, and again only after it has been farther apart. Time to aggregate is
the first time the largest group holds ≥ 95 % of the sails (:func:`time_to_aggregate`).
Ties in "largest" are broken by the lowest group label (the lowest sail index in it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from hil import ConfigError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

AGGREGATED_SHARE = 0.95


def pair_distances_m(pos_m: FloatArray) -> FloatArray:
    """Distances between every pair, (..., N, N), with +inf on the diagonal."""
    p = np.asarray(pos_m, dtype=np.float64)
    if p.ndim < 2 or p.shape[-1] != 3:
        raise ConfigError(f"pos_m has shape {p.shape}; expected (N, 3) or (T, N, 3)")
    # Differences, not |a|² + |b|² − 2a·b: heliocentric positions are ~1.5e11 m and the
    # expansion would lose every metre.
    d = np.linalg.norm(p[..., :, None, :] - p[..., None, :, :], axis=-1)
    n = p.shape[-2]
    d[..., np.arange(n), np.arange(n)] = np.inf
    return d


def group_labels(pos_m: FloatArray, link_m: float) -> IntArray:
    """Each sail's group label (the lowest sail index in its group), shape (..., N)."""
    if not link_m > 0.0:
        raise ConfigError(f"link_m = {link_m!r}: expected a positive distance in metres")
    d = pair_distances_m(pos_m)
    n = d.shape[-1]
    adj = d < link_m
    labels = np.broadcast_to(np.arange(n), d.shape[:-1]).copy()
    # Min-label propagation; it converges in at most (longest shortest path) rounds ≤ N.
    for _ in range(n):
        nxt = np.minimum(labels, np.where(adj, labels[..., None, :], n).min(axis=-1))
        if np.array_equal(nxt, labels):
            break
        labels = nxt
    return np.asarray(labels, dtype=np.int64)


@dataclass(frozen=True)
class GroupMetrics:
    """The metrics of one instant, or arrays of them over a run (see the module doc)."""

    n_groups: IntArray
    largest_share: FloatArray
    largest_radius_m: FloatArray
    largest_speed_m_s: FloatArray
    nn_min_m: FloatArray
    nn_mean_m: FloatArray
    in_contact: IntArray


def group_metrics(pos_m: FloatArray, link_m: float, collision_m: float,
                  vel_m_s: FloatArray | None = None) -> GroupMetrics:
    """The metrics of one configuration (N, 3) or of many at once (T, N, 3).

    Returns arrays shaped like the leading axes (0-d for one configuration).
    """
    if not collision_m > 0.0:
        raise ConfigError(f"collision_m = {collision_m!r}: expected a positive distance")
    p = np.asarray(pos_m, dtype=np.float64)
    if p.shape[-2] < 2:
        raise ConfigError(f"{p.shape[-2]} sail(s): group metrics need at least 2")
    v = np.zeros_like(p) if vel_m_s is None else np.asarray(vel_m_s, dtype=np.float64)
    if v.shape != p.shape:
        raise ConfigError(f"vel_m_s has shape {v.shape}; expected {p.shape}, like pos_m")
    n = p.shape[-2]
    d = pair_distances_m(p)
    labels = group_labels(p, link_m)
    onehot = labels[..., None] == np.arange(n)  # (..., sail, label)
    sizes = onehot.sum(axis=-2)  # (..., label)
    biggest = np.argmax(sizes, axis=-1)  # first maximum: the lowest label
    members = np.take_along_axis(onehot, biggest[..., None, None], axis=-1)[..., 0]
    count = members.sum(axis=-1)
    w = members[..., None].astype(np.float64)
    # Centroids relative to the first sail, so the big heliocentric offset cancels first.
    rel_p = p - p[..., :1, :]
    centroid = (rel_p * w).sum(axis=-2) / count[..., None]
    radius = np.sqrt((((rel_p - centroid[..., None, :]) ** 2).sum(axis=-1) * members)
                     .sum(axis=-1) / count)
    rel_v = v - v[..., :1, :]
    mean_v = (rel_v * w).sum(axis=-2) / count[..., None]
    speed = np.sqrt((((rel_v - mean_v[..., None, :]) ** 2).sum(axis=-1) * members)
                    .sum(axis=-1) / count)
    nn = d.min(axis=-1)
    iu = np.triu_indices(n, 1)
    contact = (d[..., iu[0], iu[1]] < collision_m).sum(axis=-1)
    return GroupMetrics(
        n_groups=np.asarray((sizes > 0).sum(axis=-1), dtype=np.int64),
        largest_share=np.asarray(count / n, dtype=np.float64),
        largest_radius_m=np.asarray(radius, dtype=np.float64),
        largest_speed_m_s=np.asarray(speed, dtype=np.float64),
        nn_min_m=np.asarray(nn.min(axis=-1), dtype=np.float64),
        nn_mean_m=np.asarray(nn.mean(axis=-1), dtype=np.float64),
        in_contact=np.asarray(contact, dtype=np.int64),
    )


class CollisionCounter:
    """Counts collision events over a run: a pair closer than ``collision_m`` counts once,
    and again only after it has been at least ``collision_m`` apart in between."""

    def __init__(self, n_sails: int, collision_m: float) -> None:
        if not collision_m > 0.0:
            raise ConfigError(f"collision_m = {collision_m!r}: expected a positive distance")
        self.collision_m = collision_m
        self._iu = np.triu_indices(n_sails, 1)
        self._touching = np.zeros(len(self._iu[0]), dtype=bool)
        self.events = 0
        self.pairs: set[tuple[int, int]] = set()

    def update(self, pos_m: FloatArray) -> int:
        """Feed one instant's positions (N, 3); returns the new events it began."""
        d = pair_distances_m(pos_m)[self._iu]
        touching = d < self.collision_m
        new = touching & ~self._touching
        self._touching = touching
        k = int(new.sum())
        if k:
            self.events += k
            for a, b in zip(self._iu[0][new], self._iu[1][new], strict=True):
                self.pairs.add((int(a), int(b)))
        return k


def time_to_aggregate(times_ns: IntArray, largest_share: FloatArray,
                      share: float = AGGREGATED_SHARE) -> int | None:
    """The first time (ns) at which ``largest_share`` ≥ ``share``, or None if never."""
    t = np.asarray(times_ns)
    s = np.asarray(largest_share, dtype=np.float64)
    if t.shape != s.shape:
        raise ConfigError(f"times_ns {t.shape} and largest_share {s.shape} must match")
    hit = np.flatnonzero(s >= share - 1e-12)
    return int(t[hit[0]]) if hit.size else None
