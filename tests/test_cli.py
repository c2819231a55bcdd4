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
