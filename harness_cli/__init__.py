"""The shell above the simulator (`harness/`) and the statistics (`reports/`):
the command line and the few orchestrations that join the two (a sweep with
its summary and report, the regression gate).  Nothing below imports it."""
