"""The package's one exception family.

Every user-facing error derives from :class:`WhapError`. Configuration errors name the file, the field
and what is expected, so the command line can print one clear line and exit 2.
"""

from __future__ import annotations

from pathlib import Path


class WhapError(Exception):
    """Base class of every error whap-console raises on purpose."""


class ConfigError(WhapError):
    """A file or argument the user supplied is malformed.

    The message reads ``<file>: <field>: <problem> (expected <expected>)``.
    """

    def __init__(self, file: str | Path | None, field: str | None, problem: str, expected: str | None = None):
        self.file = str(file) if file is not None else None
        self.field = field
        self.problem = problem
        self.expected = expected
        parts = []
        if self.file:
            parts.append(self.file)
        if field:
            parts.append(field)
        msg = problem if not expected else f"{problem} (expected {expected})"
        parts.append(msg)
        super().__init__(": ".join(parts))


class ModelError(WhapError):
    """The robot model and the sensor skin or scenario disagree (unknown link, wrong joint count, ...)."""
