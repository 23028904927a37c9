"""Moved: the command line is harness/cli/ (``harness``, ``python -m harness``) and the gate's learner
``python -m harness.apps.gate learn``.  This package only says so."""
import sys

_MOVED = ("harness: error: harness_cli moved: the command line is `harness` (or `python -m harness`); "
          "the gate's learner is `python -m harness.apps.gate learn`")
print(_MOVED, file=sys.stderr)
sys.exit(2)
