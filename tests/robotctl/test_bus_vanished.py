"""A port whose other end vanishes (simulator exited, USB unplugged): BusError, not a hang.

Its own module, so that its simulator is the only one running while it starts.
"""

from __future__ import annotations

import pytest

from robotctl.bus.op2_bus import Op2Bus
from robotctl.errors import BusError

pytestmark = pytest.mark.timeout(120)  # hang guard


def test_a_vanished_port_is_a_bus_error_not_a_hang(op2_config, robot, sim_factory):
    with sim_factory() as sim:
        b = Op2Bus(op2_config, port=sim.ports[robot], margin_s=0.05)
        b.open()
        b.configure()
    # The simulator process is gone: its pty master is closed.
    try:
        with pytest.raises(BusError):
            for _ in range(3):
                b.read_state()
                b.set_torque(False)
    finally:
        b.close()  # never raises
