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


def point_rows(kin, rows_in_link: np.ndarray, link_names: list[str], link_of: np.ndarray,
               points: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Eq. 15 for a chosen subset of points: ``(len(points), n)`` rows ``(J_cl)_i J_ql`` of the points ``points``
    (indices into ``rows_in_link`` ``(P, 6)``, Eq. 16's rows in their link frames; ``link_of`` ``(P,)`` their link
    as an index into ``link_names``) at the kinematic state ``kin`` — each point's velocity along its row's
    direction per joint velocity [m/s per rad/s], one product per link, links in ascending index (the edge
    guard's and the cell points' virtual sensors, beyond the paper). ``out``: a ``(len(points), n)`` array to
    write them into (a slice of the filter's row block), else a new one."""
    if out is None:
        out = np.empty((points.size, kin.robot.n))
    links = link_of[points]
    present = set(links.tolist())  # the links of these points (a handful: no np.unique per step)
    if len(present) == 1:  # one link: every point's row in one product, the same one as with a mask
        out[...] = rows_in_link[points] @ kin.link_jacobian_local(link_names[present.pop()])
        return out
    for li in sorted(present):
        sel = links == li
        out[sel] = rows_in_link[points[sel]] @ kin.link_jacobian_local(link_names[li])
    return out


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
        self._tangent_rows_by_link = None  # built on first use of compute_tangential

    def _tangent_rows(self) -> dict:
        if self._tangent_rows_by_link is None:
            n = self.skin.normal_in_link
            helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
            t1 = np.cross(n, helper)
            t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
            t2 = np.cross(n, t1)
            p = self.skin.position_in_link
            self._tangent_rows_by_link = {
                link: (idx, sensor_rows_in_link(p[idx], t1[idx]), sensor_rows_in_link(p[idx], t2[idx]))
                for link, idx in self.skin.indices_by_link.items()
            }
        return self._tangent_rows_by_link

    def compute_tangential(self, kin, out: np.ndarray | None = None) -> np.ndarray:
        """Eq. 15–16 with two unit tangents ``t_1, t_2 ⊥ a_i`` in place of the approach vector: ``(m, 2, n)``
        [m/s per rad/s], how each joint moves each sensor *along* its face (the motion Eq. 14 leaves free).
        Beyond the paper (used by the ``whap_edge_guard`` strategy).

        ``kin``: the :class:`~whap_console.core.kinematics.KinematicState` at the current configuration.
        """
        if out is None:
            out = np.empty((self.skin.count, 2, kin.robot.n))
        for link, (idx, rows1, rows2) in self._tangent_rows().items():
            jql = kin.link_jacobian_local(link)
            out[idx, 0] = rows1 @ jql
            out[idx, 1] = rows2 @ jql
        return out

    def compute(self, kin, out: np.ndarray | None = None) -> np.ndarray:
        """Eq. 15: ``ż_cl = J_cl J_ql q̇`` for every link; returns J ``(m, n)`` [m/s per rad/s].

        ``kin``: the :class:`~whap_console.core.kinematics.KinematicState` at the current configuration
        (its link Jacobians ``J_ql``, frame ``LOCAL``).
        """
        if out is None:
            out = np.empty((self.skin.count, kin.robot.n))
        for link, (idx, jcl) in self.rows_by_link.items():
            out[idx] = jcl @ kin.link_jacobian_local(link)
        return out
