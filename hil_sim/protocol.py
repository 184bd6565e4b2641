"""Protocol 1.0 on the device side: instruction-packet parsing and one robot's bus of devices.

Error answers (the MX-28's where the e-manual says so; our choice where it does not):
- bad checksum: the addressed device answers CHECKSUM, the packet is otherwise ignored;
- unknown instruction, or a known one with the wrong number of parameters ("bad length"):
  INSTRUCTION; so does ACTION with nothing registered and SYNC_WRITE/BULK_READ sent to a
  single ID (they are broadcast-only);
- reads/writes past the table or of a read-only/locked item: RANGE (see firmware.py).
A device answers an instruction only if its status return level allows it (0: PING only,
1: PING and READ/BULK_READ, 2: everything); nothing sent to the broadcast ID 0xFE is answered
except BULK_READ, whose devices answer in list order, each after the previous one's status.
A device that does not answer (unpowered, silent) breaks that chain, as on a real bus where
the next servo waits for a status packet that never comes.
"""

from __future__ import annotations

from dataclasses import dataclass

from robotctl.robot.control_table import BROADCAST_ID, ErrorBit, Instruction

_INSTR = int(ErrorBit.INSTRUCTION)
_CHECKSUM = int(ErrorBit.CHECKSUM)
# Minimum status return level at which each instruction is answered.
_ANSWER_LEVEL = {Instruction.PING: 0, Instruction.READ: 1, Instruction.BULK_READ: 1}


def checksum(body: bytes | bytearray) -> int:
    """~(ID + LEN + INST/ERR + params) & 0xFF over the bytes after the FF FF header."""
    return (~sum(body)) & 0xFF


def status_packet(dev_id: int, error: int, params: bytes = b"") -> bytes:
    body = bytes((dev_id, len(params) + 2, error & 0xFF)) + params
    return b"\xff\xff" + body + bytes((checksum(body),))


@dataclass
class Packet:
    id: int
    inst: int
    params: bytes
    ok: bool  # checksum matched
    end: int  # stream offset just past the packet's last byte


class PacketParser:
    """Splits a byte stream into instruction packets, resynchronising after garbage.

    Bytes before a FF FF header are garbage. After a failed checksum, or a packet whose
    bytes stop arriving for `stale_s`, scanning resumes right after that packet's header,
    so a false header inside garbage cannot swallow the real packet behind it.
    """

    def __init__(self, stale_s: float = 0.02):
        self.buf = bytearray()
        self.base = 0  # stream offset of buf[0]
        self.last_rx = 0.0
        self.stale_s = stale_s
        self.garbage = 0

    def _drop(self, n: int, garbage: bool = True) -> None:
        del self.buf[:n]
        self.base += n
        if garbage:
            self.garbage += n

    def feed(self, data: bytes, now: float) -> list[Packet]:
        if data:
            self.buf += data
            self.last_rx = now
        out: list[Packet] = []
        buf = self.buf
        while True:
            i = buf.find(b"\xff\xff")
            if i < 0:
                keep = 1 if buf[-1:] == b"\xff" else 0
                self._drop(len(buf) - keep)
                break
            if i:
                self._drop(i)
            while len(buf) > 2 and buf[2] == 0xFF:  # a longer preamble: ID is never 0xFF
                self._drop(1)
            if len(buf) < 4:
                break
            length = buf[3]
            if length < 2:
                self._drop(2)
                continue
            total = 4 + length
            if len(buf) < total:
                if now - self.last_rx > self.stale_s:
                    self._drop(2)  # stalled: its header was probably garbage
                    continue
                break
            body = bytes(buf[2 : total - 1])
            ok = checksum(body) == buf[total - 1]
            out.append(Packet(buf[2], buf[4], bytes(buf[5 : total - 1]), ok, self.base + total))
            if ok:
                self._drop(total, garbage=False)
            else:
                self._drop(2)
        return out

    def pending(self) -> bool:
        return bool(self.buf)


