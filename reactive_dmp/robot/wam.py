"""Barrett WAM 7-DOF: standard DH table, joint limits, URDF generator and loader.

No package ships a WAM model, so it is built here from the published standard Denavit-Hartenberg
table (Barrett WAM user manual)::

    i   alpha_i   a_i (m)   d_i (m)   theta_i
    1   -pi/2     0         0         q1
    2   +pi/2     0         0         q2
    3   -pi/2     0.045     0.55      q3
    4   +pi/2    -0.045     0         q4
    5   -pi/2     0         0.3       q5
    6   +pi/2     0         0         q6
    7    0        0         0.06      q7

with ``T_{i-1,i} = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`` and DH frame 0 (the shoulder, where the
axes of joints 1 and 2 meet) ``WAM_BASE_HEIGHT`` = 0.346 m above the base's mounting plane. Frame 7
is the tool flange: the end-effector frame ``wam_ee`` (no hand or tool is modelled).

The URDF mirrors the table one to one: revolute joint ``wam_j{i}`` rotates about the z-axis of DH
frame ``i-1``; fixed joint ``wam_dh{i}`` carries the constant part ``Tz(d_i) Tx(a_i) Rx(alpha_i)`` to
DH frame ``i`` (link ``wam_frame{i}``). Links are simple shapes (boxes, cylinders, spheres), visual
and collision alike, sized roughly like the real arm; there are no meshes and no inertias (the model
is for kinematics only).

Joint limits (rad) are the manufacturer's position limits. The velocity limits (rad/s) are our
choice, the conservative values Barrett quotes for safe operation: 2.0 for the four large joints
(j1-j4) and 3.0 for the wrist (j5-j7).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "WAM_A",
    "WAM_ALPHA",
    "WAM_BASE_HEIGHT",
    "WAM_D",
    "WAM_EE_FRAME",
    "WAM_JOINT_NAMES",
    "WAM_Q_LOWER",
    "WAM_Q_UPPER",
    "WAM_URDF_PATH",
    "WAM_V_MAX",
    "dh_forward_kinematics",
    "generate_wam_urdf",
    "load_wam",
    "write_wam_urdf",
]

WAM_ALPHA = np.array([-np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, 0.0])
"""(7,) DH link twists alpha_i, rad."""
WAM_A = np.array([0.0, 0.0, 0.045, -0.045, 0.0, 0.0, 0.0])
"""(7,) DH link lengths a_i, m."""
WAM_D = np.array([0.0, 0.0, 0.55, 0.0, 0.3, 0.0, 0.06])
"""(7,) DH link offsets d_i, m."""
WAM_BASE_HEIGHT = 0.346
"""Height (m) of DH frame 0 (the shoulder) above the base's mounting plane."""

WAM_JOINT_NAMES = tuple(f"wam_j{i}" for i in range(1, 8))
WAM_Q_LOWER = np.array([-2.6, -2.0, -2.8, -0.9, -4.76, -1.6, -3.0])
"""(7,) lower joint position limits, rad."""
WAM_Q_UPPER = np.array([2.6, 2.0, 2.8, 3.1, 1.24, 1.6, 3.0])
"""(7,) upper joint position limits, rad."""
WAM_V_MAX = np.array([2.0, 2.0, 2.0, 2.0, 3.0, 3.0, 3.0])
"""(7,) joint velocity limits, rad/s (our conservative choice, see the module docstring)."""
WAM_EFFORT = np.array([60.0, 60.0, 45.0, 30.0, 10.0, 10.0, 2.0])  # Nm, nominal; unused by kinematics
WAM_EE_FRAME = "wam_ee"
WAM_URDF_PATH = Path(__file__).with_name("wam.urdf")
"""The shipped URDF, equal to ``generate_wam_urdf()`` (a test checks it)."""

