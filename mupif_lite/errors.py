"""The exception types every layer uses.

Errors raised inside an app travel back to the caller by class name (see ``transport``): the classes
here are re-raised as themselves, builtins (ValueError, KeyError, ...) as the builtin, anything else as
:class:`RemoteError` carrying the remote class name and traceback.
"""
from __future__ import annotations


class MupifError(Exception):
    """Base of all mupif_lite errors; each also derives from the builtin a caller would catch.

    >>> issubclass(InvalidInput, ValueError), issubclass(UnknownQuantity, KeyError)
    (True, True)
    >>> str(UnknownQuantity("unknown quantity id 'x'"))      # not quoted as a KeyError would be
    "unknown quantity id 'x'"
    """


class CodecError(MupifError, ValueError):
    """Bytes that are not a valid mupif_lite message (truncated, wrong magic, bad header, bad buffer)."""


class InvalidInput(MupifError, ValueError):
    """A request, deck or parameter that is well-formed but not acceptable; the message names it."""


class UnknownQuantity(InvalidInput, KeyError):
    """A field or property id an app does not accept or return; the message lists what it does."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class InstabilityError(MupifError, RuntimeError):
    """A solver refused to go on: time step above the critical one, NaN, energy blow-up."""


class AppDied(MupifError, RuntimeError):
    """The remote app vanished (zero replies, liveliness token gone)."""


class AppNotFound(AppDied):
    """No app with that name is alive in the namespace."""


class CallTimeout(MupifError, TimeoutError):
    """A remote call took longer than its timeout; the app may still be computing."""


class RemoteError(MupifError, RuntimeError):
    """An exception raised inside a remote app whose type is not known to the caller."""

    def __init__(self, type_name: str, message: str, remote_traceback: str = ""):
        super().__init__(f"{type_name}: {message}")
        self.type_name = type_name
        self.message = message
        self.remote_traceback = remote_traceback
