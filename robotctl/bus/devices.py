"""Device-level operations on a link: the sub-controller's Dynamixel power, and scanning.

Shared by Op2Bus (which knows the robot config) and `robotctl scan` (which needs none).
"""

from __future__ import annotations

import time
from collections.abc import Iterable

from robotctl.bus.link import DxlLink
from robotctl.bus.state import ServoInfo, is_sub_controller, model_name
from robotctl.errors import BusError, BusTimeout
from robotctl.robot.control_table import (
    CENTER_COUNT,
    CM730,
    COUNTS_PER_REV,
    MX28,
    POWER_ON_DELAY_S,
    VOLTAGE_V_PER_UNIT,
)

# Models laid out like the MX-28 (12-bit position at 36, voltage 42, temperature 43).
MX_FAMILY = {29, 30, 310, 320, 360}


def register_value(block: bytes, item) -> int:
    """The value of control-table `item` inside `block`, a READ from address 0."""
    a, n = item.address, item.size
    return int.from_bytes(block[a : a + n], "little")


def check_sub_controller(link: DxlLink, cid: int) -> int:
    """Ping the sub-controller; its model number. BusError if ID `cid` is something else."""
    model = link.ping(cid)
    if not is_sub_controller(model):
        raise BusError(
            f"ID {cid} on {link.port_name} is a {model_name(model)}, not a CM-730/740 "
            "sub-controller: check controller_id in the robot config"
        )
    return model


def read_power(link: DxlLink, cid: int) -> bool:
    return bool(link.read_int(cid, CM730.DYNAMIXEL_POWER.address, 1))


def set_power(link: DxlLink, cid: int, on: bool) -> None:
    """Switch Dynamixel power (CM register 24) and verify; after power-on wait until the
    servos answer (POWER_ON_DELAY_S)."""
    srl = link.read_int(cid, CM730.STATUS_RETURN_LEVEL.address, 1)
    link.write(cid, CM730.DYNAMIXEL_POWER.address, bytes([int(on)]), confirm=srl == 2)
    if on:
        time.sleep(POWER_ON_DELAY_S)
        wait_until_answering(link, cid, within_s=FIRST_CONTACT_S)
    if read_power(link, cid) != on:
        raise BusError(
            f"sub-controller ID {cid} on {link.port_name}: Dynamixel power register 24 did not "
            f"switch {'on' if on else 'off'}"
        )


# How long the first contact with a bus keeps pinging before the robot is declared absent. A
# sub-controller just switched on is still booting, and the first bytes through a port just
# opened can be held up: on the simulator's pseudo-terminal the kernel's tty worker has held
# them 27-352 ms on a loaded machine (docs/hil_sim.md). An absent robot costs this much
# longer to report; a robot that is there is never refused for answering late once.
FIRST_CONTACT_S = 1.0


def wait_until_answering(link: DxlLink, dxl_id: int, within_s: float = 3 * POWER_ON_DELAY_S):
    """Ping `dxl_id` until it answers: servos boot in about POWER_ON_DELAY_S after power-on,
    not to the millisecond (and a simulator on a loaded machine may run behind the wall
    clock). Raises the last BusTimeout after `within_s`."""
    end = time.monotonic() + within_s
    while True:
        try:
            return link.ping(dxl_id, retries=0)
        except BusTimeout:
            if time.monotonic() > end:
                raise
            time.sleep(0.01)


def power_on_if_off(link: DxlLink, cid: int) -> bool:
    """Power the servos through the sub-controller unless they are already; True if switched."""
    check_sub_controller(link, cid)
    if read_power(link, cid):
        return False
    set_power(link, cid, True)
    return True


def read_servo_info(link: DxlLink, dxl_id: int, model: int, retries: int | None = None):
    """What a person wants to see of a device that answered a ping."""
    if model in MX_FAMILY:
        top = MX28.PRESENT_TEMPERATURE
        block, err = link.read(dxl_id, 0, top.address + top.size, retries)
        pos = register_value(block, MX28.PRESENT_POSITION)
        return ServoInfo(
            id=dxl_id,
            model=model,
            firmware=register_value(block, MX28.FIRMWARE_VERSION),
            position_deg=(pos - CENTER_COUNT) * 360.0 / COUNTS_PER_REV,
            voltage_v=register_value(block, MX28.PRESENT_VOLTAGE) * VOLTAGE_V_PER_UNIT,
            temperature_c=register_value(block, MX28.PRESENT_TEMPERATURE),
            error=err,
        )
    if is_sub_controller(model):
        top = CM730.PRESENT_VOLTAGE
        block, err = link.read(dxl_id, 0, top.address + top.size, retries)
        return ServoInfo(
            id=dxl_id,
            model=model,
            firmware=register_value(block, CM730.FIRMWARE_VERSION),
            position_deg=None,
            voltage_v=register_value(block, CM730.PRESENT_VOLTAGE) * VOLTAGE_V_PER_UNIT,
            temperature_c=None,
            error=err,
        )
    block, err = link.read(dxl_id, 0, 3, retries)  # model and firmware are common to all
    return ServoInfo(dxl_id, model, block[2], None, None, None, err)


def scan_servos(link: DxlLink, ids: Iterable[int], retries: int = 0) -> list[ServoInfo]:
    """Ping each ID once (absent IDs are the common case, so no retries by default) and
    describe those that answer."""
    found = []
    for dxl_id in ids:
        if not 0 <= dxl_id <= 252:
            raise ValueError(f"scan: ID {dxl_id} is outside 0..252")
        try:
            model = link.ping(dxl_id, retries=retries)
        except BusTimeout:
            continue
        except BusError:  # a damaged answer: something is there; try once more in full
            try:
                model = link.ping(dxl_id)
            except BusError:
                continue
        found.append(read_servo_info(link, dxl_id, model))
    return found
