"""Errors and warnings of the bag subpackage."""


class BagError(ValueError):
    """A bag cannot be written, read or replayed.

    The message is one line and names the offending path or topic.
    """


class BagTruncatedWarning(UserWarning):
    """A bag file ends before its summary (e.g. the recorder was killed).

    Messages are read up to the last complete record (chunk) of the file.
    """