# Link shapes, each in the frame of the link it belongs to: (kind, size, xyz, rpy, colour).
# kind "box" size (x, y, z); "cylinder" size (radius, length) along its own z; "sphere" (radius,).
_Shape = tuple[str, tuple[float, ...], tuple[float, float, float], tuple[float, float, float], str]
_HALF_PI = np.pi / 2
_LINK_SHAPES: dict[str, list[_Shape]] = {
    "wam_footprint": [("box", (0.22, 0.22, 0.24), (0.0, 0.0, 0.12), (0.0, 0.0, 0.0), "dark")],
    "wam_link1": [("cylinder", (0.1, 0.14), (0.0, 0.0, -0.07), (0.0, 0.0, 0.0), "light")],
    "wam_link2": [("sphere", (0.11,), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "light")],
    "wam_link3": [("cylinder", (0.06, 0.5), (0.0, 0.0, 0.3), (0.0, 0.0, 0.0), "light")],
    "wam_link4": [
        ("sphere", (0.065,), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "dark"),
        ("cylinder", (0.05, 0.045), (-0.0225, 0.0, 0.0), (0.0, _HALF_PI, 0.0), "dark"),
    ],
    "wam_link5": [("cylinder", (0.045, 0.26), (0.0, 0.0, 0.15), (0.0, 0.0, 0.0), "light")],
    "wam_link6": [("sphere", (0.055,), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "dark")],
    "wam_link7": [("cylinder", (0.04, 0.05), (0.0, 0.0, 0.035), (0.0, 0.0, 0.0), "light")],
}
_COLOURS = {"dark": "0.25 0.25 0.28 1", "light": "0.82 0.82 0.85 1"}


