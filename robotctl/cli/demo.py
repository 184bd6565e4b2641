"""`robotctl demo`: the main job, end to end on the simulated servo bus.

Every stage runs through the same CLI entry point a user types, so the demo exercises the real
paths (wire protocol, controller, recorder, dataset, training, generation, the live dyad) and
nothing else:

1. scan: start the simulator, list what answers on each robot's bus;
2. record: the scripted operator moves the master through A, B, C; the recorder drives
   OP2 #1 through the controller and commits each demonstration to a LeRobot v3 dataset;
3. show + compose: summary and plot; from the same episodes, P-FSM training sequences for
   R1 (A20B80C) and for R2 (A80B20C);
4. train R1: a PV-RNN on A20B80C with a small meta-prior (short run; `robotctl train` for
   the real one);
5. train R2: a PV-RNN on A80B20C with a large meta-prior;
6. generate: prior generation from both networks;
7. dyad: the two OP2s on the simulator, each driven live by its brain (R1 on OP2 #1, R2 on
   OP2 #2) through its servo-rate buffer, limits, slew and safety, each watching the other;
8. report: the dyad's summary table and figures.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from robotctl import defaults

# The two brains of the study: R1 on A20B80C, R2 on A80B20C, with these meta-priors of the
# bottom layer by default (the layers above get 10w, 100w).
PFSM_R1, PFSM_R2 = "A20B80C", "A80B20C"
W_R1, W_R2 = 0.005, 3.4
DYAD_DURATION_S = 20.0


def register(sub) -> tuple[type[BaseException], ...]:
    p = sub.add_parser(
        "demo",
        help="the main job end to end on the simulated bus (record, train two brains, "
        "generate, live dyad, report)",
        description=__doc__.split("\n\n")[1],
    )
    p.add_argument("--out", default=None, help="output folder (default runs/demo-<time>)")
    p.add_argument("--episodes", type=int, default=2, help="demonstrations per primitive")
    p.add_argument("--epochs", type=int, default=300,
                   help="training epochs of each network (default 300)")  # fmt: skip
    p.add_argument("--w1", type=float, default=W_R1,
                   help=f"R1's meta-prior w (default {W_R1})")  # fmt: skip
    p.add_argument("--w2", type=float, default=W_R2,
                   help=f"R2's meta-prior w (default {W_R2})")  # fmt: skip
    p.add_argument("--backend", default="fast", choices=("fast", "torch"),
                   help="training backend (default fast: the compiled kernels)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dyad-duration", type=float, default=DYAD_DURATION_S,
                   help=f"s of live dyad (default {DYAD_DURATION_S:g})")  # fmt: skip
    p.add_argument("--dyad-iterations", type=int, default=defaults.ITERATIONS,
                   help="inference iterations per brain step in the dyad (default "
                   f"{defaults.ITERATIONS}, the study's)")  # fmt: skip
    p.add_argument("--progress", action="store_true", default=None,
                   help="progress bars (stages, recording, training) even when stderr is not "
                   "a terminal")  # fmt: skip
    p.set_defaults(func=cmd_demo)
    return ()


STAGES = 8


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


def cmd_demo(args: argparse.Namespace) -> int:
    from hil_sim import SimConfig, Simulator
    from robotctl.errors import RobotctlError
    from robotctl.progress import stdout_above_bars

    if args.episodes < 1 or args.epochs < 1 or args.dyad_iterations < 1:
        raise RobotctlError("--episodes, --epochs and --dyad-iterations must be >= 1")
    if not args.dyad_duration > 0:
        raise RobotctlError(f"--dyad-duration must be > 0 s, got {args.dyad_duration}")
    out = Path(args.out or time.strftime("runs/demo-%Y%m%d-%H%M%S"))
    out.mkdir(parents=True, exist_ok=True)
    dataset, dyad = out / "demos", out / "dyad"
    for p in (dataset, dyad):
        if p.exists():
            raise RobotctlError(f"{p} exists: choose another --out (nothing was changed)")
    brains = [
        # (name, P-FSM, meta-prior, sequences, checkpoint, generated)
        ("R1", PFSM_R1, args.w1, out / "seqs_r1.npz", out / "r1.ckpt", out / "generated_r1.npz"),
        ("R2", PFSM_R2, args.w2, out / "seqs_r2.npz", out / "r2.ckpt", out / "generated_r2.npz"),
    ]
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

        stages.start(3, f"dataset summary; P-FSM training sequences {PFSM_R1} (R1), "
                        f"{PFSM_R2} (R2)")  # fmt: skip
        _run(["dataset", "show", "--dataset", str(dataset), "--plot", str(out / "demos.png")])
        for _, pfsm, _, seqs, _, _ in brains:
            _run(["dataset", "compose", "--dataset", str(dataset), "--pfsm", pfsm,
                  "--seed", str(args.seed), "--out", str(seqs)])  # fmt: skip

        for n, (name, pfsm, w, seqs, ckpt, _) in enumerate(brains, start=4):
            stages.start(n, f"train {name} on {pfsm} (w={w:g}, {args.epochs} epochs, "
                            f"{args.backend})")  # fmt: skip
            _run(["train", "--data", str(seqs), "--w", str(w), "--seed", str(args.seed),
                  "--epochs", str(args.epochs), "--out", str(ckpt), "--backend", args.backend,
                  "--checkpoint-every", str(max(args.epochs // 4, 1)), *shown])  # fmt: skip

        stages.start(6, "prior generation from both networks")
        for _, _, _, _, ckpt, gen in brains:
            _run(["generate", "--ckpt", str(ckpt), "--sequence", "0", "--runs", "3",
                  "--seed", str(args.seed), "--out", str(gen)])  # fmt: skip

        stages.start(7, f"live dyad on the simulator for {args.dyad_duration:g} s: R1 drives "
                        "OP2 #1, R2 drives OP2 #2, each sees the other")  # fmt: skip
        _run(["dyad", "--sim", "--r1", str(brains[0][4]), "--r2", str(brains[1][4]),
              "--robot1", "op2_1", "--robot2", "op2_2", "--duration", str(args.dyad_duration),
              "--iterations", str(args.dyad_iterations), "--seed1", str(args.seed),
              "--seed2", str(args.seed + 1), "--out", str(dyad),
              *(["--status"] if args.progress else [])])  # fmt: skip

        stages.start(8, "the dyad's report: summary table and figures")
        _run(["dyad", "report", str(dyad)])
        stages.done()

    print(f"\ndemo done in {time.monotonic() - t_all:.0f} s; outputs in {out}/", flush=True)
    return 0


if __name__ == "__main__":
    from robotctl.cli.main import main

    sys.exit(main(["demo", *sys.argv[1:]]))
