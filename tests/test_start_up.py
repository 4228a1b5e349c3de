"""What the kit's commands import to start: no torch where the command does not need it, and no circle."""

import os
import subprocess
import sys

import pytest

# Run in a fresh interpreter, one after the other: the first after which torch is in sys.modules is named.
_PROBE = """
import contextlib, importlib, io, sys

import deploy.xarm.rehearse
assert "deploy.cli" not in sys.modules and "teleop.cli" not in sys.modules, "deploy.xarm.rehearse imports a CLI"
for module, argv in COMMANDS:
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        try:
            importlib.import_module(module).main(argv)
        except SystemExit:
            pass
    if "torch" in sys.modules:
        print("torch imported by", module, " ".join(argv))
        break
else:
    print("no torch")
"""


def test_help_doctor_and_xarm_sim_start_without_torch():
    host, port = f"127.{60 + os.getpid() % 150}.7.7", 20000 + (os.getpid() * 53) % 20000
    commands = [
        ("teleop.cli", ["--help"]),
        ("calib.cli", ["--help"]),
        ("deploy.cli", ["--help"]),
        ("deploy.cli", ["doctor", "--help"]),
        ("deploy.cli", ["xarm-sim", "--help"]),
        ("deploy.cli", ["xarm-sim", "--seconds", "0.1", "--transport", "tcp", "--host", host, "--port", str(port)]),
        ("deploy.cli", ["doctor", "--seconds", "0.1"]),  # the mock's whole pre-flight check (pass or fail)
    ]
    r = subprocess.run(
        [sys.executable, "-c", f"COMMANDS = {commands!r}\n{_PROBE}"],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"},
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip() == "no torch", r.stdout + r.stderr[-2000:]


def test_run_and_eval_options_are_built_when_asked_for(capsys):
    from deploy.cli import main

    with pytest.raises(SystemExit):
        main(["--help"])
    listing = capsys.readouterr().out
    assert all(f"    {c}" in listing for c in ("doctor", "xarm-sim", "run", "eval"))
    for command, option in (("run", "--max-chunk-age"), ("eval", "--episodes-ood")):
        with pytest.raises(SystemExit):
            main(["-v", command, "--help"])
        assert option in capsys.readouterr().out
