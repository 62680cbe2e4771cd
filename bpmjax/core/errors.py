"""Error codes raised once, at the boundary, with a message that says what to change."""
from __future__ import annotations

from bpmjax.core.model import ERR_DOMAIN, ERR_ENERGY_GROWTH, ERR_NAN, ERR_NEIGHBOUR_OVERFLOW


class SimulationError(RuntimeError):
    """A run that stopped because its state is not sound.

    ``step``: the step where the fault was detected; ``code``: the ``ERR_*`` bits;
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


_MESSAGES = {
    ERR_NAN: "a position or velocity became NaN or infinite (likely cause: time step too large, "
    "or overlapping particles in the input; lower dt or dt_safety, check the packing)",
    ERR_NEIGHBOUR_OVERFLOW: "the contact list overflowed its capacity (the runner reallocates and reruns; "
    "if you see this, raise [contacts] capacity_factor)",
    ERR_ENERGY_GROWTH: "the total energy grew beyond the work put in (likely cause: time step too "
    "large for the current stiffness, or loading too fast)",
    ERR_DOMAIN: "a particle left the stated domain (likely cause: an explosion of the numerics, "
    "or a domain too small for flyrock)",
}


def describe(code: int) -> str:
    """Human text for an error bitmask."""
    parts = [msg for bit, msg in _MESSAGES.items() if code & bit]
    return "; ".join(parts) if parts else "no error"
