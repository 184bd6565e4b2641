"""The parent-side handle of the simulator, which runs in its own process.

The physics loop must not share a GIL with the controller or test that drives the ports, so
Simulator starts `python -m hil_sim.server` as a child (a fresh interpreter: unlike
multiprocessing's spawn it never re-imports the caller's __main__) and talks to it over a
socketpair with multiprocessing's Connection framing: each method is one request/response.
stop() (also on __exit__, and at interpreter exit) ends the child by PID; the child also
dies with its parent (PR_SET_PDEATHSIG: with the *thread* that started it, so start it from
a thread that lives as long as the simulator should) and on EOF of the socket. The child has
a session of its own, so that its priority holds against other sessions' processes (see
server.raise_priority); a terminal's Ctrl-C therefore reaches only the parent, which can
still talk to the robots through the simulator while it shuts down, then stops it.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import socket
import subprocess
import threading
import weakref
from multiprocessing.connection import Connection
from pathlib import Path

from hil_sim.config import SimConfig
from robotctl.errors import RobotctlError
from robotctl.procs import python_module

START_TIMEOUT_S = 60.0
CALL_TIMEOUT_S = 120.0


class SimError(RobotctlError):
    """The simulator failed to start, died, or refused a request."""


_LIVE: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _stop_all() -> None:
    for sim in list(_LIVE):
        sim.stop()


class Simulator:
    def __init__(self, cfg: SimConfig | None = None, stepped: bool = False, gui: bool = False):
        self.cfg = cfg or SimConfig.default()
        self.stepped = stepped
        self.gui = gui
        self._proc = None
        self._conn = None
        self._lock = threading.Lock()
        self.ports: dict[str, str] = {}

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> Simulator:
        if self._proc is not None:
            raise SimError("simulator already started")
        ours, theirs = socket.socketpair()
        self._proc = python_module(
            "hil_sim.server",
            str(theirs.fileno()),
            pass_fds=[theirs.fileno()],
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # its own scheduling group: see server.raise_priority
        )
        theirs.close()
        self._conn = conn = Connection(ours.detach())
        _LIVE.add(self)
        conn.send((self.cfg, self.stepped, self.gui))
        if not conn.poll(START_TIMEOUT_S):
            self.stop()
            raise SimError(f"simulator did not start within {START_TIMEOUT_S:.0f} s")
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            code = self._proc.poll()
            self.stop()
            raise SimError(f"simulator process died during start-up (exit code {code})") from None
        if msg[0] != "ready":
            self.stop()
            raise SimError(f"simulator failed to start: {msg[1]}")
        self.ports = dict(msg[1])
        return self

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def stop(self) -> None:
        proc, conn = self._proc, self._conn
        if proc is None:
            return
        self._proc = self._conn = None
        try:
            if proc.poll() is None and conn is not None:
                with self._lock:
                    conn.send(("stop", {}))
                    if conn.poll(5.0):
                        conn.recv()
        except (OSError, EOFError):
            pass
        for end in (None, proc.terminate, proc.kill):  # by PID: polite, SIGTERM, SIGKILL
            if end is not None and proc.poll() is None:
                end()
            try:
                proc.wait(5.0)
                break
            except subprocess.TimeoutExpired:
                continue
        if conn is not None:
            conn.close()
        _LIVE.discard(self)

    def __enter__(self) -> Simulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def __del__(self):
        with contextlib.suppress(Exception):
            self.stop()

    # -- requests -------------------------------------------------------------------------
    def _call(self, method: str, **kw):
        if self._conn is None:
            raise SimError(f"{method}: the simulator is not running (call start())")
        with self._lock:
            try:
                self._conn.send((method, kw))
                if not self._conn.poll(CALL_TIMEOUT_S):
                    raise SimError(f"{method}: no answer from the simulator in {CALL_TIMEOUT_S} s")
                msg = self._conn.recv()
            except (EOFError, OSError) as e:
                raise SimError(f"{method}: the simulator process is gone ({e})") from None
        if msg[0] == "ok":
            return msg[1]
        _, kind, text = msg
        if kind in ("ValueError", "KeyError", "ConfigError"):
            raise ValueError(f"{method}: {text}")
        raise SimError(f"{method}: {kind}: {text}")

    def step(self, n: int = 1) -> float:
        """Stepped mode: advance n physics steps (1/physics_hz each); returns sim time (s)."""
        return self._call("step", n=n)

    def time(self) -> float:
        return self._call("time")

    def joint_positions(self, robot: str) -> dict[str, float]:
        return self._call("joint_positions", robot=robot)

    def link_position(self, robot: str, link: str) -> tuple[float, float, float]:
        return tuple(self._call("link_position", robot=robot, link=link))

    def robot_base(self, robot: str):
        pos, quat = self._call("robot_base", robot=robot)
        return tuple(pos), tuple(quat)

    def set_fault(self, robot: str, **faults) -> dict:
        """Set faults on a robot's port (others kept); see hil_sim.config.FaultSpec."""
        return self._call("set_fault", robot=robot, **faults)

    def clear_faults(self, robot: str) -> dict:
        return self._call("clear_faults", robot=robot)

    def hand(self, robot: str, targets: dict[str, float] | None, kp=None, kd=None) -> None:
        """An operator's hand pushes joints toward targets (rad); None/{} lets go."""
        kw = {"targets": dict(targets) if targets else None}
        if kp is not None:
            kw["kp"] = float(kp)
        if kd is not None:
            kw["kd"] = float(kd)
        self._call("hand", robot=robot, **kw)

    def stats(self) -> dict:
        return self._call("stats")

    def write_ports_file(self, path: str | Path | None = None) -> Path:
        """Write the ports file `robotctl sim` writes, so `sim:NAME` port specs resolve."""
        import json

        from robotctl.ports import sim_ports_file

        if self._proc is None:
            raise SimError("write_ports_file: the simulator is not running")
        p = Path(path) if path is not None else sim_ports_file()
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.name + f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"pid": self._proc.pid, "ports": self.ports}, indent=1))
        os.replace(tmp, p)
        return p

    def servo_state(self, robot: str) -> dict:
        return self._call("servo_state", robot=robot)
