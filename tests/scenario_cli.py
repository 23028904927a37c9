"""Helpers for the tests that drive the command line on scenario files
they write: `harness` runs the console script in a new process (test_config.py,
test_bad_input.py: what a user's shell sees), `cli` its entry point in this one."""
import contextlib
import io
import os
import subprocess
import sys
from pathlib import Path

from harness import scenario

HARNESS = Path(sys.executable).parent / "harness"   # the console script, wherever the CLI's module lives


def harness(*args, cwd, timeout=120):
    return subprocess.run([str(HARNESS), *args], capture_output=True, text=True, cwd=cwd, timeout=timeout)


def cli(*args, cwd) -> subprocess.CompletedProcess:
    """`harness ARGS` in this process, from cwd: the console script's entry point
    (harness.cli.main.main) with its output captured, returned as the console script's
    would be.  A new interpreter costs each call its imports and the traces of every
    program it flies (several seconds each on the 2-core machine); here a worker's
    later calls find them made.  An exception main does not turn into its one line
    propagates (the test fails with its traceback)."""
    from harness.cli import main
    out, err = io.StringIO(), io.StringIO()
    here = os.getcwd()
    try:
        os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main.main([str(a) for a in args])
            except SystemExit as e:      # argparse's usage errors
                rc = e.code if isinstance(e.code, int) else 1
    finally:
        os.chdir(here)
    return subprocess.CompletedProcess(["harness", *map(str, args)], rc, out.getvalue(), err.getvalue())


def write(tmp_path, text, name="s.toml"):
    """A scenario file in tmp_path that includes a copy of the shipped gains."""
    (tmp_path / "gains").mkdir(exist_ok=True)
    (tmp_path / "gains" / "default.toml").write_text((scenario.SCENARIO_DIR / "gains" / "default.toml").read_text())
    p = tmp_path / name
    p.write_text('include = ["gains/default.toml"]\n' + text)
    return p
