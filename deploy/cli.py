"""`fame-deploy`: commands that touch a robot (argument parsing only)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from deploy.doctor import DoctorConfig
from deploy.factory import ROBOTS
from deploy.xarm.rehearse import FAULTS
from deploy.xarm.sim import XArmSimConfig
from fame.cliutil import guarded


def _latency(value: str) -> str | float:
    """--sim-latency: pause, measured or milliseconds -> the runner's value (seconds)."""
    if value in ("pause", "measured"):
        return value
    try:
        ms = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r} is not pause, measured or milliseconds") from None
    if ms < 0:
        raise argparse.ArgumentTypeError("a latency is >= 0 ms")
    return ms / 1000.0


def _policy_args(p: argparse.ArgumentParser, many: bool = False) -> None:
    """The options every policy-running command shares (`many`: --policy takes several, to compare them)."""
    from deploy.runner import ANCHORS, EXECUTIONS, PREFIX_MASKS, RunnerConfig

    d = RunnerConfig()
    if many:
        p.add_argument("--policy", required=True, nargs="+", metavar="POLICY",
                       help="a checkpoint folder or expert:scripted; several: each on the same draws, compared to "
                            "the first")  # fmt: skip
    else:
        p.add_argument("--policy", required=True,
                       help="a checkpoint folder (teacher, student, state policy), or expert:scripted (the mock's "
                            "scripted expert: the runner's ceiling)")  # fmt: skip
    p.add_argument("--runtime", choices=("torch", "onnx"), default="torch", help="onnx: the fame-distill export")
    p.add_argument("--steps", type=int, help="DDIM steps per chunk (default: the policy's)")
    p.add_argument("--action-horizon", type=int, metavar="N",
                   help="actions executed per chunk before the next replaces it (default: the policy's; fewer replan "
                   "more often)")  # fmt: skip
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument(
        "--threads",
        type=int,
        help="torch / ONNX Runtime threads (default: run on a wall clock: all cores but one, left to the "
        "servo loop; otherwise all)",
    )
    p.add_argument("--execution", choices=EXECUTIONS, default=d.execution,
                   help="slots: each action a target at its policy tick; splice: a chunk's actions as timed waypoints "
                   "the servo loop follows from the cycle the chunk arrives in (README: execution)")  # fmt: skip
    p.add_argument("--prefix", action="store_true",
                   help="with --execution splice: the sampler keeps the actions the arm runs while the chunk is "
                   "computed, and the rest of the chunk continues from them (Real-Time Chunking)")  # fmt: skip
    p.add_argument("--prefix-mask", choices=PREFIX_MASKS, default=d.prefix_mask,
                   help="with --prefix: soft keeps the delay's actions and pulls the rest of the overlap towards the "
                   "plan before (decaying); hard keeps only the delay's actions (README: execution)")  # fmt: skip
    p.add_argument("--fixed-horizon", action="store_true",
                   help="with --execution splice: run exactly --action-horizon actions a chunk (by default a plan "
                   "takes as many as cover twice the predicted delay, within what the policy predicts: with one "
                   "inference at a time a shorter chunk leaves the arm waiting)")  # fmt: skip
    p.add_argument("--anchor", choices=ANCHORS, default=d.anchor,
                   help="with --execution splice: a chunk's waypoints start from the reference commanded at its frame "
                   "(commanded: a learned policy's convention), or from the newest plan (plan: an oracle that "
                   "resumes its own plans, a chunk sampled with --prefix); auto: plan for those, else "
                   "commanded")  # fmt: skip
    p.add_argument("--sync", action="store_true", help="debugging: compute a chunk, run it whole, then the next")
    p.add_argument("--ensemble", type=float, nargs="?", const=0.01, metavar="K",
                   help="temporal ensembling of overlapping chunks (ACT's w = exp(-K i), K 0.01)")  # fmt: skip
    p.add_argument("--sim-latency", type=_latency, default=d.sim_latency,
                   help="simulated clock: pause (inference takes no time), measured, or MS per chunk")  # fmt: skip
    p.add_argument("--max-chunk-age", type=float, default=d.max_chunk_age, help="s; older actions stop the arm")
    p.add_argument("--seed", type=int, default=0)


RUN_HELP = "a policy drives the arm (mock or xArm6) for some episodes, each logged"
EVAL_HELP = "the paper's real-world protocol on the mock: success per context, Table II"


def _command(args: list[str]) -> str | None:
    """The subcommand a command line asks for: its first word that is not an option (-v, --help)."""
    return next((a for a in args if not a.startswith("-")), None)


