"""The composition root: the `robotctl` command line and the demo. The only place that puts
the simulator, the controller, teleop and the brain together."""

from robotctl.cli.main import main

__all__ = ["main"]
