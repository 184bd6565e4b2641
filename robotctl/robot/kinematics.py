"""Forward kinematics of the OP2 arms, hand tips, and the mirroring partner's view (X^ex).

Frames
------
*Body frame* of a robot (docs/hardware.md): x forward, y left, z up, origin midway between the
two shoulder pitch joints. All positions here are metres in the body frame unless a function
says otherwise.

Each arm is a chain of three revolute joints built from `ArmGeometry` (offsets are given for
the left arm; the right arm mirrors them, y -> -y), following the axis convention at the top
of robotctl/robot/config.py:

    body --T(shoulder_pitch)-- Rot(a_pitch, q_pitch)                       shoulder pitch joint
         --T(shoulder_roll)--- Rot(-x, mount) Rot(-x, q_roll)              shoulder roll joint
         --T(elbow)----------- Rot(a_elbow, q_elbow)                       elbow joint
         --T(0, 0, -hand_length)                                           hand tip

    a_pitch = a_elbow = +y (left arm), -y (right arm)
    mount   = -roll_mount_deg (left arm), +roll_mount_deg (right arm), about -x

T(v) is a translation by v expressed in the frame reached so far (so the elbow offset is in
the upper-arm frame, after the mount roll and the roll joint), and Rot(a, q) a right-handed
rotation by q about the unit axis a of the current frame. At q = 0 both upper arms hang
`roll_mount_deg` out from vertical and the forearm continues the upper-arm frame's -z.

With these axes the right arm at q is the exact mirror image (y -> -y) of the left arm at
-q, so *mirroring a posture* swaps the arms and negates every joint angle (the same thing
the OP2 framework does with encoder values, v -> 4096 - v). `mirror_posture` does that.

The partner's view (X^ex, docs/pvrnn.md)
----------------------------------------
In a dyad the partner stands facing the observer: its body frame is the observer's turned
180 degrees about z and moved `separation` metres along the observer's +x. A partner point
(a, b, c) in its own body frame is (separation - a, -b, c) in the observer's.

The observer sees the partner's hand tips projected orthographically onto its *frontal
plane* (the observer's y-z plane), as a camera looking along +x would:

    view x = -y_observer   (positive to the observer's right)
    view y =  z_observer   (positive up)

X^ex = (partner right hand view x, view y, partner left hand view x, view y), metres. Depth
is dropped, so X^ex does not depend on `separation`.

For training, X^ex is what a partner that *mirrors* the robot would show: the partner's
posture is mirror_posture(q) (its left arm does what the robot's right arm does, as a
mirror image would). The partner's left hand then appears exactly where the robot's own
right hand is in the frontal plane, so X^ex(q) = (-y, z of the robot's own left hand tip,
-y, z of its own right hand tip). `mirrored_partner_view` computes it through the full
chain (mirror, FK, partner-to-observer transform, projection); the test checks the identity.
"""

from __future__ import annotations

import math

import numpy as np

from robotctl.robot.config import JOINT_NAMES, ArmGeometry

SIDES = ("r", "l")
# Index of each joint in a posture vector (the order of robotctl.robot.config.JOINT_NAMES).
_IDX = {n: i for i, n in enumerate(JOINT_NAMES)}
# The four X^ex dimensions, in order.
XEX_NAMES = ("partner_r_hand_x", "partner_r_hand_y", "partner_l_hand_x", "partner_l_hand_y")


def _as_postures(q) -> tuple[np.ndarray, bool]:
    """(N, 6) float64 postures from (6,) or (N, 6) input; remembers whether it was single."""
    a = np.asarray(q, dtype=np.float64)
    single = a.ndim == 1
    a = np.atleast_2d(a)
    if a.ndim != 2 or a.shape[1] != len(JOINT_NAMES):
        raise ValueError(
            f"posture must have shape (6,) or (N, 6) in the order {JOINT_NAMES}, got {a.shape}"
        )
    return a, single


