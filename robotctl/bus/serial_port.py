"""The serial port under a DxlLink: dynamixel-sdk's PortHandler, fixed where it assumes an
FTDI adapter or a single owner, and GroupBulkRead fixed for Protocol 1.0.

- Timeouts from the link itself. The SDK's PortHandler allows 2 x LATENCY_TIMER (16 ms,
  the FTDI default) + 2 ms per status packet, so one lost packet costs ~34 ms, four 8 ms
  control cycles. Here the timeout is wire time (instruction + expected status bytes) +
  return delays + a margin (set by DxlLink: 2 x the adapter's real latency timer + 2 ms on
  a USB adapter, a few ms on anything else, e.g. a pty).
- A blocking wait (select) instead of the SDK's spin on a non-blocking read, and one
  os.read per arrival instead of a few bytes per call: the other end (a simulator on a
  2-core machine) gets the CPU, and we wake when the bytes are there.
- A monotonic clock for the packet timer (the SDK uses time.time(), which jumps with NTP).
- An exclusive lock on the port (pyserial's flock): the SDK's `is_using` flag is not one.
"""

from __future__ import annotations

import os
import re
import select
import time
from pathlib import Path

import serial
from dynamixel_sdk import GroupBulkRead, PortHandler

# Before configure() the return delay is whatever is in EEPROM: allow the register's maximum.
MAX_RETURN_DELAY_S = 254 * 2e-6
# 8N1 framing on the Dynamixel bus: a start bit, eight data bits and a stop bit per byte.
BITS_PER_BYTE = 10
USB_SERIAL_SYSFS = Path("/sys/bus/usb-serial/devices")


def usb_latency_timer_ms(port: str, sysfs: Path | None = None) -> int | None:
    """The FTDI latency timer of a /dev/ttyUSB* port (ms; symlinks such as
    /dev/serial/by-id/... are followed), None for other ports or when it cannot be read."""
    # The name may sit anywhere along a chain of symlinks (by-id link -> udev alias -> device).
    names, p = [], Path(port)
    for _ in range(10):
        names.append(p.name)
        if not p.is_symlink():
            break
        p = p.parent / os.readlink(p)  # one hop (an absolute target replaces the parent)
    names.append(Path(os.path.realpath(port)).name)
    name = next((n for n in names if re.fullmatch(r"ttyUSB\d+", n)), None)
    if name is None:
        return None
    f = (sysfs or USB_SERIAL_SYSFS) / name / "latency_timer"
    try:
        return int(f.read_text().strip())
    except (OSError, ValueError):
        return None


class LinkPortHandler(PortHandler):
    """dynamixel-sdk's PortHandler with the timing, waiting and locking described above."""

    def __init__(self, port_name: str, margin_s: float):
        super().__init__(port_name)
        self.margin_ms = margin_s * 1e3
        self.return_delay_ms = MAX_RETURN_DELAY_S * 1e3
        self.status_packets = 1  # how many status packets the next timeout must cover
        self.last_tx_len = 0
        self._rx = bytearray()  # bytes read from the port, not yet taken by the SDK

    def setupPort(self, cflag_baud):
        # As the SDK's, plus exclusive=True: pyserial flocks the device (one owner per port).
        if self.is_open:
            self.closePort()
        self.ser = serial.Serial(
            port=self.port_name,
            baudrate=self.baudrate,
            bytesize=serial.EIGHTBITS,
            timeout=0,
            exclusive=True,
        )
        self.is_open = True
        self.ser.reset_input_buffer()
        self.tx_time_per_byte = (1000.0 / self.baudrate) * BITS_PER_BYTE  # ms
        return True

    def getCurrentTime(self):
        return time.monotonic_ns() / 1e6  # ms, like the SDK's, but monotonic

    def writePort(self, packet):
        self.last_tx_len = len(packet)
        return self.ser.write(bytes(packet))

    def setPacketTimeout(self, packet_length):
        # The instruction may still be on the wire when write() returns (USB adapters buffer).
        wire_ms = self.tx_time_per_byte * (self.last_tx_len + packet_length)
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = wire_ms + self.return_delay_ms * self.status_packets + self.margin_ms

    def readPort(self, length):
        # The SDK polls a non-blocking read in a busy loop, a few bytes per call; instead
        # take whatever has arrived in one os.read (pyserial keeps the fd non-blocking) into
        # a buffer, and wait on the fd until `length` bytes are in or the deadline passes.
        if length <= 0:
            return b""
        rx, fd = self._rx, self.ser.fileno()
        ready = False
        while len(rx) < length:
            try:
                chunk = os.read(fd, 4096)
            except BlockingIOError:
                chunk = b""
            if chunk:
                rx += chunk
                ready = False
                continue
            if ready:  # select said readable, yet nothing to read: the other end is gone
                raise serial.SerialException(f"{self.port_name}: device disconnected")
            left_ms = self.packet_timeout - self.getTimeSinceStart()
            if left_ms <= 0 or not select.select([fd], [], [], left_ms / 1e3)[0]:
                break
            ready = True
        out = bytes(rx[:length])
        del rx[:length]
        return out

    def clearPort(self):
        self.ser.reset_input_buffer()
        self._rx.clear()

    def discard(self, quiet_s: float, limit_s: float) -> None:
        """Drop input until nothing has arrived for `quiet_s` (or `limit_s` has passed)."""
        self.clearPort()
        fd = self.ser.fileno()
        end = time.monotonic() + limit_s
        while time.monotonic() < end and select.select([fd], [], [], quiet_s)[0]:
            try:
                if not os.read(fd, 4096):  # readable but empty: the other end is gone
                    raise serial.SerialException(f"{self.port_name}: device disconnected")
            except BlockingIOError:
                continue


class Protocol1BulkRead(GroupBulkRead):
    """GroupBulkRead whose txPacket works with Protocol 1.0.

    dynamixel-sdk 4.1.0's GroupBulkRead.txPacket passes Protocol 2's `fast_option` argument
    to Protocol1PacketHandler.bulkReadTx, which takes none (TypeError). The packet itself is
    still built by the SDK (makeParam + bulkReadTx).
    """

    def txPacket(self):
        self.is_param_changed = True
        self.makeParam()
        return self.ph.bulkReadTx(self.port, self.param, len(self.data_dict) * 3)
