"""Sail attitude and the paper's four turnings (CC, CW, Up, Down; Fig. 3).

The attitude of a sail is a rotation matrix ``R`` whose columns are its body axes written
in the local orbital frame (ŝ radial, t̂ transverse, ĥ orbit normal; see
:mod:`envsim.physics`)::

    e1 = the CC–CW arm of the cross (in the sail plane)
    e2 = the Up–Down arm of the cross (in the sail plane)
    e3 = the sail normal n = e1 × e2

Seen from the sail's front, with the cross painted on its face::

                 Up  (+e2)
                  ▲
                  │
    CW  ◀─────────●─────────▶  CC      ● = e3, the normal, out of the page
                  │                        CC turns the face about e2, towards +e1
                  ▼                        Up turns the face about e1, towards +e2
                Down

* CC: rotate by +step about e2 (the Up–Down arrows stay fixed); the normal tilts to +e1.
* CW: the opposite of CC.
* Up: rotate about e1 (the CC–CW arrows stay fixed) so that the normal tilts to +e2.
* Down: the opposite of Up.

Default attitude: edge-on, θ = 90°, no force: e3 = t̂, e2 = ĥ (north), e1 = −ŝ. From there
CC turns the face counter-clockwise as seen from the north (+ĥ): the normal swings from t̂
towards the sun line, so θ goes 90° → −90° + k·step, i.e. negative: the sail slows
(the paper's Fig. 4, left, θ = −35.3°). CW does the opposite and speeds it up.

θ is the signed angle from ŝ to the sun-facing-away normal n̂, positive towards t̂; the
cone angle |θ| is the angle between the sunlight and the normal that enters eqs. (4)–(5).
The attitude is held in the local orbital frame between turnings (the sail's attitude
control keeps its setting relative to the sun line, which its sun sensor measures).
"""

from __future__ import annotations

import enum

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class Turning(enum.IntEnum):
    """The five choices a Sail Agent has each second (values match the ICD)."""

    NONE = 0
    CC = 1
    CW = 2
    UP = 3
    DOWN = 4


def attitude_from_theta(theta_rad: float, elevation_rad: float = 0.0) -> FloatArray:
    """The attitude matrix whose normal is at in-plane angle θ and out-of-plane elevation.

    θ is the angle of the normal turned away from the sun; the body's e3 (the face with
    the sun sensor) is the opposite, sun-side normal, except edge-on, where e3 = t̂.

    ``elevation_rad`` tilts the normal towards +ĥ. e2 stays as close to ĥ as the normal lets it.
    """
    ce, se = _cos_sin(elevation_rad)
    ct, st = _cos_sin(theta_rad)
    n = np.array([ct * ce, st * ce, se])
    if n[0] > 0.0:
        # The face that carries the sensors (e3) faces the sun, as it does after turning
        # there from edge-on: the sail's normal line is the same, so is the force.
        n = -n
    # e2: ĥ with its part along n removed; e1 = e2 × n completes the right-handed set.
    h = np.array([0.0, 0.0, 1.0])
    e2 = h - np.dot(h, n) * n
    e2 /= np.linalg.norm(e2)
    e1 = np.cross(e2, n)
    return np.column_stack([e1, e2, n])


def _cos_sin(angle_rad: float) -> tuple[float, float]:
    # cos(π/2) rounds to 6e-17, not 0: snap what is below any physical meaning (1e-15 rad)
    # so that "edge-on" is exactly edge-on and gives exactly no light force.
    c, s = float(np.cos(angle_rad)), float(np.sin(angle_rad))
    return (0.0 if abs(c) < _SNAP else c), (0.0 if abs(s) < _SNAP else s)


_SNAP = 1e-15
DEFAULT_ATTITUDE: FloatArray = attitude_from_theta(np.pi / 2)


def _rot_x(angle: float) -> FloatArray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(angle: float) -> FloatArray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def turn(attitude: FloatArray, turning: Turning | int, step_rad: float) -> FloatArray:
    """Apply one turning by ``step_rad`` about a body axis; returns the new attitude (3, 3).

    The result is re-orthonormalised so that thousands of turnings do not let it drift.
    """
    t = Turning(turning)
    if t is Turning.NONE:
        return attitude.copy()
    if t is Turning.CC:
        body = _rot_y(step_rad)
    elif t is Turning.CW:
        body = _rot_y(-step_rad)
    elif t is Turning.UP:
        body = _rot_x(-step_rad)
    else:
        body = _rot_x(step_rad)
    return orthonormalise(attitude @ body)


def orthonormalise(attitude: FloatArray) -> FloatArray:
    """Nearest proper rotation, keeping the normal (column 3) exact in direction."""
    n = attitude[:, 2] / np.linalg.norm(attitude[:, 2])
    e2 = attitude[:, 1] - np.dot(attitude[:, 1], n) * n
    e2 /= np.linalg.norm(e2)
    e1 = np.cross(e2, n)
    return np.column_stack([e1, e2, n])


def facing_normal(normal_local: FloatArray) -> FloatArray:
    """The normal turned away from the sun (n̂·ŝ ≥ 0), local frame, any leading shape."""
    n = np.asarray(normal_local, dtype=np.float64)
    sign = np.where(n[..., 0:1] < 0.0, -1.0, 1.0)
    return np.asarray(n * sign, dtype=np.float64)


def theta_rad(normal_local: FloatArray) -> FloatArray:
    """Signed in-plane θ (rad) of a normal given in the local frame: atan2(n̂_t, n̂_s).

    Edge-on (n_s = 0) gives ±90°. Out-of-plane tilt does not enter; see :func:`cone_angle_rad`.
    """
    n = facing_normal(normal_local)
    return np.asarray(np.arctan2(n[..., 1], n[..., 0]), dtype=np.float64)


def cone_angle_rad(normal_local: FloatArray) -> FloatArray:
    """Angle between sunlight and the sail normal (0 … π/2): the θ of eqs. (4)–(5)."""
    n = np.asarray(normal_local, dtype=np.float64)
    return np.asarray(np.arccos(np.clip(np.abs(n[..., 0]), 0.0, 1.0)), dtype=np.float64)
