"""The PyBullet world: two OP2 upper bodies facing each other and the master controller.

Joints are torque-controlled by the firmware emulation. PyBullet's default velocity motors
are not used as controllers: each joint's motor is kept at target velocity 0 with a small
maximum force equal to the gearbox's Coulomb friction (PyBullet's standard, implicit and
therefore stable way to model dry friction); a blocked joint raises that force to a brake
that no servo can overcome.
"""

from __future__ import annotations

import math
import os
import tempfile

import numpy as np
import pybullet as pb

from hil_sim.config import SimConfig
from hil_sim.model import LINKS, robot_urdf
from robotctl.errors import ConfigError
from robotctl.robot.config import JOINT_NAMES

BRAKE_TORQUE_NM = 1000.0  # a blocked joint: far beyond the 2.5 N*m a servo can apply


class World:
    def __init__(self, cfg: SimConfig, gui: bool = False):
        self.cfg = cfg
        if gui and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            # PyBullet's GUI would exit the whole process without a display.
            raise ConfigError("gui: no display (DISPLAY is unset): run headless or under xvfb-run")
        self.client = pb.connect(pb.GUI if gui else pb.DIRECT)
        c = self.client
        pb.setGravity(0, 0, -cfg.gravity, physicsClientId=c)
        pb.setTimeStep(cfg.dt, physicsClientId=c)
        # One solver pass per step is enough for a fixed-base chain without contacts; it is
        # a large share of the step's CPU time.
        pb.setPhysicsEngineParameter(numSolverIterations=10, physicsClientId=c)
        self.bodies: dict[str, int] = {}
        self.joint_index: dict[str, dict[str, int]] = {}
        self.link_index: dict[str, dict[str, int]] = {}
        self._indices: dict[str, list[int]] = {}
        self._friction = cfg.motor.friction_nm
        self.blocked: dict[str, str | None] = {}
        tmp = tempfile.mkdtemp(prefix="hil_sim_urdf_")
        n_op2 = 0
        for rc in cfg.robots:  # robot descriptions (hil_sim/robot.py)
            if rc.kind == "master":
                pos, yaw = cfg.master_position, 0.0
            else:
                # op2 #1 at -sep/2 facing +x, op2 #2 at +sep/2 facing -x (yaw 180 deg).
                pos = ((-0.5 if n_op2 == 0 else 0.5) * cfg.separation_m, 0.0, cfg.height_m)
                yaw = 0.0 if n_op2 == 0 else math.pi
                n_op2 += 1
            path = os.path.join(tmp, f"{rc.name}.urdf")
            with open(path, "w") as f:
                f.write(robot_urdf(rc, cfg.motor.reflected_inertia))
            body = pb.loadURDF(
                path,
                basePosition=pos,
                baseOrientation=pb.getQuaternionFromEuler((0, 0, yaw)),
                useFixedBase=True,
                # Keep our inertias (with the reflected rotor inertia); by default PyBullet
                # recomputes them from the collision boxes.
                flags=pb.URDF_USE_INERTIA_FROM_FILE,
                physicsClientId=c,
            )
            os.unlink(path)
            self.bodies[rc.name] = body
            joints, links = {}, {"torso": -1}
            for i in range(pb.getNumJoints(body, physicsClientId=c)):
                info = pb.getJointInfo(body, i, physicsClientId=c)
                joints[info[1].decode()] = i
                links[info[12].decode()] = i
            assert set(LINKS) == set(links), links
            self.joint_index[rc.name] = {n: joints[n] for n in JOINT_NAMES}
            self.link_index[rc.name] = links
            idx = [joints[n] for n in JOINT_NAMES]
            self._indices[rc.name] = idx
            for i in idx:
                pb.changeDynamics(
                    body,
                    i,
                    jointDamping=cfg.motor.damping,
                    linearDamping=0.0,
                    angularDamping=0.0,
                    physicsClientId=c,
                )
            self.blocked[rc.name] = None
            self._set_friction(rc.name)
        os.rmdir(tmp)
        # Joint state for every joint of every robot, in robot order then JOINT_NAMES order.
        self.names = cfg.names
        n = len(JOINT_NAMES) * len(self.names)
        self.q = np.zeros(n)
        self.qd = np.zeros(n)
        self._hand: dict[str, tuple[np.ndarray, float, float]] = {}
        self.read_state()

    def joint_inertia(self) -> np.ndarray:
        """Each joint's effective inertia (kg*m^2, same layout as q) at the present pose.

        1 / (M^-1)_ii: the inertia joint i feels when the other joints are free to move too,
        the smallest of the possible values, so damping computed against it never
        over-corrects (see hil_sim/motor.py).
        """
        k = len(JOINT_NAMES)
        out = np.empty(k * len(self.names))
        for r, name in enumerate(self.names):
            body, idx = self.bodies[name], self._indices[name]
            movable = sorted(idx)  # PyBullet's degrees of freedom, by joint index
            qa = dict(zip(idx, self.q[r * k : (r + 1) * k], strict=True))
            m = np.array(
                pb.calculateMassMatrix(
                    body, [float(qa[i]) for i in movable], physicsClientId=self.client
                )
            )
            diag = 1.0 / np.diag(np.linalg.inv(m))
            for j, i in enumerate(idx):
                out[r * k + j] = diag[movable.index(i)]
        return out

    # -- per step -------------------------------------------------------------------------
    def read_state(self) -> None:
        k = len(JOINT_NAMES)
        for r, name in enumerate(self.names):
            st = pb.getJointStates(
                self.bodies[name], self._indices[name], physicsClientId=self.client
            )
            for j, s in enumerate(st):
                self.q[r * k + j] = s[0]
                self.qd[r * k + j] = s[1]

    def apply_and_step(self, tau: np.ndarray) -> None:
        """Apply joint torques (N*m, same layout as q) for one step, then step physics."""
        k = len(JOINT_NAMES)
        for r, name in enumerate(self.names):
            t = tau[r * k : (r + 1) * k]
            if name in self._hand:
                t = t + self._hand_torque(name, r)
            pb.setJointMotorControlArray(
                self.bodies[name],
                self._indices[name],
                pb.TORQUE_CONTROL,
                forces=t.tolist(),
                physicsClientId=self.client,
            )
        pb.stepSimulation(physicsClientId=self.client)
        self.read_state()

    # -- operator's hand, brakes ------------------------------------------------------------
    def set_hand(self, robot: str, targets: dict[str, float] | None, kp: float, kd: float) -> None:
        """An operator's hand: PD toward targets plus the arm's weight (a hand carries it)."""
        if not targets:
            self._hand.pop(robot, None)
            return
        k = len(JOINT_NAMES)
        r = self.names.index(robot)
        cur = self._hand.get(robot)
        tgt = cur[0].copy() if cur else self.q[r * k : (r + 1) * k].copy()
        for n, v in targets.items():
            if n not in JOINT_NAMES:
                raise ValueError(f"hand: unknown joint {n!r} (expected one of {JOINT_NAMES})")
            if not math.isfinite(v):
                raise ValueError(f"hand: target for {n} must be finite, got {v!r}")
            tgt[JOINT_NAMES.index(n)] = float(v)
        self._hand[robot] = (tgt, kp, kd)

    def _hand_torque(self, name: str, r: int) -> np.ndarray:
        tgt, kp, kd = self._hand[name]
        k = len(JOINT_NAMES)
        q = self.q[r * k : (r + 1) * k]
        qd = self.qd[r * k : (r + 1) * k]
        body = self.bodies[name]
        # Gravity torques of all movable joints (PyBullet orders them by joint index).
        nj = pb.getNumJoints(body, physicsClientId=self.client)
        qa = [0.0] * nj
        movable = [i for i in range(nj) if i in self._indices[name]]
        for j, i in enumerate(self._indices[name]):
            qa[i] = q[j]
        qm = [qa[i] for i in movable]
        g = pb.calculateInverseDynamics(
            body, qm, [0.0] * len(qm), [0.0] * len(qm), physicsClientId=self.client
        )
        gmap = dict(zip(movable, g, strict=True))
        grav = np.array([gmap[i] for i in self._indices[name]])
        return grav + kp * (tgt - q) - kd * qd

    def set_blocked(self, robot: str, joint: str | None) -> None:
        self.blocked[robot] = joint
        self._set_friction(robot)

    def _set_friction(self, robot: str) -> None:
        body = self.bodies[robot]
        for n, i in zip(JOINT_NAMES, self._indices[robot], strict=True):
            force = BRAKE_TORQUE_NM if self.blocked[robot] == n else self._friction
            pb.setJointMotorControl2(
                body,
                i,
                pb.VELOCITY_CONTROL,
                targetVelocity=0.0,
                force=force,
                physicsClientId=self.client,
            )

    # -- queries -------------------------------------------------------------------------
    def joint_positions(self, robot: str) -> dict[str, float]:
        k = len(JOINT_NAMES)
        r = self.names.index(robot)
        return {n: float(self.q[r * k + j]) for j, n in enumerate(JOINT_NAMES)}

    def link_position(self, robot: str, link: str) -> tuple[float, float, float]:
        links = self.link_index[robot]
        if link not in links:
            raise ValueError(f"robot {robot!r} has no link {link!r} (links: {', '.join(LINKS)})")
        body = self.bodies[robot]
        if links[link] == -1:
            return tuple(pb.getBasePositionAndOrientation(body, physicsClientId=self.client)[0])
        st = pb.getLinkState(
            body, links[link], computeForwardKinematics=True, physicsClientId=self.client
        )
        return tuple(float(v) for v in st[4])  # URDF link frame, not the centre of mass

    def robot_base(self, robot: str):
        pos, quat = pb.getBasePositionAndOrientation(
            self.bodies[robot], physicsClientId=self.client
        )
        return tuple(pos), tuple(quat)

    def close(self) -> None:
        if self.client is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None
