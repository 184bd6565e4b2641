"""The Protocol 1.0 bus: serial port, link (transactions, retries), codec (counts <-> SI), the
OP2 bus (lifecycle, cycle, torque, power), device operations (scan, sub-controller power)."""
