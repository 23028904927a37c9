"""Moved to harness/cli/ (``python -m harness``)."""
