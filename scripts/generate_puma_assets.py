#!/usr/bin/env python3
"""Generate the PUMA 560 assets: URDFs (6-DOF and on a linear rail), visual meshes and the WHAP sensor skin.

Everything here is derived from documented numbers; no third-party mesh is used.

Kinematics — Corke's standard DH table for the PUMA 560 (Robotics Toolbox ``Puma560``):

    ======  ========  =======  ======
    joint   d [m]     a [m]    α [°]
    ======  ========  =======  ======
    1       0.67183   0        +90
    2       0         0.4318   0
    3       0.15005   0.0203   −90
    4       0.4318    0        +90
    5       0         0        −90
    6       0         0        0
    ======  ========  =======  ======

URDF link ``link<i>`` has the frame of DH frame ``i−1`` rotated by ``θ_i`` about its z axis, so each joint's
origin is the constant part ``Tz(d_{i−1}) Tx(a_{i−1}) Rx(α_{i−1})`` of the previous DH transform and its axis is
local z. ``flange`` is DH frame 6; ``tool0`` is 56.25 mm further along z (the physical mounting face).

Body dimensions (approximate, from the published PUMA 560 outline):

* pedestal column Ø 0.20 m up to 0.54 m on a 0.40 × 0.40 m foot; trunk and shoulder housing;
* upper arm (link 2): a flat plate 0.72 × 0.30 × 0.135 m with semicircular ends (stadium), its outer face at
  0.335 m from the arm plane along the joint-2 axis;
* forearm (link 3): a tapered prism 0.51 m long, 0.15 → 0.10 m wide, 0.09 m thick, centred on the DH offset
  d3 = 0.15005 m;
* wrist housing, wrist cross and flange.

Sensor skin — 49 WHAP sensors (paper §3), two layouts on the same faces (the upper arm's large planar outer face;
the forearm's inner face down to the elbow end, the exposed part of its outer face, its front and back faces):

* ``puma560_skin.toml``, **the default**: the optimised layout
  (:func:`whap_console.core.skin_design.generate_optimised_puma_skin`, seed 0): the paper's counts, 27 on link 2
  and 22 on link 3, 50–120 mm apart, placed to minimise each face's covering radius (≤ 75 mm on every face),
  with the edge term on the upper arm (beyond the paper: its outline's points weigh 1.45 in the minimax objective,
  ``EDGE_WEIGHTS``, which pulls its outer sensors toward the long edges — edge distance 50 mm, covering radius
  71 mm; the forearm's faces keep the covering radius alone).
* ``puma560_skin_grid.toml``, **the first layout, kept for comparison** (:func:`build_skin`): a 9 × 3 grid at
  78 × 80 mm pitch on the upper arm, reaching to 50 mm from the rounded ends; on the forearm 10 on the inner
  face, 6 on the exposed part of the outer face, 3 on each of the front and back faces (which leaves points of
  those two faces 186 mm from the nearest sensor). It also marks the faces the optimised layout is designed on.

Each sensor is a 20 mm disc in a ring of 30 mm inner diameter and 4 mm width.

A dense what-if skin (``puma560_skin_dense.toml``, :func:`build_dense_skin`) covers the same faces on a 40 mm
grid — not the paper's, for the stress campaign and the coverage map.

Run ``python scripts/generate_puma_assets.py`` from the repository root; it rewrites ``assets/urdf/``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parent.parent
URDF_DIR = ROOT / "assets" / "urdf"
MESH_DIR = URDF_DIR / "meshes"

DH_D = (0.67183, 0.0, 0.15005, 0.4318, 0.0, 0.0)
DH_A = (0.0, 0.4318, 0.0203, 0.0, 0.0, 0.0)
DH_ALPHA = (math.pi / 2, 0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, 0.0)
# Joint limits [°] (lower, upper): roboticstoolbox-python 1.5.0 ``models.DH.Puma560`` (``qlim``) for q1, q2, q3, q5 and
# q6; q4 keeps Unimation's 532° wrist rotation (±266°, the same range as q6) — the toolbox gives q4 = [−110°, 170°],
# which this project does not adopt (see tests/test_puma_reference.py, where that one difference is asserted).
JOINT_LIMITS_DEG = ((-160.0, 160.0), (-45.0, 225.0), (-225.0, 45.0), (-266.0, 266.0), (-100.0, 100.0),
                    (-266.0, 266.0))
# approx. published PUMA 560 maximum joint speeds (82, 74, 122, 228, 241, 228 °/s)
JOINT_SPEED_RAD_S = (1.43, 1.29, 2.13, 3.98, 4.21, 3.98)
JOINT_EFFORT = (97.6, 186.4, 89.4, 24.2, 20.1, 21.3)
TOOL_OFFSET = 0.05625

# --- body dimensions [m] ---------------------------------------------------------------------
PEDESTAL_RADIUS = 0.10
PEDESTAL_TOP = 0.54
FOOT = (0.40, 0.40, 0.03)
UPPER_ARM_LENGTH = 0.72
UPPER_ARM_WIDTH = 0.30
UPPER_ARM_THICK = 0.135
UPPER_ARM_Z_IN = 0.20  # inner face along the joint-2 axis
UPPER_ARM_Z_OUT = UPPER_ARM_Z_IN + UPPER_ARM_THICK  # 0.335, outer (sensed) face
UPPER_ARM_CENTRE_X = DH_A[1] / 2
FOREARM_Y0, FOREARM_Y1 = -0.10, 0.41  # along the forearm (link-3 frame y), 0.51 m
FOREARM_W0, FOREARM_W1 = 0.15, 0.10  # width (link-3 x) at the elbow end / wrist end
FOREARM_THICK = 0.09
FOREARM_X = DH_A[2]
FOREARM_Z = DH_D[2]

SENSOR_DISC_DIAMETER = 0.020
SENSOR_RING_INNER_DIAMETER = 0.030
SENSOR_RING_WIDTH = 0.004


def _fmt(v) -> str:
    return " ".join(repr(float(x)) for x in v)


# --- meshes ----------------------------------------------------------------------------------
def _stadium_plate(length: float, width: float, thick: float, centre_x: float, z0: float) -> trimesh.Trimesh:
    r = width / 2
    straight = length - width
    body = trimesh.creation.box(extents=(straight, width, thick))
    ends = [trimesh.creation.cylinder(radius=r, height=thick, sections=48) for _ in range(2)]
    ends[0].apply_translation((-straight / 2, 0, 0))
    ends[1].apply_translation((straight / 2, 0, 0))
    m = trimesh.util.concatenate([body] + ends)
    m = trimesh.convex.convex_hull(m)
    m.apply_translation((centre_x, 0, z0 + thick / 2))
    return m


def forearm_vertices() -> np.ndarray:
    """``(8, 3)`` corners of the tapered forearm prism in the link-3 frame [m]."""
    pts = []
    for y, w in ((FOREARM_Y0, FOREARM_W0), (FOREARM_Y1, FOREARM_W1)):
        for sx in (-1, 1):
            for sz in (-1, 1):
                pts.append((FOREARM_X + sx * w / 2, y, FOREARM_Z + sz * FOREARM_THICK / 2))
    return np.array(pts)


def _cyl(radius, height, axis, centre, sections=40) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    axis = np.asarray(axis, float)
    if not np.allclose(axis, (0, 0, 1)):
        rot = trimesh.geometry.align_vectors((0, 0, 1), axis)
        m.apply_transform(rot)
    m.apply_translation(centre)
    return m


def build_meshes() -> dict[str, trimesh.Trimesh]:
    meshes = {}
    foot = trimesh.creation.box(extents=FOOT)
    foot.apply_translation((0, 0, FOOT[2] / 2))
    column = _cyl(PEDESTAL_RADIUS, PEDESTAL_TOP, (0, 0, 1), (0, 0, PEDESTAL_TOP / 2), 48)
    meshes["base"] = trimesh.util.concatenate([foot, column])
    # link 1 (frame: base frame rotated by q1): trunk + shoulder housing along the joint-2 axis (−y here)
    trunk = _cyl(0.095, DH_D[0] - PEDESTAL_TOP + 0.08, (0, 0, 1), (0, 0, (PEDESTAL_TOP + DH_D[0] + 0.08) / 2), 48)
    shoulder = _cyl(0.10, UPPER_ARM_Z_IN + 0.09, (0, 1, 0), (0, -(UPPER_ARM_Z_IN - 0.09) / 2, DH_D[0]), 48)
    meshes["link1"] = trimesh.util.concatenate([trunk, shoulder])
    meshes["link2"] = _stadium_plate(UPPER_ARM_LENGTH, UPPER_ARM_WIDTH, UPPER_ARM_THICK, UPPER_ARM_CENTRE_X,
                                     UPPER_ARM_Z_IN)
    fore = trimesh.convex.convex_hull(forearm_vertices())
    elbow = _cyl(0.07, UPPER_ARM_Z_IN - (FOREARM_Z - FOREARM_THICK / 2), (0, 0, 1),
                 (0, 0, (UPPER_ARM_Z_IN + FOREARM_Z - FOREARM_THICK / 2) / 2), 40)
    meshes["link3"] = trimesh.util.concatenate([fore, elbow])
    meshes["link3_collision"] = fore
    # link 4 (frame: DH frame 3 rotated by q4; z along the forearm): wrist housing collar
    meshes["link4"] = _cyl(0.045, 0.05, (0, 0, 1), (0, 0, DH_D[3] - 0.045), 32)
    # link 5 (frame at the wrist centre, z along the joint-5 axis): wrist cross
    meshes["link5"] = _cyl(0.04, 0.09, (0, 0, 1), (0, 0, 0), 32)
    # link 6 (frame at the wrist centre, z along the tool axis): flange
    meshes["link6"] = _cyl(0.032, TOOL_OFFSET, (0, 0, 1), (0, 0, TOOL_OFFSET / 2), 32)
    return meshes


# --- URDF ------------------------------------------------------------------------------------
_MATERIALS = {
    "cream": (0.86, 0.84, 0.76, 1.0),
    "grey": (0.35, 0.36, 0.38, 1.0),
    "dark": (0.18, 0.18, 0.2, 1.0),
}
_LINK_MATERIAL = {"base": "grey", "link1": "cream", "link2": "cream", "link3": "cream", "link4": "dark",
                  "link5": "dark", "link6": "grey"}


def _collision_xml(link: str) -> str:
    """Simple primitives for exact distance queries (the forearm is a convex tapered prism mesh)."""
    out = []

    def add(geom: str, xyz=(0, 0, 0), rpy=(0, 0, 0), name=None):
        nm = f' name="{name}"' if name else ""
        out.append(f'    <collision{nm}>\n      <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>\n'
                   f'      <geometry>{geom}</geometry>\n    </collision>')

    half = math.pi / 2
    if link == "base":
        add(f'<cylinder radius="{PEDESTAL_RADIUS}" length="{PEDESTAL_TOP}"/>', (0, 0, PEDESTAL_TOP / 2))
    elif link == "link1":
        h = DH_D[0] - PEDESTAL_TOP + 0.08
        add(f'<cylinder radius="0.095" length="{h:.6g}"/>', (0, 0, (PEDESTAL_TOP + DH_D[0] + 0.08) / 2))
        add(f'<cylinder radius="0.1" length="{UPPER_ARM_Z_IN + 0.09:.6g}"/>',
            (0, -(UPPER_ARM_Z_IN - 0.09) / 2, DH_D[0]), (half, 0, 0))
    elif link == "link2":
        straight = UPPER_ARM_LENGTH - UPPER_ARM_WIDTH
        zc = UPPER_ARM_Z_IN + UPPER_ARM_THICK / 2
        add(f'<box size="{_fmt((straight, UPPER_ARM_WIDTH, UPPER_ARM_THICK))}"/>', (UPPER_ARM_CENTRE_X, 0, zc))
        for s in (-1, 1):
            add(f'<cylinder radius="{UPPER_ARM_WIDTH / 2}" length="{UPPER_ARM_THICK}"/>',
                (UPPER_ARM_CENTRE_X + s * straight / 2, 0, zc))
    elif link == "link3":
        add('<mesh filename="meshes/link3_collision.stl"/>')
        h = UPPER_ARM_Z_IN - (FOREARM_Z - FOREARM_THICK / 2)
        add(f'<cylinder radius="0.07" length="{h:.6g}"/>', (0, 0, (UPPER_ARM_Z_IN + FOREARM_Z - FOREARM_THICK / 2) / 2))
    elif link == "link4":
        add('<cylinder radius="0.045" length="0.05"/>', (0, 0, DH_D[3] - 0.045))
    elif link == "link5":
        add('<cylinder radius="0.04" length="0.09"/>')
    elif link == "link6":
        add(f'<cylinder radius="0.032" length="{TOOL_OFFSET}"/>', (0, 0, TOOL_OFFSET / 2))
    return "\n".join(out)


def _link_xml(link: str) -> str:
    mat = _LINK_MATERIAL[link]
    return (f'  <link name="{link}">\n'
            f'    <visual>\n      <origin xyz="0 0 0" rpy="0 0 0"/>\n'
            f'      <geometry><mesh filename="meshes/{link}.stl"/></geometry>\n'
            f'      <material name="{mat}"/>\n    </visual>\n'
            f'{_collision_xml(link)}\n'
            f'    <inertial><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/>'
            f'</inertial>\n  </link>')


def build_urdf(rail: bool) -> str:
    name = "puma560_rail" if rail else "puma560"
    parts = [f'<?xml version="1.0"?>\n<!-- Generated by scripts/generate_puma_assets.py; do not edit. -->\n'
             f'<robot name="{name}">']
    for mat, rgba in _MATERIALS.items():
        parts.append(f'  <material name="{mat}"><color rgba="{_fmt(rgba)}"/></material>')
    parts.append('  <link name="world"/>')
    if rail:
        parts.append('  <link name="rail_carriage">\n    <visual><origin xyz="0 0 -0.02" rpy="0 0 0"/>'
                     '<geometry><box size="0.5 0.5 0.04"/></geometry><material name="dark"/></visual>\n'
                     '    <collision><origin xyz="0 0 -0.02" rpy="0 0 0"/><geometry><box size="0.5 0.5 0.04"/>'
                     '</geometry></collision>\n'
                     '    <inertial><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" '
                     'izz="0.01"/></inertial>\n  </link>')
        parts.append('  <joint name="rail" type="prismatic">\n    <parent link="world"/><child link="rail_carriage"/>\n'
                     '    <origin xyz="0 0 0.04" rpy="0 0 0"/><axis xyz="1 0 0"/>\n'
                     '    <limit lower="-1.0" upper="1.0" velocity="0.5" effort="500"/>\n  </joint>')
        parts.append('  <link name="rail_track">\n    <visual><origin xyz="0 0 0.01" rpy="0 0 0"/>'
                     '<geometry><box size="2.6 0.3 0.02"/></geometry><material name="grey"/></visual>\n  </link>')
        parts.append('  <joint name="rail_track_fixed" type="fixed"><parent link="world"/><child link="rail_track"/>'
                     '<origin xyz="0 0 0" rpy="0 0 0"/></joint>')
        base_parent = "rail_carriage"
    else:
        base_parent = "world"
    parts.append(_link_xml("base"))
    parts.append(f'  <joint name="base_fixed" type="fixed"><parent link="{base_parent}"/><child link="base"/>'
                 f'<origin xyz="0 0 0" rpy="0 0 0"/></joint>')
    parent = "base"
    for i in range(6):
        link = f"link{i + 1}"
        parts.append(_link_xml(link))
        if i == 0:
            xyz, rpy = (0, 0, 0), (0, 0, 0)
        else:
            xyz, rpy = (DH_A[i - 1], 0, DH_D[i - 1]), (DH_ALPHA[i - 1], 0, 0)
        lo, hi = (math.radians(v) for v in JOINT_LIMITS_DEG[i])
        parts.append(f'  <joint name="joint{i + 1}" type="revolute">\n    <parent link="{parent}"/>'
                     f'<child link="{link}"/>\n    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/><axis xyz="0 0 1"/>\n'
                     f'    <limit lower="{lo!r}" upper="{hi!r}" velocity="{JOINT_SPEED_RAD_S[i]}" '
                     f'effort="{JOINT_EFFORT[i]}"/>\n  </joint>')
        parent = link
    parts.append('  <link name="flange"/>')
    parts.append(f'  <joint name="flange_fixed" type="fixed"><parent link="link6"/><child link="flange"/>'
                 f'<origin xyz="{_fmt((DH_A[5], 0, DH_D[5]))}" rpy="{_fmt((DH_ALPHA[5], 0, 0))}"/></joint>')
    parts.append('  <link name="tool0"/>')
    parts.append(f'  <joint name="tool0_fixed" type="fixed"><parent link="flange"/><child link="tool0"/>'
                 f'<origin xyz="0 0 {TOOL_OFFSET}" rpy="0 0 0"/></joint>')
    parts.append("</robot>\n")
    return "\n".join(parts)


# --- sensor skin -----------------------------------------------------------------------------
def build_skin() -> list[dict]:
    """The first layout (``puma560_skin_grid.toml``), 49 sensors: ``name``, ``link``, ``position`` and outward
    ``normal`` in the link frame."""
    sensors = []
    # link 2: outer face z = UPPER_ARM_Z_OUT, 9 columns × 3 rows
    # columns span the whole face, 50 mm from each rounded end (faces' ends are where a swinging link leads)
    for col in range(9):
        x = UPPER_ARM_CENTRE_X + (col - 4) * 0.0775
        for row, y in enumerate((-0.08, 0.0, 0.08)):
            sensors.append(dict(name=f"L2_r{row}c{col}", link="link2", position=(x, y, UPPER_ARM_Z_OUT),
                                normal=(0.0, 0.0, 1.0)))
    z_in = FOREARM_Z - FOREARM_THICK / 2
    z_out = FOREARM_Z + FOREARM_THICK / 2
    # link 3 inner face (−z): 2 rows × 5, down to the elbow end
    for col, y in enumerate((-0.06, 0.04, 0.14, 0.24, 0.34)):
        for row, dx in enumerate((-0.032, 0.032)):
            sensors.append(dict(name=f"L3_in_r{row}c{col}", link="link3", position=(FOREARM_X + dx, y, z_in),
                                normal=(0.0, 0.0, -1.0)))
    # link 3 outer face (+z), only where the upper-arm plate does not cover it: 2 rows × 3
    for col, y in enumerate((0.19, 0.265, 0.34)):
        for row, dx in enumerate((-0.032, 0.032)):
            sensors.append(dict(name=f"L3_out_r{row}c{col}", link="link3", position=(FOREARM_X + dx, y, z_out),
                                normal=(0.0, 0.0, 1.0)))
    # link 3 front (+x) and back (−x) faces of the tapered prism: 3 each
    length = FOREARM_Y1 - FOREARM_Y0
    slope = (FOREARM_W0 - FOREARM_W1) / 2 / length  # half-width shrink per metre of y
    for side, sx in (("front", 1.0), ("back", -1.0)):
        n = np.array([sx, slope, 0.0])
        n /= np.linalg.norm(n)
        for col, y in enumerate((0.08, 0.19, 0.30)):
            half_w = FOREARM_W0 / 2 - slope * (y - FOREARM_Y0)
            sensors.append(dict(name=f"L3_{side}_c{col}", link="link3",
                                position=(FOREARM_X + sx * half_w, y, FOREARM_Z), normal=tuple(n)))
    return sensors


GRID_TITLE = ("The first WHAP sensor skin of the PUMA 560 (Feddema & Novak §3), a hand-placed grid, kept for "
              "comparison; the default is puma560_skin.toml.")

DENSE_PITCH = 0.040  # [m] centre-to-centre pitch of the dense skin (rings 38 mm across do not overlap)
EDGE_MARGIN = 0.020  # [m] a sensor's centre stays this far inside its face (the ring is 19 mm in radius)


def build_dense_skin() -> list[dict]:
    """The same faces as :func:`build_skin`, covered on a 40 mm square grid (covering radius 28 mm < d_min).

    Not the paper's skin: a what-if for the stress campaign and the coverage map — how many sensors a skin
    needs before every point of its faces is within d_min = 30 mm of a sensor centre.
    """
    sensors = []
    half_straight = (UPPER_ARM_LENGTH - UPPER_ARM_WIDTH) / 2
    r_end = UPPER_ARM_WIDTH / 2 - EDGE_MARGIN
    nx = int(round((half_straight + r_end) / DENSE_PITCH))
    ny = int(math.floor(r_end / DENSE_PITCH))
    for col in range(-nx, nx + 1):
        x = col * DENSE_PITCH
        for row in range(-ny, ny + 1):
            y = row * DENSE_PITCH
            beyond = max(abs(x) - half_straight, 0.0)
            if math.hypot(beyond, y) > r_end + 1e-9:
                continue  # outside the stadium face
            sensors.append(dict(name=f"L2_r{row + ny}c{col + nx}", link="link2",
                                position=(UPPER_ARM_CENTRE_X + x, y, UPPER_ARM_Z_OUT), normal=(0.0, 0.0, 1.0)))
    length = FOREARM_Y1 - FOREARM_Y0
    slope = (FOREARM_W0 - FOREARM_W1) / 2 / length

    def half_width(y: float) -> float:
        return FOREARM_W0 / 2 - slope * (y - FOREARM_Y0)

    z_in = FOREARM_Z - FOREARM_THICK / 2
    z_out = FOREARM_Z + FOREARM_THICK / 2
    ys = np.arange(FOREARM_Y0 + EDGE_MARGIN, FOREARM_Y1 - EDGE_MARGIN + 1e-9, DENSE_PITCH)
    for face, z, normal, y_from in (("in", z_in, (0.0, 0.0, -1.0), FOREARM_Y0), ("out", z_out, (0.0, 0.0, 1.0), 0.17)):
        for col, y in enumerate(v for v in ys if v >= y_from + EDGE_MARGIN - 1e-9):
            hw = half_width(y) - EDGE_MARGIN
            xs = np.arange(-hw, hw + 1e-9, DENSE_PITCH) if hw >= DENSE_PITCH / 2 else np.array([0.0])
            xs = xs + (hw - xs[-1]) / 2 if xs.size > 1 else xs  # centred across the face
            for row, dx in enumerate(xs):
                sensors.append(dict(name=f"L3_{face}_r{row}c{col}", link="link3",
                                    position=(FOREARM_X + float(dx), float(y), z), normal=normal))
    # the elbow housing covers the back face's elbow end (y < 0.06): its grid starts beyond it
    for side, sx, y_from in (("front", 1.0, FOREARM_Y0), ("back", -1.0, 0.06)):
        n = np.array([sx, slope, 0.0])
        n /= np.linalg.norm(n)
        for col, y in enumerate(v for v in ys if v >= y_from + EDGE_MARGIN - 1e-9):
            for row, dz in enumerate((-0.02, 0.02)):
                sensors.append(dict(name=f"L3_{side}_r{row}c{col}", link="link3",
                                    position=(FOREARM_X + sx * half_width(y), float(y), FOREARM_Z + dz),
                                    normal=tuple(n)))
    return sensors


def skin_toml(sensors: list[dict], title: str = "WHAP sensor skin of the PUMA 560 (Feddema & Novak §3).") -> str:
    lines = [
        f"# {title}",
        "# Generated by scripts/generate_puma_assets.py from the body dimensions documented there.",
        "# Each sensor: a unique name, its parent link (a URDF link name), the centre `position` [m] and the",
        "# outward unit `normal` (approach vector a_i of Eq. 16), both in the parent link's frame.",
        "",
        "[skin]",
        'robot = "puma560"',
        f"disc_diameter = {SENSOR_DISC_DIAMETER}      # [m] 20 mm disc",
        f"ring_inner_diameter = {SENSOR_RING_INNER_DIAMETER}  # [m] 30 mm i.d. ring",
        f"ring_width = {SENSOR_RING_WIDTH}         # [m] 4 mm wide",
        "",
    ]
    for s in sensors:
        lines += ["[[sensor]]", f'name = "{s["name"]}"', f'link = "{s["link"]}"',
                  "position = [" + ", ".join(f"{v:.6f}" for v in s["position"]) + "]",
                  "normal = [" + ", ".join(f"{v:.6f}" for v in s["normal"]) + "]", ""]
    return "\n".join(lines)


def main() -> None:
    MESH_DIR.mkdir(parents=True, exist_ok=True)
    for name, mesh in build_meshes().items():
        mesh.export(MESH_DIR / f"{name}.stl")
    (URDF_DIR / "puma560.urdf").write_text(build_urdf(rail=False))
    (URDF_DIR / "puma560_rail.urdf").write_text(build_urdf(rail=True))
    sensors = build_skin()
    assert len(sensors) == 49, len(sensors)
    (URDF_DIR / "puma560_skin_grid.toml").write_text(skin_toml(sensors, GRID_TITLE))
    dense = build_dense_skin()
    (URDF_DIR / "puma560_skin_dense.toml").write_text(skin_toml(
        dense, f"A dense what-if skin for the PUMA 560 ({len(dense)} sensors on a 40 mm grid; not the paper's 49)."))
    print(f"wrote {URDF_DIR} (first layout {len(sensors)} sensors; dense what-if skin {len(dense)} sensors)")
    # the default skin: the optimised layout on the first layout's faces (the paper's counts, the smallest
    # covering radius found)
    sys.path.insert(0, str(ROOT))
    from whap_console.core.skin_design import generate_optimised_puma_skin
    from whap_console.sim.scenes import fig6_sensors

    generate_optimised_puma_skin(URDF_DIR / "puma560_skin.toml", URDF_DIR / "puma560_skin_grid.toml", fig6_sensors)


if __name__ == "__main__":
    main()