def _add_run(sub: argparse._SubParsersAction) -> None:
    """`fame-deploy run`'s options."""
    from deploy.keys import KEY_SOURCES
    from deploy.run import RunConfig

    r = sub.add_parser("run", help=RUN_HELP)
    _policy_args(r)
    r.add_argument("--robot", choices=ROBOTS, default="mock")
    r.add_argument("--ip", help="the xArm controller's address")
    r.add_argument("--camera", default="mock", help="mock[:NAME] | opencv:N | opencv:PATH | realsense[:SERIAL]")
    r.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), help="camera frames (default: the policy's)")
    r.add_argument("--episodes", type=int, default=RunConfig.episodes)
    r.add_argument("--max-seconds", type=float, default=RunConfig.max_seconds, help="an episode ends here")
    r.add_argument("--vary", nargs="+", default=[], metavar="FACTOR", help="mock: scene factors drawn per episode")
    r.add_argument("--ood", action="store_true", help="mock: out-of-distribution task layouts")
    r.add_argument("--shadow", action="store_true", help="run camera, state and policy; the arm holds (log only)")
    r.add_argument("--record", metavar="OUT", help="the episode folder of the log (default runs/run-<time>)")
    r.add_argument("--clock", choices=("wall", "sim"), default="wall", help="mock: wall time or simulated time")
    r.add_argument("--calibration", help="calibration.json (`fame-calib handeye`) stored in each episode")
    r.add_argument("--reference-calibration", metavar="FILE",
                   help="camera_pose recorded as the camera's measured move since this calibration")  # fmt: skip
    r.add_argument(
        "--keys", choices=(*KEY_SOURCES, "none"), default="auto", help="where keys come from (none: no keys)"
    )


