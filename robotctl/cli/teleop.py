"""`robotctl teleop record|recover` and `robotctl dataset compose|show`."""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time

from robotctl import defaults
from robotctl.control.safety import SafetySettings
from teleop.errors import TeleopError


def register(sub) -> tuple[type[BaseException], ...]:
    tp = sub.add_parser("teleop", help="record master-controller demonstrations")
    tsub = tp.add_subparsers(dest="teleop_command", metavar="SUBCOMMAND")
    tsub.required = True
    r = tsub.add_parser(
        "record",
        help="drive an OP2 from the master controller and record labelled episodes",
        description="Record demonstrations: the master (torque off) drives the OP2 through the "
        "controller (limits, slew and safety apply); every servo-rate frame is journaled and "
        "each episode committed to a LeRobot v3 dataset. Without --duration an episode starts "
        "and stops with Enter.",
    )
    r.add_argument("--master", required=True, help="master controller config (path or name)")
    r.add_argument("--robot", required=True, help="OP2 config (path or name)")
    r.add_argument("--dataset", required=True, help="dataset directory (created if absent)")
    r.add_argument("--label", default="A", help="primitive label A, B or C (with --sim: A,B,C)")
    r.add_argument("--duration", type=float, help="episode length in s (default: Enter to stop)")
    r.add_argument("--episodes", type=int, default=1, help="episodes per label (default 1)")
    r.add_argument("--sim", action="store_true", help="start the simulator and let the "
                   "scripted operator move the master (unattended)")  # fmt: skip
    r.add_argument("--seed", type=int, default=0, help="scripted operator's seed (--sim)")
    r.add_argument("--robot-port", help="override the OP2 config's port (path or sim:NAME)")
    r.add_argument("--master-port", help="override the master config's port")
    r.add_argument("--log-dir", help="also write the controller's run log here")
    r.add_argument("--no-pid", action="store_true", help="servo position control only")
    r.add_argument("--bus-margin-ms", type=float,
                   help="status-packet timeout margin of both buses (default: the bus's own; "
                   "raise it on a heavily loaded machine)")  # fmt: skip
    r.add_argument("--bus-timeout", type=float, default=SafetySettings().bus_timeout_s,
                   help="watchdog: torque off when a servo is silent this long "
                   "(s, %(default)s)")  # fmt: skip
    r.add_argument("--progress", action="store_true", default=None,
                   help="show the recording line even when stderr is not a terminal")  # fmt: skip
    r.set_defaults(func=cmd_record)

    v = tsub.add_parser("recover", help="commit (or --discard) an interrupted episode's journal")
    v.add_argument("--dataset", required=True)
    v.add_argument("--discard", action="store_true", help="drop the journal instead")
    v.set_defaults(func=cmd_recover)

    dp = sub.add_parser("dataset", help="inspect datasets and compose training sequences")
    dsub = dp.add_subparsers(dest="dataset_command", metavar="SUBCOMMAND")
    dsub.required = True
    c = dsub.add_parser("compose", help="P-FSM training sequences from recorded episodes")
    c.add_argument("--dataset", required=True)
    c.add_argument("--pfsm", required=True, help="A20B80C or A80B20C (A<pB>B<pC>C)")
    c.add_argument("--length", type=int, default=defaults.SEQUENCE_STEPS,
                   help="steps per sequence (default %(default)s)")  # fmt: skip
    c.add_argument("--samples", type=int, default=defaults.N_SEQUENCES,
                   help="number of sequences (default %(default)s)")  # fmt: skip
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--out", required=True, help="sequences file (.npz)")
    c.add_argument("--source", default="observation.state",
                   choices=("observation.state", "action", "observation.master"),
                   help="which joints are X^pr (default: the OP2's measured joints)")  # fmt: skip
    c.set_defaults(func=cmd_compose)
    s = dsub.add_parser("show", help="summary of a dataset, optionally a PNG plot")
    s.add_argument("--dataset", required=True)
    s.add_argument("--plot", metavar="FILE.png",
                   help="write a PNG plot of the brain view per primitive")  # fmt: skip
    s.set_defaults(func=cmd_show)
    return (TeleopError,)


def _labels(spec: str, sim: bool) -> list[str]:
    from teleop.schema import check_label

    labels = [x.strip() for x in spec.split(",")] if sim else [spec]
    return [check_label(x, "--label") for x in labels]


