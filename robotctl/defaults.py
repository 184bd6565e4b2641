"""The numbers several packages share, written once, each with where it comes from.

Layer 0 (tests/test_layering.py): the standard library only, so every package (brain too)
may read it. A number one module alone uses stays in that module; one used in two places
lives here. Safety limits are not here: robotctl.control.safety.SafetySettings owns them.
"The study" below is the PV-RNN dyad study this project reproduces (docs/brain.md).
"""

# ---- the robot ------------------------------------------------------------------------------

# The OP2 framework runs its motion loop every 8 ms on an absolute deadline; the host
# controller keeps that period. A robot config may set another (`rate_hz`).
SERVO_RATE_HZ = 125.0
# Sanity bounds of a `rate_hz`: one cycle of the six arm servos is ~1.4 ms of wire time at
# 1 Mbps (robotctl.bus.link), so no bus keeps up beyond 1000 Hz.
RATE_HZ_MIN, RATE_HZ_MAX = 1.0, 1000.0
# The arms of an OP2: shoulder pitch, shoulder roll and elbow on each side
# (robotctl.robot.config.JOINT_NAMES names them, in this order).
N_JOINTS = 6
# X^ex, the partner the robot sees: frontal-plane x, y of its right and left hand tips
# (robotctl.robot.kinematics.XEX_NAMES).
N_XEX = 4
# One brain step X = (X^pr, X^ex): the PV-RNN's output width N_x in the study.
N_X = N_JOINTS + N_XEX

# ---- the servo-rate buffer ------------------------------------------------------------------

# s: a trajectory that supersedes the old one is cross-faded in over this long
# (docs/controller.md); it equals one brain step, the period at which a brain publishes.
BLEND_S = 0.1

# ---- the brain and its training data --------------------------------------------------------

# The brain's tick: a brain hands its controller targets at 10 Hz, which the servo-rate
# buffer interpolates; recorded episodes are resampled to it for training.
BRAIN_HZ = 10.0
BRAIN_DT_S = 1.0 / BRAIN_HZ
# The study: three primitives A, B, C of 40 steps each; a training sequence is 400 steps,
# 10 primitives; a network is trained on 20 such sequences.
PRIMITIVES = ("A", "B", "C")
STEPS_PER_PRIMITIVE = 40
PRIMITIVES_PER_SEQUENCE = 10
SEQUENCE_STEPS = STEPS_PER_PRIMITIVE * PRIMITIVES_PER_SEQUENCE
N_SEQUENCES = 20
# The study: R1 is trained on A20B80C (after A comes B 20 %, C 80 %), R2 on A80B20C.
PFSM = "A20B80C"
# The study: Adam with step size 0.001, 80,000 epochs.
LEARNING_RATE = 0.001
EPOCHS = 80_000
# The study: prior generation runs to step 400, 20 runs per network.
GENERATION_RUNS = 20
GENERATION_STEPS = SEQUENCE_STEPS
# The study: live posterior inference optimises the A of the last W = 70 steps, I = 200
# iterations per step. It leaves the prediction horizon open: ours is 10 steps, one second.
WINDOW = 70
ITERATIONS = 200
HORIZON = 10
