"""Dynamixel Protocol 1.0 control tables of the MX-28 and the CM-730/740, as data.

Both sides of the wire use these tables: robotctl's bus to address registers, hil_sim's
firmware emulation to lay out its memory. Addresses, sizes and factory defaults are from
the ROBOTIS e-manual (docs/hardware.md summarises them).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Access(enum.Enum):
    R = "r"  # read-only (present values, model number)
    RW = "rw"


@dataclass(frozen=True)
class Item:
    """One control-table item: `size` bytes little-endian at `address`."""

    address: int
    size: int
    access: Access
    default: int
    eeprom: bool
    min: int = 0
    max: int | None = None  # None: the full range of `size` bytes

    @property
    def limit(self) -> int:
        return self.max if self.max is not None else (1 << (8 * self.size)) - 1


# Instruction codes of Protocol 1.0.
class Instruction(enum.IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    RESET = 0x06
    SYNC_WRITE = 0x83
    BULK_READ = 0x92


BROADCAST_ID = 0xFE


class ErrorBit(enum.IntFlag):
    """Bits of the status packet's error byte."""

    INPUT_VOLTAGE = 1 << 0
    ANGLE_LIMIT = 1 << 1
    OVERHEATING = 1 << 2
    RANGE = 1 << 3
    CHECKSUM = 1 << 4
    OVERLOAD = 1 << 5
    INSTRUCTION = 1 << 6


def describe_error(err: int) -> str:
    """'OVERLOAD|OVERHEATING' for an error byte, '' for 0."""
    return "|".join(b.name for b in ErrorBit if err & b)


class _Table(enum.Enum):
    """A control table: members are Items; `.address` and `.size` read through to them."""

    @property
    def address(self) -> int:
        return self.value.address

    @property
    def size(self) -> int:
        return self.value.size


class MX28(_Table):
    """MX-28 (firmware 12-bit, Protocol 1.0) control table."""

    MODEL_NUMBER = Item(0, 2, Access.R, 29, True)
    FIRMWARE_VERSION = Item(2, 1, Access.R, 30, True)
    ID = Item(3, 1, Access.RW, 1, True, 0, 252)
    BAUD_RATE = Item(4, 1, Access.RW, 34, True, 0, 254)
    RETURN_DELAY_TIME = Item(5, 1, Access.RW, 250, True, 0, 254)
    CW_ANGLE_LIMIT = Item(6, 2, Access.RW, 0, True, 0, 4095)
    CCW_ANGLE_LIMIT = Item(8, 2, Access.RW, 4095, True, 0, 4095)
    TEMPERATURE_LIMIT = Item(11, 1, Access.RW, 80, True, 0, 99)
    MIN_VOLTAGE_LIMIT = Item(12, 1, Access.RW, 60, True, 50, 160)
    MAX_VOLTAGE_LIMIT = Item(13, 1, Access.RW, 160, True, 50, 160)
    MAX_TORQUE = Item(14, 2, Access.RW, 1023, True, 0, 1023)
    STATUS_RETURN_LEVEL = Item(16, 1, Access.RW, 2, True, 0, 2)
    ALARM_LED = Item(17, 1, Access.RW, 36, True, 0, 127)
    SHUTDOWN = Item(18, 1, Access.RW, 36, True, 0, 127)  # overheat + overload
    MULTI_TURN_OFFSET = Item(20, 2, Access.RW, 0, True)
    RESOLUTION_DIVIDER = Item(22, 1, Access.RW, 1, True, 1, 4)
    TORQUE_ENABLE = Item(24, 1, Access.RW, 0, False, 0, 1)
    LED = Item(25, 1, Access.RW, 0, False, 0, 1)
    D_GAIN = Item(26, 1, Access.RW, 0, False, 0, 254)
    I_GAIN = Item(27, 1, Access.RW, 0, False, 0, 254)
    P_GAIN = Item(28, 1, Access.RW, 32, False, 0, 254)
    GOAL_POSITION = Item(30, 2, Access.RW, 0, False, 0, 4095)
    MOVING_SPEED = Item(32, 2, Access.RW, 0, False, 0, 1023)
    TORQUE_LIMIT = Item(34, 2, Access.RW, 1023, False, 0, 1023)
    PRESENT_POSITION = Item(36, 2, Access.R, 0, False)
    PRESENT_SPEED = Item(38, 2, Access.R, 0, False)
    PRESENT_LOAD = Item(40, 2, Access.R, 0, False)
    PRESENT_VOLTAGE = Item(42, 1, Access.R, 120, False)
    PRESENT_TEMPERATURE = Item(43, 1, Access.R, 25, False)
    REGISTERED = Item(44, 1, Access.R, 0, False)
    MOVING = Item(46, 1, Access.R, 0, False)
    LOCK = Item(47, 1, Access.RW, 0, False, 0, 1)
    PUNCH = Item(48, 2, Access.RW, 0, False, 0, 1023)
    GOAL_ACCELERATION = Item(73, 1, Access.RW, 0, False, 0, 254)


class CM730(_Table):
    """The OP2's sub-controller (CM-730 / CM-740), answering as ID 200."""

    MODEL_NUMBER = Item(0, 2, Access.R, 116 << 8, True)  # high byte 115 = CM-730, 116 = CM-740
    FIRMWARE_VERSION = Item(2, 1, Access.R, 0x85, True)
    ID = Item(3, 1, Access.RW, 200, True, 0, 252)
    BAUD_RATE = Item(4, 1, Access.RW, 1, True, 0, 254)
    RETURN_DELAY_TIME = Item(5, 1, Access.RW, 0, True, 0, 254)
    STATUS_RETURN_LEVEL = Item(16, 1, Access.RW, 2, True, 0, 2)
    DYNAMIXEL_POWER = Item(24, 1, Access.RW, 0, False, 0, 1)
    LED_PANEL = Item(25, 1, Access.RW, 0, False, 0, 7)
    BUTTON = Item(30, 1, Access.R, 0, False)
    GYRO_Z = Item(38, 2, Access.R, 512, False)
    GYRO_Y = Item(40, 2, Access.R, 512, False)
    GYRO_X = Item(42, 2, Access.R, 512, False)
    ACCEL_X = Item(44, 2, Access.R, 512, False)
    ACCEL_Y = Item(46, 2, Access.R, 512, False)
    ACCEL_Z = Item(48, 2, Access.R, 512, False)
    PRESENT_VOLTAGE = Item(50, 1, Access.R, 120, False)


MX28_MODEL_NUMBER = 29
CM_ID = 200
MX28_TABLE_SIZE = 74  # bytes 0..73
CM730_TABLE_SIZE = 51
# After switching Dynamixel power on, the servos need this long before they answer.
POWER_ON_DELAY_S = 0.3

# Encoder: 12-bit over one turn, centre 2048 (value = 2048 + deg * 4096 / 360).
COUNTS_PER_REV = 4096
CENTER_COUNT = 2048
# Unit scalings of the MX-28 registers.
SPEED_RPM_PER_UNIT = 0.114
LOAD_FRACTION_PER_UNIT = 0.001  # ~0.1 % of max torque per unit
VOLTAGE_V_PER_UNIT = 0.1


def baud_from_register(v: int) -> int:
    """Baud-rate register value v gives 2,000,000 / (v + 1) bps."""
    return 2_000_000 // (v + 1)


def p_gain_to_kp(p: int) -> float:
    return p / 8.0


def i_gain_to_ki(i: int) -> float:
    return i * 1000.0 / 2048.0


def d_gain_to_kd(d: int) -> float:
    return d * 4.0 / 1000.0
