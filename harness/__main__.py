"""`python -m harness`: the console script `harness` (harness.cli.main).  The
program's entry point, the one file of harness/ that reaches the shell above
it; no module of harness/ imports it."""
import sys

from harness.cli.main import main

sys.exit(main())
