"""The project's one exception type: every error a user can cause names the file, frame or field at fault."""

from __future__ import annotations


class BundleBodyError(Exception):
    """An error caused by input, configuration or environment, with the place at fault.

    The CLI prints ``str(error)`` on one line and exits non-zero.
    """

    def __init__(self, message: str, *, where: str | None = None) -> None:
        self.where = where
        super().__init__(f"{where}: {message}" if where else message)