def _rot(axis: str, sign: float, angle: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations by `angle` (N,) about sign * (unit x or y)."""
    c, s = np.cos(angle), sign * np.sin(angle)
    r = np.zeros(angle.shape + (3, 3))
    if axis == "x":
        r[:, 0, 0] = 1.0
        r[:, 1, 1], r[:, 1, 2], r[:, 2, 1], r[:, 2, 2] = c, -s, s, c
    elif axis == "y":
        r[:, 1, 1] = 1.0
        r[:, 0, 0], r[:, 0, 2], r[:, 2, 0], r[:, 2, 2] = c, s, -s, c
    else:
        raise ValueError(axis)
    return r


def arm_points(q, geometry: ArmGeometry | None = None, side: str = "r") -> dict[str, np.ndarray]:
    """Body-frame positions (N, 3) (or (3,) for one posture) of one arm's joints and hand tip:
    {"shoulder_pitch", "shoulder_roll", "elbow", "hand"}, in chain order."""
    g = geometry or ArmGeometry()
    if side not in SIDES:
        raise ValueError(f"side must be 'r' or 'l', got {side!r}")
    qs, single = _as_postures(q)
    n = len(qs)
    m = np.array([1.0, -1.0, 1.0]) if side == "r" else np.ones(3)  # right arm mirrors y
    ysign = -1.0 if side == "r" else 1.0  # pitch/elbow axis: -y right, +y left
    mount = math.radians(g.roll_mount_deg) * (1.0 if side == "r" else -1.0)

    pos = np.zeros((n, 3))
    rot = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    out = {}

    def advance(offset) -> None:
        nonlocal pos
        pos = pos + rot @ (np.asarray(offset, dtype=np.float64) * m)

    advance(g.shoulder_pitch)
    out["shoulder_pitch"] = pos
    rot = rot @ _rot("y", ysign, qs[:, _IDX[f"{side}_shoulder_pitch"]])
    advance(g.shoulder_roll)
    out["shoulder_roll"] = pos
    rot = rot @ _rot("x", -1.0, mount + qs[:, _IDX[f"{side}_shoulder_roll"]])
    advance(g.elbow)
    out["elbow"] = pos
    rot = rot @ _rot("y", ysign, qs[:, _IDX[f"{side}_elbow"]])
    advance((0.0, 0.0, -g.hand_length))
    out["hand"] = pos
    if single:
        out = {k: v[0] for k, v in out.items()}
    return out


def hand_tips(q, geometry: ArmGeometry | None = None) -> np.ndarray:
    """Body-frame hand-tip positions, shape (N, 2, 3) ([right, left]) or (2, 3) for one posture."""
    r = arm_points(q, geometry, "r")["hand"]
    l = arm_points(q, geometry, "l")["hand"]
    return np.stack([r, l], axis=-2)


def mirror_posture(q) -> np.ndarray:
    """The mirror-image posture: arms swapped, every joint angle negated (see module doc)."""
    qs, single = _as_postures(q)
    out = np.empty_like(qs)
    for name, i in _IDX.items():
        other = ("l" if name[0] == "r" else "r") + name[1:]
        out[:, _IDX[other]] = -qs[:, i]
    return out[0] if single else out


def partner_to_observer(points, separation: float = 0.6) -> np.ndarray:
    """Partner body-frame points (..., 3) into the body frame of the observer it faces."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([separation - p[..., 0], -p[..., 1], p[..., 2]], axis=-1)


def frontal_view(points) -> np.ndarray:
    """Observer body-frame points (..., 3) -> frontal-plane (view x, view y) (..., 2)."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([-p[..., 1], p[..., 2]], axis=-1)


def partner_view(
    q_partner, geometry: ArmGeometry | None = None, separation: float = 0.6
) -> np.ndarray:
    """X^ex an observer sees of a facing partner in posture q_partner: (N, 4) or (4,)."""
    tips = hand_tips(q_partner, geometry)  # (..., 2, 3): partner's right, left
    view = frontal_view(partner_to_observer(tips, separation))
    return view.reshape(view.shape[:-2] + (4,))


def mirrored_partner_view(q, geometry: ArmGeometry | None = None) -> np.ndarray:
    """X^ex in training (docs/pvrnn.md): the view of a partner mirroring q, (N, 4) or (4,)."""
    return partner_view(mirror_posture(q), geometry)


def body_to_world(points, base_pos, base_quat) -> np.ndarray:
    """Body-frame points (..., 3) to world, given the base pose (xyz, quaternion x, y, z, w)."""
    x, y, z, w = (float(v) for v in base_quat)
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    return np.asarray(points, dtype=np.float64) @ r.T + np.asarray(base_pos, dtype=np.float64)
