"""One error base for vlnav: what a command prints and how it exits follows from the class.

A ``UserError`` is the user's to fix (a bad option, a missing file, an unknown model): one line, exit 2. A
``RuntimeFailure`` is the run's (a peer died, a deadline passed, a stage failed): one line, exit 1. Both reach
the user through ``common.cli.command`` without a traceback; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class VlnavError(Exception):
    """Base of every error vlnav reports to its user."""

    exit_code = 1


class UserError(VlnavError, ValueError):
    """Something the user asked for cannot be done as asked: exit 2. Also a ValueError, so config checks that
    raise it read like any validation."""

    exit_code = 2


class RuntimeFailure(VlnavError, RuntimeError):
    """The run could not finish: exit 1."""

    exit_code = 1
