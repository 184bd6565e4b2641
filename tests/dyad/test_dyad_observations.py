"""Observation datagrams, controller -> brain worker (robotctl.buffer.observations): round
trip, malformed datagrams counted, a sender that never blocks, a private socket directory."""

from __future__ import annotations

import os
import shutil
import socket
import struct
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from robotctl.buffer.observations import (
    HEADER,
    MAGIC,
    ObservationError,
    ObservationReceiver,
    ObservationSender,
    encode,
)


@pytest.fixture
def private_dir():
    # mkdtemp: mode 0700 and a short path (a Unix socket path has at most 107 bytes)
    d = Path(tempfile.mkdtemp(prefix="obs-test-"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


def test_round_trip(private_dir):
    path = private_dir / "w.obs"
    with ObservationReceiver(path) as rx:
        tx = ObservationSender(path)
        sent = [(k, 1000.0 + k / 10 + 1e-7, np.array([0.1, -0.2, 1e-12, 3.5]) * (k + 1))
                for k in range(5)]  # fmt: skip
        for k, t, v in sent:
            assert tx.send(k, t, v)
        assert rx.wait(1.0)
        got = rx.drain()
        assert [(o.step, o.t) for o in got] == [(k, t) for k, t, _ in sent]  # oldest first
        for o, (_, _, v) in zip(got, sent, strict=True):
            assert o.values.dtype == np.float64
            np.testing.assert_array_equal(o.values, v)  # bit-exact
        assert (tx.sent, tx.undelivered, rx.rejected) == (5, 0, 0)
        assert rx.drain() == [] and not rx.wait(0.0)
        tx.close()
    assert not path.exists()  # the receiver removes its socket


def test_malformed_datagrams_are_counted_not_raised(private_dir):
    path = private_dir / "w.obs"
    good = encode(3, 5.0, [1.0, 2.0, 3.0, 4.0])
    bad = {
        "short": good[: HEADER.size - 1],
        "magic": b"XOBS" + good[4:],
        "version": good[:4] + struct.pack("<H", 9) + good[6:],
        "size": good[:-8],  # announces 4 values, holds 3
        "negative step": HEADER.pack(MAGIC, 1, 1, -1, 5.0) + np.zeros(1).tobytes(),
        "nan time": HEADER.pack(MAGIC, 1, 1, 2, float("nan")) + np.zeros(1).tobytes(),
        "empty": b"",
    }
    with ObservationReceiver(path) as rx:
        raw = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        for msg in bad.values():
            raw.sendto(msg, str(path))
        raw.sendto(good, str(path))
        raw.close()
        got = rx.drain()
        assert [o.step for o in got] == [3]
        np.testing.assert_array_equal(got[0].values, [1.0, 2.0, 3.0, 4.0])
        assert rx.rejected == len(bad)
        assert "observation datagram" in rx.last_error
    with pytest.raises(ObservationError, match="1..64"):
        encode(0, 0.0, np.zeros(65))  # refused at the sender, before anything is sent


def test_sender_without_receiver_counts_and_does_not_block(private_dir):
    tx = ObservationSender(private_dir / "nobody.obs")
    t = time.monotonic()
    assert not any(tx.send(k, 1.0, np.zeros(4)) for k in range(100))
    took = time.monotonic() - t
    assert (tx.sent, tx.undelivered) == (0, 100)
    assert "FileNotFoundError" in tx.last_error
    # 100 failed sends are a few system calls each: far below one servo period (8 ms) apiece
    assert took < 100 * 0.008
    # a socket file nobody has bound any more (a worker killed with kill -9)
    stale = private_dir / "dead.obs"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(stale))
    s.close()
    tx2 = ObservationSender(stale)
    assert not tx2.send(0, 1.0, np.zeros(4))
    assert tx2.undelivered == 1 and "ConnectionRefusedError" in tx2.last_error
    tx.close()
    tx2.close()


def test_receiver_not_draining_fills_its_queue_and_the_sender_carries_on(private_dir):
    path = private_dir / "slow.obs"
    with ObservationReceiver(path) as rx:
        tx = ObservationSender(path)
        worst = 0.0
        n = 20000  # far more than a Unix datagram queue holds (max_dgram_qlen, buffer bytes)
        for k in range(n):
            t = time.monotonic()
            tx.send(k, t, np.zeros(4))
            worst = max(worst, time.monotonic() - t)
            if tx.undelivered >= 50:
                break
        assert tx.undelivered >= 50, "the queue never filled"
        assert "BlockingIOError" in tx.last_error  # a full queue, not a missing receiver
        assert tx.sent > 0 and tx.sent + tx.undelivered == k + 1
        # a non-blocking send returns at once; a blocking one would wait here forever. The
        # bound is loose for a loaded machine and still well below a servo-loop stall.
        assert worst < 0.05, worst
        got = rx.drain()
        # what was delivered is exactly what arrives, in order; the rest is counted as lost
        assert [o.step for o in got] == list(range(tx.sent))
        assert tx.send(k + 1, 1.0, np.zeros(4))  # drained: deliverable again
        assert rx.drain()[0].step == k + 1
        tx.close()


@pytest.mark.parametrize("mode", [0o755, 0o770, 0o701])
def test_receiver_refuses_a_directory_others_can_access(private_dir, mode):
    d = private_dir / "shared"
    d.mkdir()
    os.chmod(d, mode)
    with pytest.raises(ObservationError) as e:
        ObservationReceiver(d / "w.obs")
    assert str(d) in str(e.value) and oct(mode) in str(e.value)
    assert "not accessible to others" in str(e.value)
    assert not (d / "w.obs").exists()
    os.chmod(d, 0o700)
    ObservationReceiver(d / "w.obs").close()


def test_receiver_refuses_a_path_it_cannot_bind(private_dir):
    path = private_dir / "taken.obs"
    with ObservationReceiver(path), pytest.raises(ObservationError, match="cannot bind"):
        ObservationReceiver(path)  # a second worker on the same socket
