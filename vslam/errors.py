"""User-facing errors.

Anything a user can cause (a missing file, a corrupt line, a wrong option) raises :class:`InputError` with a
one-line message that names the file and the problem. The command line prints it and exits with code 2; it never
shows a traceback for such a mistake.
"""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """A problem with the user's input: printed as one line, exit code 2."""

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None) -> None:
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f":{line}"
            where += ": "
        super().__init__(where + message)
        self.path = None if path is None else Path(path)
        self.line = line
