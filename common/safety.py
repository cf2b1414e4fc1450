"""The stations' safety states, as their Status messages and logs name them.

Both stations start ``waiting`` for their peer, are ``running`` while their input is valid and fresh, and
hold the emergency stop in ``estop``. Without valid input for ``safety.watchdog_ms`` the slave goes to
``safe`` (a bounded position hold) and the master to ``fading`` (the displayed force fades to zero).
"""

from __future__ import annotations

from dataclasses import dataclass

WAITING, RUNNING, ESTOP = "waiting", "running", "estop"
#: The slave's and the master's state without valid input.
SAFE, FADING = "safe", "fading"
#: How the reason of a change that ends a run begins: it is no safety event.
SHUTDOWN = "shutdown"


@dataclass(frozen=True)
class StateChange:
    """One change of a station's state, and why it happened, in words."""

    before: str
    after: str
    why: str

    def __str__(self) -> str:
        return f"{self.before} -> {self.after}: {self.why}"

    @property
    def shutdown(self) -> bool:
        """Whether the change ends the run (the peer finished it) rather than answering a fault."""
        return self.why.startswith(SHUTDOWN)

    def entry(self, at_ns: int) -> str:
        """The change as a Status message lists it: ``"<ns> <before> -> <after>: <why>"``.

        Parameters
        ----------
        at_ns : int
            When it happened, on the station's monotonic clock.

        Returns
        -------
        str
            The entry; :func:`parse_entry` reads it back.
        """
        return f"{at_ns} {self}"


def parse_entry(entry: str) -> tuple[int, StateChange] | None:
    """Read a Status message's entry (:meth:`StateChange.entry`) back.

    Parameters
    ----------
    entry : str
        ``"<ns> <before> -> <after>: <why>"``.

    Returns
    -------
    (int, StateChange) or None
        When, and the change; None for an entry of another form.
    """
    stamp, _, rest = entry.partition(" ")
    change, _, why = rest.partition(": ")
    before, arrow, after = change.partition(" -> ")
    if not arrow or not stamp.lstrip("-").isdigit():
        return None
    return int(stamp), StateChange(before, after, why)


class SafetyState:
    """A station's current state and the changes not yet reported.

    Parameters
    ----------
    initial : str
        The state to start in.
    """

    def __init__(self, initial: str) -> None:
        self.state = initial
        self.changes: list[StateChange] = []

    def enter(self, state: str, why: str) -> bool:
        """Change state, remembering the change; nothing happens when already in it.

        Parameters
        ----------
        state : str
            The new state.
        why : str
            The reason, in words.

        Returns
        -------
        bool
            Whether the state changed.
        """
        if state == self.state:
            return False
        self.changes.append(StateChange(self.state, state, why))
        self.state = state
        return True

    def take_changes(self) -> list[StateChange]:
        """The changes since the last call, oldest first.

        Returns
        -------
        list of StateChange
            The changes.
        """
        changes, self.changes = self.changes, []
        return changes
