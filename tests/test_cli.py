import subprocess
import sys

import pytest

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


def _parsers(parser, path=()):
    """Every (sub-)command parser under ``parser``, with its command words."""
    import argparse

    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, (*path, name))


def test_every_option_says_what_it_is_and_its_default():
    import argparse

    from blinr.cli import build_parser

    missing, no_default = [], []
    for path, parser in _parsers(build_parser()):
        text = " ".join(parser.format_help().split())
        for a in parser._actions:
            if a.dest == "help" or isinstance(a, (argparse._VersionAction, argparse._SubParsersAction)):
                continue
            if not a.help:
                missing.append(f"{' '.join(path)} {a.option_strings[0]}")
            elif a.default not in (None, False) and "default" not in a.help and f"(default: {a.default})" not in text:
                no_default.append(f"{' '.join(path)} {a.option_strings[0]}")
    assert not missing and not no_default, (missing, no_default)
    track = " ".join(dict(_parsers(build_parser()))[("track", "nuscenes")].format_help().split())
    assert "--paths" not in track and "many scenes (with --scenes)" in track
    assert "(default: v1.0-mini)" in track and "(default: all)" in track


@pytest.mark.parametrize(
    "bad, says",
    [(("--frames", "0-8"), "--frames: must be START:STOP"), (("--frames=-3:2",), "--frames: START and STOP count"),
     (("--workers", "0"), "--workers: must be a whole number >= 1")],
)
def test_bad_arguments_are_refused_before_anything_is_loaded(bad, says, tmp_path, capsys):
    # a dataroot that does not exist: the argument is refused before the tables would be looked for
    argv = ["track", "nuscenes", "--dataroot", str(tmp_path / "none"), "--scene", "s", "--detections", str(tmp_path / "d.json"),
            "--method", "ab3dmot", "--out", str(tmp_path / "run"), *bad]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert says in err and "not found" not in err and not (tmp_path / "run").exists()


def test_key_errors_read_as_one_plain_line():
    from blinr.cli import error_line

    assert error_line(KeyError("scene 'x' not in this nuScenes database")) == "scene 'x' not in this nuScenes database"
    assert error_line(ValueError("a 'b'")) == "a 'b'"
