"""The errors a user can act on. Every layer raises them; the CLI prints them without a
traceback and exits non-zero. Messages name the file, the problem and the command that fixes
it (``run `sfm match` first``)."""

from __future__ import annotations

from pathlib import Path


class SfmError(Exception):
    """An error the user can act on; the CLI prints it without a traceback and exits non-zero."""


class MissingInputError(SfmError):
    """A stage's input is absent: the message names the file and the stage that makes it."""

    def __init__(self, path: Path, producer: str):
        super().__init__(f"{path} does not exist: run `sfm {producer}` first")
        self.path = path
        self.producer = producer
