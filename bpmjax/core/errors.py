"""Errors raised once, at the boundary, with a message that says what to change.

Two kinds, kept apart so that a command line can tell the user's fault from a bug:

* ``InputError`` (a ``ValueError``): bad input. The message names the file, key or line
  and what to change. ``SceneError``, ``SpecimenError``, ``TargetError`` and
  ``TimeStepError`` derive from it; the CLIs print it as one line and exit with code 2.
* ``SimulationError``: a run stopped because its state is not sound; ``code`` holds the
  ``Error`` bits below (exit code 3).

``Error`` is the one table of error bits and their messages. The bits live in
``State.error`` / ``Measure.error`` (int32). Two are set inside the traced step
(``TRACED``: plain int32 arithmetic, ``int(Error.NAN)``); the others are host-only checks
that ``bpmjax.host.runner`` makes between chunks (``HOST_ONLY``) and never appear in a
state.
"""
from __future__ import annotations

import enum
import sys
import traceback


class InputError(ValueError):
    """Bad input: the message names the file / key / line and what to change."""


class Error(enum.IntFlag):
    """Error bits of ``State.error`` (see ``TRACED`` / ``HOST_ONLY``); ``.message`` says what to change."""

    NAN = 1  # traced: engine.step, a position or velocity is not finite
    NEIGHBOUR_OVERFLOW = 2  # traced: contacts.stage, the neighbour list is full (the runner grows it)
    ENERGY_GROWTH = 4  # host-only: runner, energy balance between chunks
    DOMAIN = 8  # host-only: runner, particle centres against the domain box

    @property
    def message(self) -> str:
        """What went wrong, the likely cause and what to change (of every bit set)."""
        return describe(self)

    @property
    def traced(self) -> bool:
        """True when every bit set is set inside the jitted step; False for a host-only check."""
        return self in TRACED


TRACED = Error.NAN | Error.NEIGHBOUR_OVERFLOW  # set inside the traced step (int32 in State.error)
HOST_ONLY = Error.ENERGY_GROWTH | Error.DOMAIN  # checked by host/runner.py between chunks

# How many times the host runner grows the neighbour list and reruns one chunk before it
# gives up (each growth doubles the capacity; calibrate/sweep.py may reuse it).
MAX_REALLOCATIONS = 8

_MESSAGES = {
    Error.NAN: "a position or velocity became NaN or infinite (likely cause: time step too large, "
    "or overlapping particles in the input; lower dt or dt_safety, check the packing)",
    Error.NEIGHBOUR_OVERFLOW: "the contact list overflowed its capacity (the runner reallocates and reruns; "
    "if you see this, raise [contacts] capacity_factor or lower [contacts] skin)",
    Error.ENERGY_GROWTH: "the total energy grew beyond the work put in (likely cause: time step too "
    "large for the current stiffness, or loading too fast)",
    Error.DOMAIN: "a particle left the stated domain (likely cause: an explosion of the numerics, "
    "or a domain too small for flyrock)",
}
assert set(_MESSAGES) == set(Error), "every Error bit needs a message"


def describe(code: int) -> str:
    """Human text for an error bitmask (the messages of its bits, joined by '; ')."""
    code = int(code)
    parts = [_MESSAGES[bit] for bit in Error if code & bit]
    unknown = code & ~int(sum(Error))
    if unknown:
        parts.append(f"unknown error bits {unknown:#x} (a bug in bpmjax)")
    return "; ".join(parts) if parts else "no error"


class SimulationError(RuntimeError):
    """A run that stopped because its state is not sound.

    ``step``: the step where the fault was detected; ``code``: the ``Error`` bits;
    ``quantity``: what was out of bounds ("non-finite state", "energy growth",
    "domain", ...); ``value``: its measured value (J, m or a count), when one applies;
    ``result``: the partial ``RunResult`` (the chunks run before the fault), set by the runner.
    """

    def __init__(self, message: str, step: int | None = None, code: int = 0, quantity: str | None = None, value=None):
        super().__init__(message)
        self.step = step
        self.code = code
        self.quantity = quantity
        self.value = value
        self.result = None


# ---------------------------------------------------------------- command lines
# OS errors a user causes (a wrong path, a missing permission, an existing file): one line, exit 2
USER_OS_ERRORS = (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError, FileExistsError)
EXIT_INPUT = 2  # InputError or a user OS error
EXIT_SIMULATION = 3  # SimulationError
EXIT_INTERNAL = 70  # anything else: a bug (EX_SOFTWARE)
EXIT_INTERRUPTED = 130


def user_error_text(err: BaseException) -> str:
    """One line for an ``InputError`` or a user OS error ("PATH: No such file or directory")."""
    if isinstance(err, OSError) and err.filename is not None and err.strerror:
        return f"{err.filename}: {err.strerror}"
    return str(err)


def report_internal_error(prog: str, file=None) -> int:
    """Print the current exception's traceback and the one-line bug report; returns ``EXIT_INTERNAL``.

    Call from an ``except Exception`` block of a command's ``main``.
    """
    file = sys.stderr if file is None else file
    traceback.print_exc(file=file)
    print(f"{prog}: internal error (a bug in bpmjax, not in your input): please report it with the traceback above",
          file=file)
    return EXIT_INTERNAL
