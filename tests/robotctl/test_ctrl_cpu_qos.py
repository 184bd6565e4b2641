"""The realtime loop's PM QoS request and memory lock: held while the loop runs, released
after."""

import os

from robotctl.control.pacer import (
    CPU_DMA_LATENCY,
    hold_cpu_awake,
    lock_memory,
    release_cpu,
    unlock_memory,
)


def test_cpu_wake_latency_request_is_held_and_released():
    fd, what = hold_cpu_awake()
    if fd is None:
        # Not root, or no PM QoS device: the loop runs on, and says why.
        assert CPU_DMA_LATENCY in what and "not held" in what
        return
    try:
        assert what == "cpu wake-up latency held at 0 us"
        os.fstat(fd)  # open while the loop runs
    finally:
        release_cpu(fd)
    try:
        os.fstat(fd)
        raise AssertionError("fd still open after release_cpu")
    except OSError:
        pass
    release_cpu(None)  # nothing held: a no-op


def _locked_kb() -> int:
    with open("/proc/self/status") as f:
        lines = f.read().splitlines()
    for line in lines:
        if line.startswith("VmLck:"):
            return int(line.split()[1])
    raise AssertionError("no VmLck line in /proc/self/status")


def test_memory_lock_is_taken_and_released():
    locked, what = lock_memory()
    if not locked:
        # Not permitted (RLIMIT_MEMLOCK, not root): the loop runs on, and says why.
        assert what.startswith("memory not locked (")
        return
    try:
        assert what == "memory locked (mlockall)"
        assert _locked_kb() > 1000  # the interpreter's own pages at least
        big = bytearray(8 << 20)  # MCL_FUTURE: new memory is locked as it is mapped
        assert _locked_kb() > 8 << 10
        del big
    finally:
        unlock_memory(locked)
    assert _locked_kb() == 0
    unlock_memory(False)  # nothing locked: a no-op
