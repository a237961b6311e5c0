"""One error type for bad input: it names the input and the fault, and says what to do next."""

from __future__ import annotations

__all__ = ["InputError", "MapError"]


class InputError(ValueError):
    """Bad input from a user or a peer: the CLI prints it and exits with code 2, a service counts it.

    Args:
        source: the input at fault (a path, a message key, a flag).
        fault: what is wrong with it, in one sentence.
        hint: what the user can do about it (optional).
    """

    def __init__(self, source: str, fault: str, hint: str = "") -> None:
        self.source, self.fault, self.hint = str(source), fault, hint
        text = f"{self.source}: {fault}"
        super().__init__(f"{text} ({hint})" if hint else text)


class MapError(InputError):
    """A map that cannot be turned into a floor plan."""
