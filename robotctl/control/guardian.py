"""Torque off when the controller's process dies without doing it: SIGKILL, the OOM killer, a
crash in native code. A process cannot run code after those, and Protocol 1.0 servos (MX-28)
have no bus watchdog of their own, so a killed controller would leave the arms holding their
last goal with torque on for as long as they have power.

The guardian is a small separate process that each Controller starts before it touches a bus.
Its stdin is a pipe whose write end only the controller holds:

    controller                                   guardian (python -m robotctl.control.guardian)
    start():  spawn, send the robots ----------> armed: blocks reading stdin
    stop():   torque off, close buses,
              write DONE, close ---------------> DONE then EOF: exit 0, nothing done
    (killed)  the kernel closes its fds -------> EOF without DONE: the owner is gone. Wait for
                                                 each port's lock to be released (the same
                                                 kernel cleanup), open the bus, torque off
                                                 (power cut via the sub-controller if that
                                                 fails: safety.torque_off), report, exit 1.

It runs in its own session (a terminal's Ctrl-C reaches the controller, which stops cleanly,
not the guardian) and does nothing but wait until the pipe ends. The controller also leaves
DONE out when its own torque-off failed, so the guardian tries once more after the buses are
closed.
"""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import time

from robotctl.procs import python_module

DONE = b"DONE\n"
ARMED = b"armed\n"
_LEN = 4  # bytes of the payload length prefix


class Guardian:
    """The controller's side: spawn, arm, disarm. `robots`: [(RobotConfig, port path)]."""

    def __init__(self, robots, lock_wait_s: float = 3.0, start_timeout_s: float = 20.0):
        payload = pickle.dumps({"robots": list(robots), "owner": os.getpid(), "wait": lock_wait_s})
        self.proc = python_module(
            "robotctl.control.guardian",
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            start_new_session=True,
        )
        try:
            self.proc.stdin.write(len(payload).to_bytes(_LEN, "little") + payload)
            self.proc.stdin.flush()
            line = _read_line(self.proc.stdout, start_timeout_s)
        except (OSError, TimeoutError) as e:
            self.kill()
            raise RuntimeError(f"torque guardian did not start: {e}") from None
        if line != ARMED:
            self.kill()
            raise RuntimeError(f"torque guardian did not start (said {line!r})")

    def disarm(self, clean: bool = True, timeout_s: float = 10.0) -> int | None:
        """End the guardian: with `clean` it exits doing nothing; without, it turns torque off
        once more itself (the owner's own torque-off failed). Returns its exit code."""
        if self.proc.stdin.closed:
            return self.proc.poll()
        try:
            if clean:
                self.proc.stdin.write(DONE)
            self.proc.stdin.close()
        except OSError:  # it died already: nothing left to tell it
            pass
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            return None

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def _read_line(stream, timeout_s: float) -> bytes:
    import select

    end = time.monotonic() + timeout_s
    buf = b""
    while not buf.endswith(b"\n"):
        left = end - time.monotonic()
        if left <= 0 or not select.select([stream], [], [], left)[0]:
            raise TimeoutError(f"no answer within {timeout_s} s")
        chunk = os.read(stream.fileno(), 64)
        if not chunk:
            raise OSError("it exited")
        buf += chunk
    return buf


def _torque_off(cfg, port: str, wait_s: float) -> str:
    from robotctl.bus.op2_bus import Op2Bus
    from robotctl.control.safety import torque_off
    from robotctl.errors import PortBusy, RobotctlError, StateError

    bus = Op2Bus(cfg, port)
    end = time.monotonic() + wait_s
    while True:
        try:
            bus.open(power_on=False)
            break
        except PortBusy:  # the dead owner's fds are still being closed
            if time.monotonic() > end:
                return f"port still locked after {wait_s} s: another owner? nothing done"
            time.sleep(0.02)
        except StateError as e:  # Dynamixel power off: unpowered servos hold no torque
            return f"{e}: nothing to do"
        except RobotctlError as e:
            return f"could not open the bus ({type(e).__name__}: {e}): nothing done"
    try:
        return torque_off(bus).text
    finally:
        bus.close()


def main() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    stdin = sys.stdin.buffer
    head = stdin.read(_LEN)
    if len(head) < _LEN:  # the owner went before it told us anything: nothing was armed
        return 0
    n = int.from_bytes(head, "little")
    job = pickle.loads(stdin.read(n))  # from our own parent, through a pipe only it holds
    sys.stdout.buffer.write(ARMED)
    sys.stdout.buffer.flush()
    rest = b""
    while chunk := stdin.read(64):  # blocks until DONE and EOF, or the owner's death
        rest += chunk
    if rest.endswith(DONE):
        return 0
    for cfg, port in job["robots"]:
        what = _torque_off(cfg, port, job["wait"])
        print(
            f"robotctl guardian: process {job['owner']} ended without stopping its controller "
            f"(killed?): {cfg.name} on {port}: {what}",
            file=sys.stderr,
            flush=True,
        )
    return 1


if __name__ == "__main__":
    sys.exit(main())
