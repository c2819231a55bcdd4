import subprocess
import sys

from blinr import __version__
from blinr.cli import main


def test_version(capsys):
    try:
        main(["--version"])
    except SystemExit as exc:
        assert exc.code == 0
    assert __version__ in capsys.readouterr().out


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "blinr.cli", "--help"], capture_output=True, text=True, check=True)
    assert "usage: blinr" in out.stdout


def test_explain_on_a_folder_of_run_folders_names_them_without_a_traceback(tmp_path, capsys):
    from blinr.blender.testing import write_demo_run
    from blinr.cli import main

    write_demo_run(tmp_path / "demo" / "inr", frames=2, meshes=False)
    write_demo_run(tmp_path / "demo" / "ab3dmot", frames=2, meshes=False)
    assert main(["explain", str(tmp_path / "demo"), "--frame", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("blinr: error:") and "ab3dmot, inr" in err and "Traceback" not in err
    assert main(["explain", str(tmp_path / "demo" / "inr"), "--frame", "9"]) == 2
    assert "no record for frame 9 (frames: 0..1)" in capsys.readouterr().err
    assert main(["explain", str(tmp_path / "demo" / "inr"), "--frame", "1"]) == 0


def test_top_level_help_is_for_users(capsys):
    from blinr.cli import build_parser

    text = build_parser().format_help()
    assert "blinr demo" in text and "Developers" not in text and "blinr.commands" not in text
    prior = build_parser()._subparsers._group_actions[0].choices["prior"]
    sample = prior._subparsers._group_actions[0].choices["sample"]
    assert all(a.help for a in sample._actions if a.dest != "help")  # every option says what it is


def test_openmp_threads_wait_passively_unless_the_user_says_otherwise():
    import subprocess
    import sys

    code = "import os, blinr, torch; print(os.environ['OMP_WAIT_POLICY'])"
    env = {k: v for k, v in __import__("os").environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.stdout.strip() == "PASSIVE", out.stderr
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**env, "OMP_WAIT_POLICY": "ACTIVE"},
                         timeout=120)
    assert out.stdout.strip() == "ACTIVE", out.stderr
