"""The one source of the stack's shared defaults and constants (imports nothing)."""

# Brain rate of the study: training sequences are sampled at 10 Hz and a live brain steps at
# the same rate, so brain step k belongs to t0 + k / BRAIN_HZ.
BRAIN_HZ = 10.0
