"""Moved to harness/apps/gate.py (``python -m harness.apps.gate learn``)."""
