"""Bus cycle benchmark: one OP2's BULK_READ (6 servos x 8 bytes at 36) + SYNC_WRITE of six
goals, over the simulator's pty with byte pacing at 1 Mbps, against the real-time simulator.

Runs side by side, alternating blocks on the same port:
  baseline   stock dynamixel-sdk 4.1.0: PortHandler (16 ms LATENCY_TIMER timeouts, busy
             polling), GroupSyncWrite, GroupBulkRead.rxPacket (its txPacket is broken for
             Protocol 1.0, so the request goes out through bulkReadTx directly);
  candidate  robotctl.bus.op2_bus.Op2Bus.read_state() + write_goals().
Cycles run back to back; a cycle is start-to-start, so the previous sync write's wire time
is inside it. Prints median and p99 of each beside the wire-time lower bound computed from
the packet sizes (instruction + status bytes x 10 bit times + return delays), the ratios,
and where the time goes: host CPU per cycle, time spent inside write() (a write wakes the
simulator, which may take the CPU), the simulator's own lateness against its byte schedule,
and the candidate once more against a simulator whose physics is paused (stepped mode):
the same wire and endpoint without a 1 kHz physics loop competing for the two cores.

    python benchmarks/bench_bus.py [--cycles 3000] [--block 250]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dynamixel_sdk import (  # noqa: E402
    COMM_SUCCESS,
    GroupBulkRead,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)

from hil_sim import SimConfig, Simulator  # noqa: E402
from robotctl.bus.devices import set_power as cm_set_power  # noqa: E402
from robotctl.bus.link import DxlLink  # noqa: E402
from robotctl.bus.op2_bus import STATE_ADDRESS, STATE_LENGTH, Op2Bus  # noqa: E402
from robotctl.robot.config import load_robot_config  # noqa: E402
from robotctl.robot.control_table import MX28, POWER_ON_DELAY_S  # noqa: E402

ROBOT = "op2_1"
# Protocol 1.0 framing: FF FF ID LEN INST/ERR ... CHK
HEADER_BYTES = 6


def bulk_read_request_bytes(n: int) -> int:
    return HEADER_BYTES + 1 + 3 * n  # + 0x00, then (len, id, addr) per servo


def status_bytes(length: int) -> int:
    return HEADER_BYTES + length


def sync_write_bytes(n: int, length: int) -> int:
    return HEADER_BYTES + 2 + n * (1 + length)  # + start address, data length


def wire_bound_s(n: int, baud: int, return_delay_s: float) -> tuple[float, int]:
    nbytes = (
        bulk_read_request_bytes(n)
        + n * status_bytes(STATE_LENGTH)
        + sync_write_bytes(n, MX28.GOAL_POSITION.size)
    )
    return nbytes * 10.0 / baud + n * return_delay_s, nbytes


class SdkCycle:
    """The same cycle with plain dynamixel-sdk, as its examples use it."""

    def __init__(self, path: str, ids, baud: int):
        self.port = PortHandler(path)
        if not self.port.setBaudRate(baud):
            raise SystemExit(f"cannot open {path}")
        self.ph = PacketHandler(1.0)
        self.ids = list(ids)
        self.bulk = GroupBulkRead(self.port, self.ph)
        for i in self.ids:
            self.bulk.addParam(i, STATE_ADDRESS, STATE_LENGTH)
        self.bulk.makeParam()
        self.sync = GroupSyncWrite(self.port, self.ph, MX28.GOAL_POSITION.address, 2)
        for i in self.ids:
            self.sync.addParam(i, [0, 8])  # 2048
        self.failures = 0

    def cycle(self) -> None:
        res = self.ph.bulkReadTx(self.port, self.bulk.param, 3 * len(self.ids))
        if res == COMM_SUCCESS:
            res = self.bulk.rxPacket()
        if res != COMM_SUCCESS:
            self.failures += 1
            self.port.clearPort()
            return
        for i in self.ids:
            c = self.bulk.getData(i, STATE_ADDRESS, 2)
            self.sync.changeParam(i, [c & 0xFF, c >> 8])
        self.sync.txPacket()

    def close(self) -> None:
        self.port.closePort()


class BusCycle:
    def __init__(self, cfg, path: str):
        self.bus = Op2Bus(cfg, port=path)
        self.bus.open()
        self.bus.configure()
        self.lo = np.array([j.min for j in cfg.joints])
        self.hi = np.array([j.max for j in cfg.joints])
        self.q = np.clip(np.nan_to_num(self.bus.read_state(retries=2).position), self.lo, self.hi)

    def cycle(self) -> None:
        s = self.bus.read_state()
        self.q = np.where(s.ok, np.clip(s.position, self.lo, self.hi), self.q)
        self.bus.write_goals(self.q)

    def close(self) -> None:
        self.bus.close()


class WriteTimer:
    """Time spent inside os.write (pyserial's write path) while active: on a loaded machine
    a write that wakes the simulator process can lose the CPU to it until it sleeps again."""

    def __init__(self):
        self.total = 0.0
        self._orig = os.write

    def __enter__(self):
        orig = self._orig

        def timed(fd, data):
            t = time.perf_counter()
            try:
                return orig(fd, data)
            finally:
                self.total += time.perf_counter() - t

        os.write = timed
        return self

    def __exit__(self, *exc):
        os.write = self._orig


class Side:
    def __init__(self, name: str):
        self.name = name
        self.cycles: list[float] = []
        self.cpu = 0.0
        self.write = 0.0
        self.failures = 0


def run_block(make, n: int, side: Side):
    c = make()
    try:
        for _ in range(20):  # warm-up
            c.cycle()
        with WriteTimer() as wt:
            cpu0 = time.process_time()
            t_prev = time.perf_counter()
            for _ in range(n):
                c.cycle()
                t = time.perf_counter()
                side.cycles.append(t - t_prev)
                t_prev = t
            side.cpu += time.process_time() - cpu0
        side.write += wt.total
    finally:
        c.close()
    side.failures += getattr(c, "failures", 0)
    return c


def summary(side: Side, bound: float) -> tuple[float, float]:
    a = np.array(side.cycles) * 1e3
    med, p99 = float(np.median(a)), float(np.percentile(a, 99))
    n = len(a)
    print(
        f"{side.name:26s} cycles {n:5d}  median {med:6.3f} ms  p99 {p99:7.3f} ms  "
        f"median/bound {med / (bound * 1e3):5.2f}  p99/bound {p99 / (bound * 1e3):6.2f}"
    )
    print(
        f"{'':26s} per cycle: CPU {side.cpu / n * 1e3:.3f} ms, inside write() "
        f"{side.write / n * 1e3:.3f} ms"
    )
    return med, p99


def warm(path: str, cid: int, baud: int, power: bool = False) -> None:
    """Wait for a just-started simulator to answer (its first status packet comes ~1 s
    late); optionally switch Dynamixel power on."""
    link = DxlLink(path, baud, retries=10, margin_s=1.0)
    link.open()
    try:
        link.ping(cid)
        if power:
            cm_set_power(link, cid, True)
    finally:
        link.close()


def stepped_candidate(cfg, n: int) -> Side:
    """The candidate against a simulator whose physics is paused (stepped mode, no steps
    during the run): the wire endpoint alone, without a 1 kHz physics loop on the cores."""
    side = Side("candidate, physics paused")
    with Simulator(SimConfig.default(), stepped=True) as sim:
        path = sim.ports[ROBOT]
        warm(path, cfg.controller_id, cfg.baud, power=True)
        sim.step(int(3 * POWER_ON_DELAY_S * 1000))  # let the servos boot (sim time)
        BusCycle(cfg, path).close()
        run_block(lambda: BusCycle(cfg, path), n, side)
    return side


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=3000, help="cycles per side")
    ap.add_argument("--block", type=int, default=250, help="cycles per alternating block")
    ap.add_argument(
        "--nice",
        type=int,
        default=None,
        help="run this process at this niceness (the OP2 framework runs its motion loop at "
        "real-time priority; hil_sim raises its own to -10 when permitted)",
    )
    args = ap.parse_args(argv)
    if args.nice is not None:
        os.setpriority(os.PRIO_PROCESS, 0, args.nice)
    # More retries for the set-up transactions (open, configure) on a loaded machine; the
    # measured cycle, read_state(), never retries.
    cfg = dataclasses.replace(load_robot_config(ROBOT), retries=8)
    base, cand = Side("baseline (stock SDK)"), Side("candidate (Op2Bus)")
    with Simulator(SimConfig.default(), stepped=False) as sim:
        path = sim.ports[ROBOT]
        warm(path, cfg.controller_id, cfg.baud)
        # Configure first (return delay 0, status return level 1), so both sides see the
        # same servos; the bound uses the configured return delay.
        BusCycle(cfg, path).close()
        bound, nbytes = wire_bound_s(len(cfg.ids), cfg.baud, cfg.return_delay_us * 1e-6)
        sim.stats()  # start the simulator's measurement window
        done, last = 0, None
        while done < args.cycles:
            n = min(args.block, args.cycles - done)
            run_block(lambda: SdkCycle(path, cfg.ids, cfg.baud), n, base)
            last = run_block(lambda: BusCycle(cfg, path), n, cand)
            done += n
        st = sim.stats()
    paused = stepped_candidate(cfg, min(args.cycles, 1000))
    print(
        f"port {path}, {cfg.baud} bps, {len(cfg.ids)} servos, return delay "
        f"{cfg.return_delay_us} us, this process at nice {os.getpriority(os.PRIO_PROCESS, 0)}, "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs: noisy, pessimistic"
    )
    print(
        f"wire-time lower bound: {nbytes} bytes (bulk read {bulk_read_request_bytes(6)} + "
        f"status 6 x {status_bytes(STATE_LENGTH)} + sync write {sync_write_bytes(6, 2)}) "
        f"x 10 us + return delays -> {bound * 1e3:.3f} ms"
    )
    bm, bp = summary(base, bound)
    cm, cp = summary(cand, bound)
    summary(paused, bound)
    print(f"candidate/baseline: median {cm / bm:.2f}  p99 {cp / bp:.2f}")
    print(f"baseline failed cycles (bulk read incomplete): {base.failures}")
    print(f"candidate bus stats (last block): {last.bus.stats.as_dict()}")
    lat = st["ports"][ROBOT].get("write_lateness_us")
    if lat:
        print(
            f"simulator: status writes late vs its byte schedule median {lat['median']:.0f} us, "
            f"p99 {lat['p99']:.0f} us; physics {st['physics_hz']:.0f} Hz, "
            f"CPU share {st['cpu_share']:.2f}, max lag {st['max_lag_ms']:.1f} ms"
        )
    verdict = "met" if cm <= 1.5 * bound * 1e3 else "NOT met"
    print(f"target (candidate median <= 1.5 x bound, real-time simulator): {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
