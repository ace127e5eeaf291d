"""Sensor Jacobians, Eq. 15–16: how each joint's velocity moves each sensor along its normal.

For the ``k`` sensors on link ``l`` the constant ``k × 6`` matrix ``J_cl`` (Eq. 16) maps the link's twist
(v, ω) expressed in the link frame to the sensors' velocities along their approach vectors; the link Jacobian
``J_ql`` (pinocchio, frame ``LOCAL``) maps q̇ to that twist. ``J = [J_cl J_ql]`` stacked over the links is the
``m × n`` matrix of Eq. 5.
"""

from __future__ import annotations

import numpy as np


def sensor_rows_in_link(position_in_link: np.ndarray, normal_in_link: np.ndarray) -> np.ndarray:
    """Eq. 16: ``(J_cl)_i = [a_i, p_i × a_i]``.

    Args:
        position_in_link: ``(k, 3)`` p_i [m].
        normal_in_link: ``(k, 3)`` approach vectors a_i (unit).

    Returns:
        ``(k, 6)`` J_cl: row i times the link twist (v [m/s], ω [rad/s]) in the link frame gives
        ż_i = a_i · (v + ω × p_i) [m/s].
    """
    return np.hstack([normal_in_link, np.cross(position_in_link, normal_in_link)])


class SensorJacobian:
    """The ``(m, n)`` sensor Jacobian of Eq. 5 built per link by Eq. 15.

    The constant ``J_cl`` matrices are computed once from the skin.
    """

    def __init__(self, skin):
        self.skin = skin
        self.rows_by_link = {
            link: (idx, sensor_rows_in_link(skin.position_in_link[idx], skin.normal_in_link[idx]))
            for link, idx in skin.indices_by_link.items()
        }

    def compute(self, robot, out: np.ndarray | None = None) -> np.ndarray:
        """Eq. 15: ``ż_cl = J_cl J_ql q̇`` for every link; returns J ``(m, n)`` [m/s per rad/s].

        ``robot`` must have been updated at the current configuration.
        """
        if out is None:
            out = np.empty((self.skin.count, robot.n))
        for link, (idx, jcl) in self.rows_by_link.items():
            out[idx] = jcl @ robot.link_jacobian_local(link)
        return out
