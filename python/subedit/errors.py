"""Exceptions the library raises for input it cannot use.

Tools catch :class:`SubEditError` and print its message as one line on stderr (exit code 2);
every message names the file, prim or value at fault and the problem, never a command-line flag
(the tools translate option names into their flags).
"""


class SubEditError(Exception):
    """Base of the errors that mean "this input cannot be used", not "the program is broken"."""


class InputError(SubEditError, ValueError):
    """A file, stage, prim or argument that is missing, unreadable or inconsistent.

    A :class:`ValueError` too (scikit-image's convention for bad arguments), so callers that treat
    bad values generically catch it without knowing this package.
    """


class SchemaError(SubEditError):
    """The SubEdit USD schema plugin is missing or was registered too late."""
