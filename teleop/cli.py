"""`fame-teleop`: record demonstrations (keyboard or scripted expert), replay them on the mock, inspect a folder."""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import json
import logging
import signal
import sys
from pathlib import Path

import fame.startup  # noqa: F401  (first of the kit: Ctrl-C while the command starts ends it quietly)
from fame.cliutil import guarded


def _factor(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--factor takes NAME=VALUE, got {text!r}")
    name, value = text.split("=", 1)
    try:
        return name, json.loads(value)
    except json.JSONDecodeError:
        return name, value  # a plain word, e.g. table_texture=dark_oak


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--size takes WIDTHxHEIGHT, e.g. 320x240, got {text!r}") from e
    return w, h


def main(argv: list[str] | None = None) -> int:
    """`fame-teleop`'s entry point; returns the exit status."""
    from deploy.factory import ROBOTS
    from deploy.keys import KEY_SOURCES
    from teleop.record import RecordConfig
    from teleop.run import RecordSetup

    defaults, setup = RecordConfig(out=""), RecordSetup()
    ap = argparse.ArgumentParser(prog="fame-teleop", description=__doc__.splitlines()[0])
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("record", help="record demonstrations into DIR (one episode file per episode)")
    r.add_argument("--robot", choices=ROBOTS, default=setup.robot)
    r.add_argument("--ip", help="the xArm controller's address")
    r.add_argument("--camera", default=setup.camera, help="mock[:NAME] | opencv:N | opencv:PATH | realsense[:SERIAL]")
    r.add_argument(
        "--size", type=_size, default=setup.size, help="camera frame size WIDTHxHEIGHT (default %(default)s)"
    )
    r.add_argument("--out", required=True)
    r.add_argument("--episodes", type=int, default=defaults.episodes)
    r.add_argument("--task", default=defaults.task)
    r.add_argument("--factor", type=_factor, action="append", default=[], metavar="NAME=VALUE",
                   help="a value recorded in each episode's metadata (the mock applies JSON objects)")  # fmt: skip
    r.add_argument("--vary", nargs="+", default=[],
                   help="mock: scene factors drawn per episode (camera_pose, table_texture, lighting)")  # fmt: skip
    r.add_argument("--vary-sizes", type=int, nargs="+", default=[], metavar="I",
                   help="each episode varies a random subset of I of the --vary factors, I drawn from these "
                   "(the paper's D_multi, e.g. 2 3)")  # fmt: skip
    r.add_argument("--split", choices=["train", "eval"], default=defaults.split, help="which range --vary draws from")
    r.add_argument("--ood", action="store_true", help="mock: workpieces outside the training region, drawer shifted")
    r.add_argument("--expert", choices=["scripted"], help="the scripted expert instead of the keyboard (mock only)")
    r.add_argument("--keys", choices=KEY_SOURCES, default=setup.keys)
    r.add_argument("--rate", type=float, default=defaults.rate_hz, help="recording rate, Hz")
    r.add_argument("--yaw", action="store_true", help="actions carry a fifth entry, a TCP yaw change (keys q/e)")
    r.add_argument("--max-seconds", type=float, default=defaults.max_seconds)
    r.add_argument("--on-interrupt", choices=["keep", "discard"], default=None,
                   help="Ctrl-C or an error mid-episode: keep it (closed, marked incomplete; the keyboard's default) "
                   "or delete it (the expert's default)")  # fmt: skip
    r.add_argument("--seed", type=int, default=None, help="for reproducible layouts and factor draws (default: random)")
    r.add_argument("--calibration", help="calibration.json (`fame-calib handeye`) stored in each episode")
    r.add_argument("--reference-calibration", metavar="FILE",
                   help="camera_pose recorded as the camera's measured move since this calibration")  # fmt: skip
    p = sub.add_parser("replay", help="re-execute an episode's actions on the mock; report tracking and success")
    p.add_argument("episode")
    p.add_argument("--robot", choices=["mock"], default="mock")
    i = sub.add_parser("info", help="a table of a folder's episodes and the problems found; --sheets writes PNGs")
    i.add_argument("folder")
    i.add_argument("--sheets", action="store_true", help="write a contact sheet per episode to FOLDER/contact_sheets")
    i.add_argument(
        "--foxglove",
        action="store_true",
        help="write a Foxglove layout for these episodes into FOLDER; say how to open",
    )
    # The twin's options take their defaults from the training stack (seconds of imports): built only when asked for.
    args = sys.argv[1:] if argv is None else argv
    if "twin" in args:
        _add_twin(sub)
    else:
        sub.add_parser("twin", help=TWIN_HELP, add_help=False)
    _add_lerobot(sub)
    a = ap.parse_args(argv)
    with contextlib.suppress(AttributeError, OSError, ValueError):  # no real stderr (captured): no dumps
        faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 PID` shows where a session is stuck
    logging.basicConfig(level=logging.INFO if a.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    done = (
        "interrupted; nothing was written (rerun to start again)"
        if a.command in ("export", "import")
        else "interrupted; every finished episode is saved"
    )
    return guarded("fame-teleop", lambda: _run(a), done)


TWIN_HELP = (
    "a FAME teacher on the cell's twin: the scripted expert records D0, D1-D3 and Dmulti on the mock, then warm-up, "
    "adapters, gate, and Table II on the mock (rerun to resume; fame-teleop twin --help)"
)


def _add_twin(sub: argparse._SubParsersAction) -> None:
    """`fame-teleop twin`: the FAME teacher on the cell's twin (its options)."""
    from deploy.evaluate import CONTEXTS, DeployEvalConfig
    from fame.cliutil import add_policy_args, add_train_args
    from fame.train import TrainConfig
    from teleop.twin import DATASETS, TWIN_ENV, TwinConfig

    tw, ev = TwinConfig(), DeployEvalConfig(out="")
    t = sub.add_parser("twin", help=TWIN_HELP, description=f"{TWIN_HELP} ({TWIN_ENV}: {', '.join(DATASETS)})")
    t.add_argument("--out", required=True, help="run directory: data/, warmup/, adapters/, moe/, eval/")
    t.add_argument("--episodes", type=int, default=tw.episodes, help="demonstrations per dataset")
    t.add_argument("--size", type=_size, default=tw.size, help="recorded frames WIDTHxHEIGHT (default %(default)s)")
    for phase in ("warmup", "adapter", "moe"):
        t.add_argument(f"--epochs-{phase}", type=int, default=None, help=f"epochs of the {phase} phase (--epochs)")
    g = t.add_argument_group("evaluation (Table II on the mock)")
    g.add_argument("--contexts", nargs="+", choices=tuple(CONTEXTS), default=list(ev.contexts))
    g.add_argument("--eval-id", type=int, default=ev.episodes_id, help="in-distribution episodes per context")
    g.add_argument("--eval-ood", type=int, default=ev.episodes_ood, help="out-of-distribution episodes per context")
    g.add_argument("--eval-max-seconds", type=float, default=tw.evaluation.max_seconds, help="per evaluation episode")
    add_policy_args(t, camera_default="realsense")
    add_train_args(t, TrainConfig())


def _add_lerobot(sub: argparse._SubParsersAction) -> None:
    """`fame-teleop export` and `fame-teleop import`: LeRobot datasets out and in (their options)."""
    from teleop.lerobot.export import ExportConfig
    from teleop.lerobot.importer import PRESETS
    from teleop.lerobot.video import CODEC_NAMES

    e = sub.add_parser("export", help="a folder of episodes as a LeRobot dataset (format v3.0: parquet + MP4)")
    e.add_argument("--format", choices=["lerobot"], required=True)
    e.add_argument("episodes", help="a folder of the kit's episodes")
    e.add_argument("out", help="the dataset folder to write")
    e.add_argument("--fps", type=int, default=ExportConfig.fps,
                   help="frames per second (default: the recording rate; a divisor of it keeps every n-th frame "
                   "and adds up the actions in between)")  # fmt: skip
    e.add_argument("--codec", choices=sorted(CODEC_NAMES), default=ExportConfig.codec, help="video encoder")
    e.add_argument("--camera-key", help="the video's feature name (default observation.images.<camera>)")
    e.add_argument("--include-incomplete", action="store_true", help="export interrupted episodes too")
    e.add_argument("--overwrite", action="store_true")
    from teleop.lerobot import mapping

    i = sub.add_parser("import", help="a LeRobot dataset (format v3.0) as the kit's episodes",
                       description=mapping.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    i.add_argument("--format", choices=["lerobot"], required=True)
    i.add_argument("dataset", help="the LeRobot dataset folder (with meta/info.json)")
    i.add_argument("out", help="the folder of episodes to write")
    i.add_argument("--camera", help="the image or video feature to use (needed when there are several)")
    i.add_argument("--state-map", metavar="MAP",
                   help="how the state becomes the kit's proprio, e.g. 'position=fk(observation.state[0:6]),"
                   f"gripper=observation.state[6]@0:1', or a preset ({', '.join(PRESETS)})")  # fmt: skip
    i.add_argument("--action-map", metavar="MAP",
                   help="how the action becomes the kit's action, e.g. 'delta=next,gripper=action[6]@0:1'")  # fmt: skip
    i.add_argument("--overwrite", action="store_true")


def _lerobot(a: argparse.Namespace) -> int:
    if a.command == "export":
        from teleop.lerobot.export import ExportConfig, export_lerobot

        cfg = ExportConfig(fps=a.fps, codec=a.codec, camera_key=a.camera_key,
                           include_incomplete=a.include_incomplete, overwrite=a.overwrite)  # fmt: skip
        r = export_lerobot(a.episodes, a.out, cfg)
        for line in r.skipped:
            print("left out:", line)
        print(f"wrote {r.root}: LeRobot v3.0, {r.episodes} episodes, {r.frames} frames at {r.fps} fps")
        return 0
    from teleop.lerobot.importer import ImportConfig, import_lerobot

    cfg = ImportConfig(camera=a.camera, state_map=a.state_map, action_map=a.action_map, overwrite=a.overwrite)
    r = import_lerobot(a.dataset, a.out, cfg)
    print(f"wrote {r.out}: {r.episodes} episodes, {r.frames} frames from {r.camera}; columns read as {r.mapping}")
    print(f"look at them: fame-teleop info {r.out}")
    return 0


def _twin(a: argparse.Namespace) -> int:
    from deploy.evaluate import DeployEvalConfig, table_ii
    from fame.cliutil import policy_config, train_config
    from fame.train import TrainConfig
    from teleop.twin import TwinConfig, run_twin

    twin = TwinConfig(
        episodes=a.episodes,
        epochs_warmup=a.epochs_warmup,
        epochs_adapter=a.epochs_adapter,
        epochs_moe=a.epochs_moe,
        size=a.size,
        evaluation=DeployEvalConfig(
            out="",
            contexts=tuple(a.contexts),
            episodes_id=a.eval_id,
            episodes_ood=a.eval_ood,
            max_seconds=a.eval_max_seconds,
        ),
    )
    result = run_twin(policy_config(a), a.out, train_config(a, TrainConfig()), twin)
    print(table_ii(result, "FAME (twin teacher)"))
    print(f"written: {a.out}/eval/eval.json; the report: fame-train report {a.out}")
    return 0


def _run(a: argparse.Namespace) -> int:
    if a.command in ("export", "import"):
        return _lerobot(a)
    if a.command == "twin":
        return _twin(a)
    if a.command == "info":
        from teleop.info import contact_sheet, format_table, incomplete_note, summarise_folder

        rows = summarise_folder(a.folder)
        print(format_table(rows))
        note = incomplete_note(a.folder)
        if note:
            print(note)
        if a.sheets:
            for row in rows:
                if row.steps:
                    out = Path(a.folder) / "contact_sheets" / (Path(row.name).stem + ".png")
                    print("wrote", contact_sheet(Path(a.folder) / row.name, out))
        if a.foxglove:
            from teleop.info import foxglove_note

            print(foxglove_note(a.folder))
        return 0
    if a.command == "replay":
        from deploy.factory import make_robot
        from teleop.replay import replay

        robot = make_robot("mock", realtime=False)
        with robot:
            result = replay(a.episode, robot)
        print(result.text())
        return 0 if result.success or result.recorded_success is not True else 1
    return _record(a)


def _record(a: argparse.Namespace) -> int:
    from deploy.loop import LoopConfig
    from deploy.session import load_calibration
    from teleop.record import RecordConfig
    from teleop.run import RecordSetup, record, summary

    cfg = RecordConfig(
        out=a.out,
        episodes=a.episodes,
        task=a.task,
        rate_hz=a.rate,
        max_seconds=a.max_seconds,
        on_interrupt=a.on_interrupt or ("discard" if a.expert else "keep"),
        factors=dict(a.factor),
        vary=tuple(a.vary),
        vary_sizes=tuple(a.vary_sizes),
        split=a.split,
        ood=a.ood,
        seed=a.seed,
        calibration=load_calibration(a.calibration),
        reference_calibration=load_calibration(a.reference_calibration, "--reference-calibration"),
        loop=LoopConfig(yaw=a.yaw),
    )
    stats = record(cfg, RecordSetup(a.robot, a.ip, a.camera, a.size, a.expert, a.keys))
    print(summary(stats, a.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
