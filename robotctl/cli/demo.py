"""`robotctl demo`: the main job, end to end on the simulated servo bus.

Every stage runs through the same CLI entry point a user types, so the demo exercises the real
paths (wire protocol, controller, recorder, dataset, training, generation) and nothing else:

1. scan: start the simulator, list what answers on each robot's bus;
2. record: the scripted operator moves the master through A, B, C; the recorder drives
   OP2 #1 through the controller and commits each demonstration to a LeRobot v3 dataset;
3. show + compose: summary and plot; P-FSM training sequences (A20B80C) from the episodes;
4. train: a PV-RNN on the composed sequences (short run; `robotctl train` for the real one);
5. generate: prior generation from the trained network;
6. play: the generated joint trajectory (X^pr at brain rate) on OP2 #1 through the
   servo-rate buffer, limits, slew and safety.

The live dyad grows here as its issues land.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from robotctl import defaults


def register(sub) -> tuple[type[BaseException], ...]:
    p = sub.add_parser(
        "demo",
        help="the main job end to end on the simulated bus (record, train, generate, play)",
        description=__doc__.split("\n\n")[1],
    )
    p.add_argument("--out", default=None, help="output folder (default runs/demo-<time>)")
    p.add_argument("--episodes", type=int, default=2, help="demonstrations per primitive")
    p.add_argument("--epochs", type=int, default=300, help="training epochs (default 300)")
    p.add_argument("--w", type=float, default=0.005, help="meta-prior w (default 0.005)")
    p.add_argument("--backend", default="fast", choices=("fast", "torch"),
                   help="training backend (default fast: the compiled kernels)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--play-steps", type=int, default=80,
                   help=f"generated steps to play ({defaults.BRAIN_HZ:g} Hz)")  # fmt: skip
    p.add_argument("--progress", action="store_true", default=None,
                   help="progress bars (stages, recording, training) even when stderr is not "
                   "a terminal")  # fmt: skip
    p.set_defaults(func=cmd_demo)
    return ()


STAGES = 6


class _Stages:
    """Stage headers on stdout and a bar of the stages done on stderr (robotctl.progress)."""

    def __init__(self, enabled: bool | None):
        from robotctl.progress import bar

        self.bar = bar(total=STAGES, desc="demo", unit=" stages", enabled=enabled)
        self.t = None

    def start(self, n: int, title: str) -> None:
        self.done()
        print(f"\n== [{n}/{STAGES}] {title}", flush=True)
        self.bar.set_description_str(f"demo [{n}/{STAGES}]")
        self.t = time.monotonic()

    def done(self) -> None:
        if self.t is not None:
            print(f"   {time.monotonic() - self.t:.1f} s", flush=True)
            self.bar.update(1)
            self.t = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.bar.close()


def _run(argv: list[str]) -> None:
    from robotctl.cli.main import main
    from robotctl.errors import RobotctlError

    print("$ robotctl " + " ".join(argv), flush=True)
    rc = main(argv)
    if rc != 0:
        raise RobotctlError(f"demo stopped: `robotctl {' '.join(argv)}` exited with {rc}")


def write_play_trajectory(generated: Path, out: Path, steps: int, joint_names) -> Path:
    """The first generated run's joint angles (X^pr, rad) as a `robotctl run` trajectory."""
    from brain.generate import load_generated

    X, _ = load_generated(generated)
    q = X[0, :steps, : len(joint_names)].astype(np.float64)
    t = np.arange(len(q)) * defaults.BRAIN_DT_S
    np.savez(out, t=t, q=q, joint_names=np.array(joint_names))
    return out


def cmd_demo(args: argparse.Namespace) -> int:
    from hil_sim import SimConfig, Simulator
    from robotctl.errors import RobotctlError
    from robotctl.progress import stdout_above_bars
    from robotctl.robot.config import load_robot_config

    if args.episodes < 1 or args.epochs < 1 or args.play_steps < 2:
        raise RobotctlError("--episodes and --epochs must be >= 1, --play-steps >= 2")
    out = Path(args.out or time.strftime("runs/demo-%Y%m%d-%H%M%S"))
    out.mkdir(parents=True, exist_ok=True)
    dataset = out / "demos"
    if dataset.exists():
        raise RobotctlError(f"{dataset} exists: choose another --out (nothing was changed)")
    seqs, ckpt, gen = out / "seqs_r1.npz", out / "r1.ckpt", out / "generated.npz"
    shown = ["--progress"] if args.progress else []  # the stages' own bars follow the demo's
    t_all = time.monotonic()

    with _Stages(args.progress) as stages, stdout_above_bars(args.progress):
        stages.start(1, "simulator up; what answers on each bus")
        with Simulator(SimConfig.default()) as sim:
            for name, port in sim.ports.items():
                _run(["scan", "--port", port, "--ids", "1-6,200"])
                print(f"   ({name} on {port})")

        stages.start(2, "record demonstrations: scripted operator on the master, OP2 #1 follows")
        _run(["teleop", "record", "--sim", "--master", "master", "--robot", "op2_1",
              "--dataset", str(dataset), "--label", "A,B,C", "--episodes", str(args.episodes),
              "--seed", str(args.seed), "--log-dir", str(out / "record_runlog"),
              *shown])  # fmt: skip

        stages.start(3, f"dataset summary and P-FSM training sequences ({defaults.PFSM})")
        _run(["dataset", "show", "--dataset", str(dataset), "--plot", str(out / "demos.png")])
        _run(["dataset", "compose", "--dataset", str(dataset), "--pfsm", defaults.PFSM,
              "--seed", str(args.seed), "--out", str(seqs)])  # fmt: skip

        stages.start(4, f"train a PV-RNN (w={args.w}, {args.epochs} epochs, {args.backend})")
        _run(["train", "--data", str(seqs), "--w", str(args.w), "--seed", str(args.seed),
              "--epochs", str(args.epochs), "--out", str(ckpt), "--backend", args.backend,
              "--checkpoint-every", str(max(args.epochs // 4, 1)), *shown])  # fmt: skip

        stages.start(5, "prior generation from the trained network")
        _run(["generate", "--ckpt", str(ckpt), "--sequence", "0", "--runs", "3",
              "--seed", str(args.seed), "--out", str(gen)])  # fmt: skip

        stages.start(6, "play the generated intention on OP2 #1 through the controller")
        robot = load_robot_config("op2_1")
        traj = write_play_trajectory(gen, out / "play.npz", args.play_steps, robot.joint_names)
        with Simulator(SimConfig.default()) as sim:
            _run(["run", "--robot", "op2_1", "--port", sim.ports["op2_1"], "--trajectory",
                  str(traj), "--log", str(out / "play_runlog")])  # fmt: skip
        stages.done()

    print(f"\ndemo done in {time.monotonic() - t_all:.0f} s; outputs in {out}/", flush=True)
    return 0


if __name__ == "__main__":
    from robotctl.cli.main import main

    sys.exit(main(["demo", *sys.argv[1:]]))
