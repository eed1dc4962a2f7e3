"""Frames at the MAVLink boundary: the platform's ENU world / FLU body <-> MAVLink's NED / FRD.

Converted once, where a message is decoded or encoded (workers.flight.driver, virtual_drone):

    (x, y, z)_ned = (y, x, -z)_enu          world vectors (position, velocity)
    (x, y, z)_frd = (x, -y, -z)_flu          body vectors (body rates p, q, r)
    q_ned_from_frd = q_ned_from_enu * q_enu_from_flu * q_flu_from_frd

The platform's quaternions are ``xyzw``; MAVLink writes ``w, x, y, z`` (``q`` fields of
ATTITUDE_QUATERNION, ODOMETRY, SET_ATTITUDE_TARGET). Plain numpy, no torch.
"""

from __future__ import annotations

import numpy as np

_S = np.sqrt(0.5)
Q_NED_FROM_ENU_XYZW = np.array([_S, _S, 0.0, 0.0])  # a half turn about (1, 1, 0) / sqrt(2)
Q_FLU_FROM_FRD_XYZW = np.array([1.0, 0.0, 0.0, 0.0])  # a half turn about x
_SWAP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # ENU <-> NED (its own inverse)
_FLIP = np.array([1.0, -1.0, -1.0])  # FLU <-> FRD (its own inverse)


def quat_multiply_xyzw(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of [..., 4] xyzw quaternions."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.ndim == 1 and b.ndim == 1:  # one message's quaternion (the flight loop): Python floats, 10x faster
        ax, ay, az, aw = a.tolist()
        bx, by, bz, bw = b.tolist()
        return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                         aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], -1)


def quat_conjugate_xyzw(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, dtype=float) * np.array([-1.0, -1.0, -1.0, 1.0])


def enu_to_ned(v_enu: np.ndarray) -> np.ndarray:
    """World vectors [..., 3] ENU -> NED."""
    return np.asarray(v_enu, dtype=float) @ _SWAP.T


def ned_to_enu(v_ned: np.ndarray) -> np.ndarray:
    """World vectors [..., 3] NED -> ENU (the same swap: it is its own inverse)."""
    return np.asarray(v_ned, dtype=float) @ _SWAP.T


def flu_to_frd(v_flu: np.ndarray) -> np.ndarray:
    """Body vectors [..., 3] (rates, forces) FLU -> FRD."""
    return np.asarray(v_flu, dtype=float) * _FLIP


def frd_to_flu(v_frd: np.ndarray) -> np.ndarray:
    return np.asarray(v_frd, dtype=float) * _FLIP


def q_ned_frd_from_enu_flu(q_enu_from_flu_xyzw: np.ndarray) -> np.ndarray:
    """world_from_body attitude: ENU/FLU (xyzw) -> NED/FRD (xyzw), sign-normalised (w >= 0)."""
    q = quat_multiply_xyzw(quat_multiply_xyzw(Q_NED_FROM_ENU_XYZW, q_enu_from_flu_xyzw), Q_FLU_FROM_FRD_XYZW)
    return _positive(q)


def q_enu_flu_from_ned_frd(q_ned_from_frd_xyzw: np.ndarray) -> np.ndarray:
    """world_from_body attitude: NED/FRD (xyzw) -> ENU/FLU (xyzw); the inverse of the above."""
    q = quat_multiply_xyzw(quat_multiply_xyzw(quat_conjugate_xyzw(Q_NED_FROM_ENU_XYZW), q_ned_from_frd_xyzw),
                           quat_conjugate_xyzw(Q_FLU_FROM_FRD_XYZW))
    return _positive(q)


def _positive(q: np.ndarray) -> np.ndarray:
    if q.ndim == 1:
        norm = float(np.sqrt(q @ q))
        return q / (-norm if q[3] < 0 else norm)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def xyzw_to_wxyz(q: np.ndarray) -> list[float]:
    """A MAVLink ``q`` field (w, x, y, z) from an xyzw quaternion."""
    x, y, z, w = (float(c) for c in q)
    return [w, x, y, z]


def wxyz_to_xyzw(q: object) -> np.ndarray:
    w, x, y, z = (float(c) for c in q)  # type: ignore[union-attr]
    return np.array([x, y, z, w])


def rotate_xyzw(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v [3] rotated by the unit quaternion q (xyzw): the world vector of a body vector."""
    qv = np.concatenate([np.asarray(v, dtype=float), [0.0]])
    return quat_multiply_xyzw(quat_multiply_xyzw(q, qv), quat_conjugate_xyzw(q))[:3]


def euler_frd_rpy(q_ned_from_frd_xyzw: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad) of a NED/FRD attitude, as MAVLink's ATTITUDE message reports them."""
    x, y, z, w = (float(c) for c in q_ned_from_frd_xyzw)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return float(roll), float(pitch), float(yaw)
