"""The OP2 upper body (and the master controller) as URDF, from the simulator's robot description.

Built from hil_sim/robots/*.toml (hil_sim/robot.py), never from robotctl's robot configs: the
world is the physical robot. The chain (the one ROBOTIS documents, see the description files):

    torso --[x_shoulder_pitch: T(shoulder_pitch), axis from the description]--> x_shoulder
          --[x_shoulder_roll: T(shoulder_roll), mount Rot(-x, +-mount), axis ...]--> x_upper_arm
          --[x_elbow: T(elbow), axis ...]--> x_forearm
          --[fixed: T(0, 0, -hand_length)]--> x_hand   (the hand tip)

Offsets are the left arm's; the right arm mirrors y, and its mount roll is the mirror image
(+mount about -x on the right, -mount on the left). URDF puts a child link's frame at its
joint, so each link frame here is the frame reached after that joint's rotation; a joint's
limits are its mechanical stops.
"""

from __future__ import annotations

import math

from hil_sim.robot import RobotDescription

SIDES = ("r", "l")
LINKS = ("torso",) + tuple(
    f"{s}_{n}" for s in SIDES for n in ("shoulder", "upper_arm", "forearm", "hand")
)
HAND_TIP_MASS = 0.001  # a marker link at the hand tip


def _v(x) -> str:
    return " ".join(f"{float(c):.9g}" for c in x)


def _box_inertia(m: float, sx: float, sy: float, sz: float) -> tuple[float, float, float]:
    return (
        m * (sy * sy + sz * sz) / 12.0,
        m * (sx * sx + sz * sz) / 12.0,
        m * (sx * sx + sy * sy) / 12.0,
    )


def _link(name, mass, com, size, extra=(0.0, 0.0, 0.0), colour="0.6 0.6 0.65 1", shape_at=None):
    """A box link centred at `com`; `extra` adds reflected rotor inertia about link axes.

    The rotor term is added like a disc's (J about its axis, J/2 about the other two), so the
    tensor stays physical (Ixx + Iyy >= Izz ...) and PyBullet does not zero it.
    """
    ixx, iyy, izz = _box_inertia(mass, *size)
    j = max(extra)
    half = tuple(0.5 * j if e == 0 else e for e in extra) if j > 0 else extra
    ixx, iyy, izz = ixx + half[0], iyy + half[1], izz + half[2]
    at = com if shape_at is None else shape_at
    return f"""
  <link name="{name}">
    <inertial><origin xyz="{_v(com)}"/><mass value="{mass:.9g}"/>
      <inertia ixx="{ixx:.9g}" iyy="{iyy:.9g}" izz="{izz:.9g}" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual><origin xyz="{_v(at)}"/><geometry><box size="{_v(size)}"/></geometry>
      <material name="m_{name}"><color rgba="{colour}"/></material></visual>
    <collision><origin xyz="{_v(at)}"/><geometry><box size="{_v(size)}"/></geometry></collision>
  </link>"""


def _joint(name, parent, child, xyz, axis, lo=None, hi=None, rpy=(0.0, 0.0, 0.0)) -> str:
    if lo is None:
        return f"""
  <joint name="{name}" type="fixed"><parent link="{parent}"/><child link="{child}"/>
    <origin xyz="{_v(xyz)}" rpy="{_v(rpy)}"/></joint>"""
    return f"""
  <joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>
    <origin xyz="{_v(xyz)}" rpy="{_v(rpy)}"/><axis xyz="{_v(axis)}"/>
    <limit lower="{lo:.9g}" upper="{hi:.9g}" effort="10" velocity="20"/></joint>"""


def robot_urdf(desc: RobotDescription, reflected_inertia: float) -> str:
    """URDF text of one robot: torso + two 3-joint arms + hand tips, from its description.

    `reflected_inertia` is the rotor's inertia at the servo's shaft (kg*m^2); at the joint it
    is that times the gear ratio squared.
    """
    g = desc.geometry
    mount = math.radians(g.roll_mount_deg)
    parts = [f'<?xml version="1.0"?>\n<robot name="{desc.name}">']
    # The torso's inertial frame is its link frame: PyBullet reports a base's pose at its
    # centre of mass, and robot_base() must be the body frame between the shoulders. (The
    # base is fixed, so where its mass sits does not matter.)
    parts.append(
        _link("torso", g.torso_mass, (0, 0, 0), (0.08, 0.09, 0.14), shape_at=(0, 0, -0.07))
    )
    for s in SIDES:
        m = -1.0 if s == "r" else 1.0  # mirror y on the right arm

        def joint(name: str, parent: str, child: str, xyz, rpy=(0.0, 0.0, 0.0), s=s) -> str:
            j = desc.joint(f"{s}_{name}")
            return _joint(f"{s}_{name}", parent, child, xyz, j.axis, j.min, j.max, rpy=rpy)

        def rotor(name: str, s=s) -> tuple[float, float, float]:
            """The rotor's inertia about the joint's axis, in the moving link's frame."""
            j = desc.joint(f"{s}_{name}")
            jr = reflected_inertia * j.gear_ratio**2
            return tuple(abs(a) * jr for a in j.axis)

        sp = (g.shoulder_pitch[0], m * g.shoulder_pitch[1], g.shoulder_pitch[2])
        sr = (g.shoulder_roll[0], m * g.shoulder_roll[1], g.shoulder_roll[2])
        el = (g.elbow[0], m * g.elbow[1], g.elbow[2])
        ua_len = math.sqrt(sum(c * c for c in el))
        # Rotation about -x by +mount (right) / -mount (left) == rpy roll of -mount / +mount.
        roll_rpy = (-mount if s == "r" else mount, 0.0, 0.0)
        parts.append(
            _link(
                f"{s}_shoulder",
                g.bracket_mass,
                tuple(c / 2 for c in sr),
                (0.03, 0.03, 0.03),
                extra=rotor("shoulder_pitch"),
            )
        )
        parts.append(joint("shoulder_pitch", "torso", f"{s}_shoulder", sp))
        parts.append(
            _link(
                f"{s}_upper_arm",
                g.upper_arm_mass,
                tuple(c / 2 for c in el),
                (0.03, 0.03, max(ua_len, 0.01)),
                extra=rotor("shoulder_roll"),
            )
        )
        parts.append(joint("shoulder_roll", f"{s}_shoulder", f"{s}_upper_arm", sr, rpy=roll_rpy))
        parts.append(
            _link(
                f"{s}_forearm",
                g.forearm_mass,
                (0.0, 0.0, -g.hand_length / 2),
                (0.025, 0.025, g.hand_length),
                extra=rotor("elbow"),
            )
        )
        parts.append(joint("elbow", f"{s}_upper_arm", f"{s}_forearm", el))
        parts.append(
            _link(f"{s}_hand", HAND_TIP_MASS, (0, 0, 0), (0.01, 0.01, 0.01), colour="0.9 0.5 0.1 1")
        )
        parts.append(
            _joint(f"{s}_hand_tip", f"{s}_forearm", f"{s}_hand", (0.0, 0.0, -g.hand_length), None)
        )
    parts.append("\n</robot>\n")
    return "".join(parts)
