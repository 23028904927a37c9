"""Helpers for the tests that drive the console script on scenario files
they write (test_config.py, test_bad_input.py)."""
import subprocess
import sys
from pathlib import Path

from harness import scenario

HARNESS = Path(sys.executable).parent / "harness"   # the console script, wherever the CLI's module lives


def harness(*args, cwd, timeout=120):
    return subprocess.run([str(HARNESS), *args], capture_output=True, text=True, cwd=cwd, timeout=timeout)


def write(tmp_path, text, name="s.toml"):
    """A scenario file in tmp_path that includes a copy of the shipped gains."""
    (tmp_path / "gains").mkdir(exist_ok=True)
    (tmp_path / "gains" / "default.toml").write_text((scenario.SCENARIO_DIR / "gains" / "default.toml").read_text())
    p = tmp_path / name
    p.write_text('include = ["gains/default.toml"]\n' + text)
    return p
