"""The servo-rate controller: the loop and its pacer, one robot's cycle (robot_loop), host PID,
safety (limits, slew, watchdog, e-stop), the torque guardian and the run log."""
