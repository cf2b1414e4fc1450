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


@dataclass(frozen=True)
class StateChange:
    """One change of a station's state, and why it happened, in words."""

    before: str
    after: str
    why: str

    def __str__(self) -> str:
        return f"{self.before} -> {self.after}: {self.why}"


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