class _RecordingStatus:
    """Recorder.record's status(elapsed, frames): a progress bar per episode on stderr with
    the frames journaled so far, the time and the frame rate (125/s when the loop keeps up)."""

    def __init__(self, enabled: bool | None):
        self.enabled = enabled
        self._bar = None
        self._elapsed = 0.0

    def __call__(self, elapsed: float, frames: int) -> None:
        from robotctl import progress

        if self._bar is None or elapsed < self._elapsed:  # a new episode
            self.close()
            # time and rate from the recorder's clock: the bar is closed after the commit
            fmt = "{desc}: {n} frames journaled{postfix}"
            self._bar = progress.bar(desc="  recording", enabled=self.enabled, bar_format=fmt)
        self._elapsed = elapsed
        rate = frames / elapsed if elapsed > 0 else 0.0
        self._bar.set_postfix_str(f"{elapsed:.1f} s, {rate:.0f} frames/s", refresh=False)
        self._bar.update(frames - self._bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def _report(out, status: _RecordingStatus) -> None:
    ep = out.episode
    status.close()
    print(
        f"episode {ep.index} ({ep.label}): {ep.length} frames, {ep.duration_s:.2f} s, {out.action}"
    )


class _EnterKey:
    """Enter presses from a reader thread, so the main thread never blocks in input() and an
    e-stop (SIGINT/SIGTERM, seen through Recorder.check) ends the session at once."""

    def __init__(self):
        self._ev = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        while sys.stdin.readline():
            self._ev.set()
        self._ev.set()  # end of input counts as a last press

    def pressed(self) -> bool:
        if self._ev.is_set():
            self._ev.clear()
            return True
        return False

    def wait(self, check) -> None:
        while not self.pressed():
            check()
            time.sleep(0.05)


def cmd_record(args: argparse.Namespace) -> int:
    from robotctl.robot.config import load_robot_config
    from teleop.errors import EpisodeTooShort
    from teleop.recorder import Recorder, RecordSettings
    from teleop.session import MIN_DURATION_S

    labels = _labels(args.label, args.sim)
    if args.duration is not None and args.duration < MIN_DURATION_S:
        raise TeleopError(
            f"--duration {args.duration} s: an episode needs at least {MIN_DURATION_S:.1f} s"
        )
    if args.episodes < 1:
        raise TeleopError(f"--episodes must be >= 1, got {args.episodes}")
    robot = load_robot_config(args.robot)
    master = load_robot_config(args.master)
    margin = args.bus_margin_ms / 1e3 if args.bus_margin_ms is not None else None
    settings = RecordSettings(
        use_pid=not args.no_pid,
        bus_margin_s=margin,
        safety=SafetySettings(bus_timeout_s=args.bus_timeout),
    )
    status = _RecordingStatus(args.progress)
    if args.sim:
        return _record_sim(args, labels, robot, master, settings, status)
    rec = Recorder(
        args.dataset, robot, master, args.robot_port, args.master_port, settings, args.log_dir
    )
    rec.controller.estop.install_signal_handlers()
    try:
        rec.start()
        err = rec.align()
        print(f"{robot.name} follows the master (worst joint error {math.degrees(err):.1f} deg)")
        keys = _EnterKey() if args.duration is None else None
        for _ in range(args.episodes):
            for label in labels:
                while True:
                    stop = None
                    if keys is not None:
                        print(f"episode {label}: press Enter to start, Enter again to stop",
                              flush=True)  # fmt: skip
                        keys.wait(rec.check)
                        stop = keys.pressed
                    try:
                        out = rec.record(label, args.duration or float("inf"), stop, status)
                        _report(out, status)
                        break
                    except EpisodeTooShort as e:  # the operator stopped too early: again
                        status.close()
                        print(e, file=sys.stderr, flush=True)
    finally:
        status.close()
        problems = rec.close()
        rec.controller.estop.restore_signal_handlers()
        for p in problems:
            print(f"warning: {p}", file=sys.stderr)
        _pending_hint(args.dataset)
    return 0


def _pending_hint(root) -> None:
    from teleop.dataset import Dataset

    try:
        pending = Dataset.open(root).pending_journals()
    except TeleopError:
        return
    for p in pending:
        print(
            f"\nthe interrupted episode is journaled in {p}: `robotctl teleop recover "
            f"--dataset {root}` commits it (--discard drops it)",
            file=sys.stderr,
        )


def _record_sim(args, labels, robot, master, settings, status) -> int:
    from robotctl.cli.simrecord import record_with_scripted_operator

    def report(item) -> None:
        if isinstance(item, str):
            print(item, file=sys.stderr if item.startswith("warning") else sys.stdout)
        else:
            _report(item, status)

    try:
        record_with_scripted_operator(
            args.dataset, robot, master, labels, args.episodes, args.seed, args.duration,
            settings, args.log_dir, report=report, status=status,
        )  # fmt: skip
    finally:
        status.close()
        _pending_hint(args.dataset)
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    from teleop.session import recover

    outs = recover(args.dataset, discard=args.discard)
    if not outs:
        print(f"{args.dataset}: no interrupted episode to recover")
    for o in outs:
        extra = f", {o.bytes_dropped} torn bytes dropped" if o.bytes_dropped else ""
        ep = f" as episode {o.episode.index} ({o.episode.label})" if o.episode else ""
        print(f"{o.journal.name}: {o.frames_journaled} frames journaled, {o.action}{ep}{extra}")
    return 0


def cmd_compose(args: argparse.Namespace) -> int:
    from teleop.compose import compose_dataset
    from teleop.dataset import Dataset

    ds = Dataset.open(args.dataset)
    t0 = time.monotonic()
    X, recipe = compose_dataset(
        ds, args.pfsm, args.length, args.samples, args.seed, args.out, source=args.source
    )
    labs = [c[0] for ch in recipe["chains"] for c in ch]
    share = {k: labs.count(k) for k in "ABC"}
    print(
        f"{args.out}: {X.shape[0]} sequences x {X.shape[1]} steps x {X.shape[2]} dims from "
        f"{recipe['dataset_episodes']} episodes ({args.pfsm}; primitives drawn {share}) "
        f"in {time.monotonic() - t0:.1f} s"
    )
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from teleop.dataset import Dataset
    from teleop.show import plot, summary

    ds = Dataset.open(args.dataset)
    print(summary(ds))
    if args.plot:
        print(f"plot: {plot(ds, args.plot)}")
    return 0