def _add_eval(sub: argparse._SubParsersAction) -> None:
    """`fame-deploy eval`'s options."""
    from deploy.evaluate import CONTEXTS, DeployEvalConfig

    e = sub.add_parser("eval", help=EVAL_HELP)
    _policy_args(e, many=True)
    e.add_argument("--robot", choices=("mock",), default="mock", help="the protocol runs on the mock only")
    e.add_argument("--episodes", type=int, default=DeployEvalConfig.episodes_id, help="ID episodes per context")
    e.add_argument("--episodes-ood", type=int, default=DeployEvalConfig.episodes_ood, help="OOD episodes per context")
    e.add_argument(
        "--vary", nargs="+", metavar="CONTEXT", choices=tuple(CONTEXTS), help="contexts (default Table II's three)"
    )
    e.add_argument("--ood", action="store_true", help="only the OOD layouts")
    e.add_argument("--max-seconds", type=float, default=DeployEvalConfig.max_seconds)
    e.add_argument("--out", required=True,
                   help="folder for eval.json, eval.md and the episodes (several policies: a folder each, and "
                   "compare.json, compare.md)")  # fmt: skip
    e.add_argument("--restart", action="store_true",
                   help="evaluate afresh OUT's cells of another policy or protocol (default: refuse)")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """`fame-deploy`'s entry point; returns the exit status."""
    ap = argparse.ArgumentParser(prog="fame-deploy", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("doctor", help="pre-flight check: connection, FK vs the robot's TCP, the servo loop's timing")
    d.add_argument("--robot", choices=ROBOTS, default="mock")
    d.add_argument("--ip", help="the xArm controller's address")
    d.add_argument("--seconds", type=float, default=DoctorConfig.seconds, help="how long to hold position in the loop")
    d.add_argument("--move", action="store_true", help="also move 2 cm up and back (keep the space above clear)")
    d.add_argument("--rate", type=float, help="servo rate in Hz (default: the robot's, 250 mock, 200 xarm)")
    d.add_argument("--set-tcp-offset", action="store_true",
                   help="xarm: when the controller's TCP offset differs from the kit's, offer to set it")  # fmt: skip
    d.add_argument("--yes", action="store_true", help="answer yes to the doctor's questions (--set-tcp-offset)")
    d.add_argument("--calibration", help="also check the camera against this calibration.json (fame-calib check)")
    d.add_argument("--camera", help="--calibration: the camera (default: the calibration's)")
    x = sub.add_parser("xarm-sim", help="a simulated xArm6 controller the real SDK drives (rehearse on a laptop)")
    x.add_argument("--transport", choices=("uds", "tcp"), default="uds",
                   help="uds: the SDK's Unix socket, any --ip reaches it; tcp: a loopback address")  # fmt: skip
    x.add_argument("--host", default="127.0.0.1", help="tcp: the loopback address to listen on")
    x.add_argument("--port", type=int, default=15020, help="tcp: the command port (the SDK's 502 needs root)")
    x.add_argument("--seconds", type=float, help="stop after this long (default: the lifetime, an hour)")
    x.add_argument("--serial", default=XArmSimConfig.serial, help="robot serial (digits 1305+: narrower limits)")
    x.add_argument("--tcp-offset-mm", type=float, default=XArmSimConfig.tcp_offset[2],
                   help="the controller's TCP offset along the flange (0: not set up for the gripper)")  # fmt: skip
    x.add_argument("--fault", action="append", default=[], metavar="KIND[=VALUE]@S",
                   help="a fault at S seconds: " + "; ".join(f"{k}: {v[0]}" for k, v in FAULTS.items()))  # fmt: skip
    x.add_argument("program", nargs=argparse.REMAINDER,
                   help="-- fame-teleop|fame-deploy ARGS: run that command in this process (the mock camera then "
                   "renders the simulated arm)")  # fmt: skip
    # run and eval take their defaults from the policy runner, which imports torch (seconds): their options are built
    # only for the command asked for, so doctor, xarm-sim and --help start without it.
    command = _command(sys.argv[1:] if argv is None else argv)
    for name, add, text in (("run", _add_run, RUN_HELP), ("eval", _add_eval, EVAL_HELP)):
        if command == name:
            add(sub)
        else:
            sub.add_parser(name, help=text, add_help=False)
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if a.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    kept = {
        "run": "interrupted (the robot was stopped); the episodes logged so far are kept",
        "eval": "interrupted (the robot was stopped); finished cells are kept: rerun the same command to resume",
    }
    return guarded("fame-deploy", lambda: _run(a), kept.get(a.command, "interrupted (the robot was stopped)"))


def _run(a: argparse.Namespace) -> int:
    if a.command == "doctor":
        from deploy.doctor import run_doctor
        from deploy.factory import make_robot

        confirm = None
        if a.set_tcp_offset:
            confirm = (lambda q: True) if a.yes else (lambda q: input(f"{q} [y/N] ").strip().lower() in ("y", "yes"))
        report = run_doctor(make_robot(a.robot, a.ip, rate=a.rate), a.seconds, a.move, set_tcp_offset=confirm)
        print(report.text())
        moved = False
        if a.calibration:  # the camera check lives in calib (it needs the board); the doctor only asks for it
            from calib.commands import check_command

            print("camera: checking against", a.calibration)
            moved = check_command(a.calibration, a.robot, a.ip, a.camera, stream=sys.stdout).moved
        return 0 if report.ok and not moved else 1
    if a.command == "xarm-sim":
        from deploy.xarm.rehearse import ScheduledFault, rehearse

        tcp = (0.0, 0.0, a.tcp_offset_mm, 0.0, 0.0, 0.0)
        port = a.port if a.transport == "tcp" else XArmSimConfig.control_port  # uds: the SDK's own port's socket
        cfg = XArmSimConfig(transport=a.transport, host=a.host, control_port=port, serial=a.serial, tcp_offset=tcp)
        return rehearse(cfg, [ScheduledFault.parse(f) for f in a.fault], a.program, a.seconds)
    from deploy.runner import RunnerConfig

    runner = RunnerConfig(
        steps=a.steps,
        action_horizon=a.action_horizon,
        sync=a.sync,
        ensemble=a.ensemble,
        execution=a.execution,
        prefix=a.prefix,
        prefix_mask=a.prefix_mask,
        fixed_horizon=a.fixed_horizon,
        anchor=a.anchor,
        sim_latency=a.sim_latency,
        shadow=getattr(a, "shadow", False),
        max_chunk_age=a.max_chunk_age,
        seed=a.seed,
    )
    if a.command == "run":
        from deploy.run import RunConfig, default_out, report_line, run
        from deploy.runner import RunStopped
        from deploy.session import load_calibration

        out = a.record or default_out()
        reference = load_calibration(a.reference_calibration, "--reference-calibration")
        cfg = RunConfig(out=out, episodes=a.episodes, max_seconds=a.max_seconds, vary=tuple(a.vary), ood=a.ood,
                        seed=a.seed, runner=runner, calibration=load_calibration(a.calibration),
                        reference_calibration=reference)  # fmt: skip
        try:
            results = run(a.policy, cfg, a.robot, a.ip, a.camera, a.runtime, a.device, a.threads, a.clock,
                          None if a.keys == "none" else a.keys, tuple(a.size) if a.size else None)  # fmt: skip
        except RunStopped as e:
            print(f"fame-deploy: the arm was stopped: {e}; the episode is kept in {out}, marked incomplete",
                  file=sys.stderr)  # fmt: skip
            return 3
        print(report_line(results))
        print(f"logged to {out} (open the files in Foxglove, or `fame-teleop info {out}`)")
        return 0
    if a.command == "eval":
        import torch

        from deploy.evaluate import TABLE_II_CONTEXTS, DeployEvalConfig, compare_on_mock, evaluate_policy

        if a.threads:
            torch.set_num_threads(a.threads)
        cfg = DeployEvalConfig(
            out=a.out,
            contexts=tuple(a.vary) if a.vary else TABLE_II_CONTEXTS,
            episodes_id=0 if a.ood else a.episodes,
            episodes_ood=a.episodes_ood,
            seed=a.seed,
            max_seconds=a.max_seconds,
            runner=runner,
        )
        if len(a.policy) > 1:
            compare_on_mock(a.policy, cfg, a.runtime, a.device, a.threads, a.restart)
            print((Path(a.out) / "compare.md").read_text())
            print(f"written to {a.out}/compare.json and compare.md (each policy's evaluation in its folder there)")
            return 0
        result = evaluate_policy(a.policy[0], cfg, a.runtime, a.device, a.threads, a.restart)
        print((Path(a.out) / "eval.md").read_text())
        kept = f" ({len(result['kept_cells'])} cells kept from before)" if result["kept_cells"] else ""
        print(f"average success {100 * result['average']:.0f} %{kept}; written to {a.out}/eval.json and eval.md")
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
