"""A whole demonstration set recorded unattended: simulator + scripted operator + Recorder.

This is what `robotctl teleop record --sim` runs, and the first step of a demo pipeline:

    from robotctl.cli.simrecord import record_with_scripted_operator
    record_with_scripted_operator("data/demos", load_robot_config("op2_1"),
                                  load_robot_config("master"), labels="ABC", episodes=5)
"""

from __future__ import annotations

import math
from collections.abc import Callable

from teleop.errors import TeleopError


def record_with_scripted_operator(
    dataset: str,
    robot,
    master,
    labels="ABC",
    episodes: int = 1,
    seed: int = 0,
    duration: float | None = None,
    settings=None,
    log_dir=None,
    sim_config=None,
    report: Callable | None = None,
    status: Callable | None = None,
) -> list:
    """Start a simulator, let the scripted operator perform each label `episodes` times while
    the Recorder drives the simulated OP2; returns the committed episodes' Outcomes."""
    from hil_sim import SimConfig, Simulator
    from hil_sim.operator import ScriptedOperator
    from teleop.recorder import Recorder

    outs = []
    with Simulator(sim_config or SimConfig.default(), stepped=False) as sim:
        if robot.name not in sim.ports or "master" not in sim.ports:
            raise TeleopError(f"the simulator has no {robot.name!r} (it has {sorted(sim.ports)})")
        op = ScriptedOperator(sim, "master", seed=seed)
        op.go_home(1.0)
        ports = sim.ports[robot.name], sim.ports["master"]
        rec = Recorder(dataset, robot, master, *ports, settings, log_dir)
        rec.controller.estop.install_signal_handlers()
        try:
            rec.start()
            err = rec.align()
            if report is not None:
                worst = math.degrees(err)
                report(f"{robot.name} follows the master (worst joint error {worst:.1f} deg)")
            for _ in range(episodes):
                for label in labels:
                    demo = op.perform(label)
                    # the recording covers the whole demonstration and the master settling
                    out = rec.record(label, duration or demo.total + 0.3, None, status)
                    outs.append(out)
                    if report is not None:
                        report(out)
                    op.wait()
                    op.go_home(0.3)
        finally:
            op.stop()
            problems = rec.close()
            rec.controller.estop.restore_signal_handlers()
            if report is not None:
                for p in problems:
                    report(f"warning: {p}")
    return outs
