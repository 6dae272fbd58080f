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


class OptionError(InputError):
    """An option's value that cannot work, named as the library names the option.

    ``option`` is a field of an options dataclass or a keyword argument (``max_radius``), so a tool
    can name the option its own way (a flag such as ``--max-radius``) with :meth:`renamed`.
    """

    def __init__(self, option: str, value: object, problem: str) -> None:
        super().__init__(f"{option} {value!r}: {problem}")
        self.option, self.value, self.problem = option, value, problem

    def __reduce__(self):
        # The default rebuilds from ``args`` (the message alone); keep the parts, e.g. across processes.
        return type(self), (self.option, self.value, self.problem)

    def renamed(self, name: str) -> str:
        """The message with the option called ``name``."""
        return f"{name} {self.value!r}: {self.problem}"