class Bus:
    """One robot's bus: its devices, the sub-controller's power switch, silent-servo faults."""

    def __init__(self, name: str, baud: int):
        self.name = name
        self.baud = baud
        self.devices: list = []
        self.servos: list = []
        self.t = 0.0  # simulated time, set by the world loop
        self.silent: tuple[int, float] | None = None
        self.counts = {"instructions": 0, "checksum_errors": 0, "unanswered": 0}

    def set_power(self, on: bool, since: float | None = None) -> None:
        """Switch the servos' supply; `since` backdates the switch-on (booted long ago)."""
        for s in self.servos:
            s.power(on, self.t if since is None else since)

    def find(self, dev_id: int):
        """The device answering as dev_id right now, or None (unpowered, silent, deaf)."""
        if self.silent is not None and dev_id == self.silent[0] and self.t >= self.silent[1]:
            return None
        for d in self.devices:
            if d.id == dev_id and d.answering(self.t) and d.baud == self.baud:
                return d
        return None

    def handle(self, p: Packet) -> list[tuple[object, bytes]]:
        """Execute one instruction packet; returns the status packets to send, in order."""
        self.counts["instructions"] += 1
        if p.id == BROADCAST_ID:
            return self._broadcast(p)
        dev = self.find(p.id)
        if dev is None:
            self.counts["unanswered"] += 1
            return []
        level = _ANSWER_LEVEL.get(p.inst, 2)
        if not p.ok:
            self.counts["checksum_errors"] += 1
            if dev.status_return_level >= level:
                return [(dev, status_packet(dev.id, _CHECKSUM | dev.condition()))]
            return []
        err, data, after = self._execute(dev, p)
        if dev.status_return_level < level:
            return []
        reply = [(dev, status_packet(dev.id, err | dev.condition(), data))]
        if after:
            after()
        return reply

    def _execute(self, dev, p: Packet):
        """(error bits, reply params, action to run after the reply is built)."""
        n = len(p.params)
        inst = p.inst
        if inst == Instruction.PING:
            return (0 if n == 0 else _INSTR), b"", None
        if inst == Instruction.READ:
            if n != 2:
                return _INSTR, b"", None
            err, data = dev.read(p.params[0], p.params[1])
            return err, data, None
        if inst == Instruction.WRITE:
            if n < 2:
                return _INSTR, b"", None
            return dev.write(p.params[0], p.params[1:]), b"", None
        if inst == Instruction.REG_WRITE:
            if n < 2:
                return _INSTR, b"", None
            err, _, _ = dev.table.check_write(p.params[0], p.params[1:])
            if not err:
                dev.registered = (p.params[0], bytes(p.params[1:]))
            return err, b"", None
        if inst == Instruction.ACTION:
            if n != 0 or not getattr(dev, "registered", None):
                return _INSTR, b"", None
            return self._action(dev), b"", None
        if inst == Instruction.RESET:
            if n != 0:
                return _INSTR, b"", None
            return 0, b"", dev.factory_reset  # reset after answering, at the old ID/baud
        return _INSTR, b"", None  # unknown, or SYNC_WRITE/BULK_READ to a single ID

    @staticmethod
    def _action(dev) -> int:
        addr, data = dev.registered
        dev.registered = None
        return dev.write(addr, data)

    def _broadcast(self, p: Packet) -> list[tuple[object, bytes]]:
        if not p.ok:
            self.counts["checksum_errors"] += 1
            return []
        inst, prm = p.inst, p.params
        live = [d for d in self.devices if self.find(d.id) is d]
        if inst == Instruction.SYNC_WRITE:
            if len(prm) < 2 or prm[1] < 1 or (len(prm) - 2) % (prm[1] + 1):
                return []
            addr, ln = prm[0], prm[1]
            for k in range(2, len(prm), ln + 1):
                d = self.find(prm[k])
                if d is not None:
                    d.write(addr, prm[k + 1 : k + 1 + ln])
            return []
        if inst == Instruction.BULK_READ:
            if len(prm) < 4 or prm[0] != 0 or (len(prm) - 1) % 3:
                return []
            out = []
            for k in range(1, len(prm), 3):
                ln, did, addr = prm[k], prm[k + 1], prm[k + 2]
                d = self.find(did)
                if d is None or d.status_return_level < 1:
                    break  # the chain stops: the next servo waits for this one's status
                err, data = d.read(addr, ln)
                out.append((d, status_packet(d.id, err | d.condition(), data)))
            return out
        for d in live:
            if inst == Instruction.WRITE and len(prm) >= 2:
                d.write(prm[0], prm[1:])
            elif inst == Instruction.REG_WRITE and len(prm) >= 2:
                if not d.table.check_write(prm[0], prm[1:])[0]:
                    d.registered = (prm[0], bytes(prm[1:]))
            elif inst == Instruction.ACTION and getattr(d, "registered", None):
                self._action(d)
            elif inst == Instruction.RESET and not prm:
                d.factory_reset()
        return []