def _dh_matrix(theta: float, d: float, a: float, alpha: float) -> NDArray[np.float64]:
    """(4, 4) standard DH transform ``Rz(theta) Tz(d) Tx(a) Rx(alpha)``."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_forward_kinematics(q: ArrayLike, base_transform: ArrayLike | None = None) -> NDArray[np.float64]:
    """End-effector (tool flange, DH frame 7) pose from the DH table, pure numpy.

    Args:
        q: (7,) joint angles, rad.
        base_transform: (4, 4) pose of the base's mounting plane (the URDF root ``wam_footprint``)
            in the world frame; identity if ``None``.

    Returns:
        (4, 4) homogeneous transform to the world frame from the flange frame (m).
    """
    q = np.asarray(q, dtype=float)
    if q.shape != (7,):
        raise ValueError(f"q must have shape (7,), got {q.shape}")
    t = np.eye(4) if base_transform is None else np.asarray(base_transform, dtype=float).copy()
    t = t @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, WAM_BASE_HEIGHT], [0, 0, 0, 1]], dtype=float)
    for i in range(7):
        t = t @ _dh_matrix(q[i], WAM_D[i], WAM_A[i], WAM_ALPHA[i])
    return t


def _num(v: float) -> str:
    """Shortest exact text for a float (round-trips), without a negative zero."""
    v = float(v)
    if v == 0.0:
        return "0"
    return repr(v)


def _vec(v: ArrayLike) -> str:
    return " ".join(_num(x) for x in np.asarray(v, dtype=float))


def _geometry(kind: str, size: tuple[float, ...]) -> str:
    if kind == "box":
        return f'<box size="{_vec(size)}"/>'
    if kind == "cylinder":
        return f'<cylinder radius="{_num(size[0])}" length="{_num(size[1])}"/>'
    if kind == "sphere":
        return f'<sphere radius="{_num(size[0])}"/>'
    raise ValueError(f"unknown shape kind {kind!r}")


def _link(name: str) -> list[str]:
    shapes = _LINK_SHAPES.get(name, [])
    if not shapes:
        return [f'  <link name="{name}"/>']
    lines = [f'  <link name="{name}">']
    for kind, size, xyz, rpy, colour in shapes:
        origin = f'<origin xyz="{_vec(xyz)}" rpy="{_vec(rpy)}"/>'
        geom = _geometry(kind, size)
        lines += [
            "    <visual>",
            f"      {origin}",
            f"      <geometry>{geom}</geometry>",
            f'      <material name="wam_{colour}"><color rgba="{_COLOURS[colour]}"/></material>',
            "    </visual>",
            "    <collision>",
            f"      {origin}",
            f"      <geometry>{geom}</geometry>",
            "    </collision>",
        ]
    lines.append("  </link>")
    return lines


def _fixed(name: str, parent: str, child: str, xyz: ArrayLike, rpy: ArrayLike) -> list[str]:
    return [
        f'  <joint name="{name}" type="fixed">',
        f'    <parent link="{parent}"/>',
        f'    <child link="{child}"/>',
        f'    <origin xyz="{_vec(xyz)}" rpy="{_vec(rpy)}"/>',
        "  </joint>",
    ]


def generate_wam_urdf() -> str:
    """The WAM URDF as a string, generated from the DH table (deterministic output).

    Root link ``wam_footprint`` is the base's mounting plane; ``wam_base`` is DH frame 0 (0.346 m above
    it); ``wam_frame{i}`` is DH frame i; ``wam_ee`` coincides with DH frame 7 (the flange).
    """
    lines = [
        '<?xml version="1.0"?>',
        "<!-- Barrett WAM 7-DOF, generated by reactive_dmp.robot.wam.generate_wam_urdf from the standard",
        "     DH table. Do not edit by hand: regenerate with write_wam_urdf(). -->",
        '<robot name="barrett_wam">',
    ]
    lines += _link("wam_footprint")
    lines += _link("wam_base")
    lines += _fixed("wam_base_joint", "wam_footprint", "wam_base", (0.0, 0.0, WAM_BASE_HEIGHT), (0, 0, 0))
    parent = "wam_base"
    for i in range(7):
        link, frame = f"wam_link{i + 1}", f"wam_frame{i + 1}"
        lines += _link(link)
        lines += [
            f'  <joint name="{WAM_JOINT_NAMES[i]}" type="revolute">',
            f'    <parent link="{parent}"/>',
            f'    <child link="{link}"/>',
            '    <origin xyz="0 0 0" rpy="0 0 0"/>',
            '    <axis xyz="0 0 1"/>',
            f'    <limit lower="{_num(WAM_Q_LOWER[i])}" upper="{_num(WAM_Q_UPPER[i])}" '
            f'velocity="{_num(WAM_V_MAX[i])}" effort="{_num(WAM_EFFORT[i])}"/>',
            "  </joint>",
        ]
        lines += _link(frame)
        lines += _fixed(f"wam_dh{i + 1}", link, frame, (WAM_A[i], 0.0, WAM_D[i]), (WAM_ALPHA[i], 0.0, 0.0))
        parent = frame
    lines += _link(WAM_EE_FRAME)
    lines += _fixed("wam_ee_joint", parent, WAM_EE_FRAME, (0, 0, 0), (0, 0, 0))
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def write_wam_urdf(path: str | Path = WAM_URDF_PATH) -> Path:
    """Write ``generate_wam_urdf()`` to ``path`` (default: the shipped ``wam.urdf``); return the path."""
    path = Path(path)
    path.write_text(generate_wam_urdf(), encoding="utf-8")
    return path


def wam_urdf_string() -> str:
    """The shipped URDF's text, or freshly generated text if the file is missing from the install."""
    if WAM_URDF_PATH.is_file():
        return WAM_URDF_PATH.read_text(encoding="utf-8")
    return generate_wam_urdf()


def load_wam() -> tuple[pin.Model, pin.Data]:
    """Pinocchio model and data of the WAM, root (``wam_footprint``) at the world origin.

    Returns:
        ``(model, data)``: 7 revolute joints ``wam_j1..7`` (nq = nv = 7) with the limits above.
        Place the base elsewhere with ``RobotModel.wam(base_transform=...)``.
    """
    model = pin.buildModelFromXML(wam_urdf_string())
    return model, model.createData()
