"""The FTDI latency-timer check: a /dev/ttyUSB* port whose latency_timer is above 1 ms warns,
and the status timeout follows the value found (a fake sysfs, a real pty behind the name)."""

from __future__ import annotations

import os

import pytest

import robotctl.bus.serial_port as bus_port
from robotctl.bus.link import BusWarning, DxlLink, usb_latency_timer_ms
from robotctl.errors import BusError


def _fake_usb(tmp_path, target: str, name: str, latency_ms: int):
    sysfs = tmp_path / "sys"
    (sysfs / name).mkdir(parents=True)
    (sysfs / name / "latency_timer").write_text(f"{latency_ms}\n")
    dev = tmp_path / "dev"
    dev.mkdir()
    os.symlink(target, dev / name)
    by_id = tmp_path / "usb-FTDI_USB2Dynamixel-if00-port0"
    os.symlink(dev / name, by_id)  # like /dev/serial/by-id/...
    return sysfs, by_id


def test_latency_timer_is_read_through_symlinks(tmp_path):
    target = tmp_path / "device-node"
    target.write_text("")
    sysfs, by_id = _fake_usb(tmp_path, str(target), "ttyUSB3", 16)
    assert usb_latency_timer_ms(str(by_id), sysfs) == 16
    assert usb_latency_timer_ms("/dev/pts/3", sysfs) is None
    assert usb_latency_timer_ms(str(tmp_path / "dev" / "ttyUSB7"), sysfs) is None  # no file


def test_a_slow_latency_timer_warns_and_sets_the_margin(bus_sim, robot, tmp_path, monkeypatch):
    # A pty renamed ttyUSB9 stands in for the adapter: the link opens it as it would the real one.
    pty_link_dir = tmp_path / "pty"
    pty_link_dir.mkdir()
    os.symlink(bus_sim.ports[robot], pty_link_dir / "ttyUSB9")
    sysfs = tmp_path / "sys"
    (sysfs / "ttyUSB9").mkdir(parents=True)
    (sysfs / "ttyUSB9" / "latency_timer").write_text("16\n")
    monkeypatch.setattr(bus_port, "USB_SERIAL_SYSFS", sysfs)
    link = DxlLink(str(pty_link_dir / "ttyUSB9"), 1_000_000, retries=5)
    assert link.latency_timer_ms == 16
    assert link.margin_s == pytest.approx(0.034)  # 2 x 16 ms + 2 ms, as the SDK assumes
    with pytest.warns(BusWarning, match=r"latency_timer is 16 ms; set it to 1"):
        link.open()
    try:
        assert link.ping(200) >> 8 in (115, 116)
    finally:
        link.close()
    (sysfs / "ttyUSB9" / "latency_timer").write_text("1\n")
    fast = DxlLink(str(pty_link_dir / "ttyUSB9"), 1_000_000)
    assert fast.margin_s == pytest.approx(0.004)


def test_a_missing_port_is_a_clear_error(tmp_path):
    with pytest.raises(BusError, match=r"cannot open .*ttyUSB42"):
        DxlLink(str(tmp_path / "ttyUSB42"), 1_000_000).open()
