import sys

from harness_cli.main import main

sys.exit(main())
