"""Errors that stop one scan (or one subject) and are recorded, not raised past the runner."""


class ScanError(Exception):
    """A problem with one input item, reported as a single line in the stage report.

    The runner catches it, records ``str(error)`` as the item's failure reason and goes on
    with the other items. The message should name the file and the problem.
    """


class ParamsError(ValueError):
    """A ``params.yaml`` section that does not validate; the message names the key."""


class WriteError(OSError):
    """An artifact could not be written; the message names the file and says why (disk
    full, permission denied, ...) in one line."""


def one_line(message: object, limit: int | None = None) -> str:
    """``str(message)`` (an exception's text, a path, ...) with every run of whitespace,
    newlines included, as one space, cut to ``limit`` characters: what a report or an error
    line shows of a message written for a terminal."""
    text = " ".join(str(message).split())
    return text if limit is None else text[:limit]
