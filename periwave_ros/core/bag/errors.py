"""Exceptions of the bag core: one hierarchy, each naming the file it is about."""

from pathlib import Path


class BagError(Exception):
    """Base class of every error raised by ``periwave_ros.core.bag``."""


class BagWriteError(BagError):
    """Writing a bag failed (disk full, permission, bag already exists, writer closed)."""

    def __init__(self, message: str, *, path: 'str | Path | None' = None):
        super().__init__(message)
        self.path = None if path is None else Path(path)


class BagFormatError(BagError):
    """A file is not readable MCAP (garbage, a bad checksum); merely cut short is no error."""

    def __init__(self, path: 'str | Path', offset: int, reason: str):
        self.path, self.offset, self.reason = Path(path), int(offset), reason
        super().__init__(f'{self.path}: malformed MCAP at byte offset {self.offset}: {reason}')

    def __reduce__(self):
        return (type(self), (self.path, self.offset, self.reason))
