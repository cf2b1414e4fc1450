"""What the master displays: the slave's feedback while it is fresh, faded to zero when it stops.

Pure logic, for the master station's watchdog: when no valid feedback has arrived for ``watchdog_ms``,
the displayed force ramps linearly from its last value to zero over ``fade_ms`` (a step to zero would
jolt the operator's hand); in the emergency stop it is zero at once.
"""

from __future__ import annotations


class FeedbackFader:
    """Fades the displayed force when the feedback stream is lost.

    Parameters
    ----------
    fade_ns : int
        How long the fade to zero takes.
    """

    def __init__(self, fade_ns: int) -> None:
        self._fade_ns = fade_ns
        self._last_N = 0.0
        self._fade_from_N: float | None = None
        self._fade_start_ns = 0

    def fresh(self, force_N: float) -> float:
        """The feedback is valid and fresh: display it.

        Parameters
        ----------
        force_N : float
            The slave's display force.

        Returns
        -------
        float
            The force to apply.
        """
        self._fade_from_N = None
        self._last_N = force_N
        return force_N

    def lost(self, now_ns: int) -> float:
        """The feedback is missing or invalid: fade.

        Parameters
        ----------
        now_ns : int
            The current time.

        Returns
        -------
        float
            The force to apply.
        """
        if self._fade_from_N is None:
            self._fade_from_N, self._fade_start_ns = self._last_N, now_ns
        if self._fade_ns <= 0:
            self._last_N = 0.0
        else:
            remaining = max(0.0, 1.0 - (now_ns - self._fade_start_ns) / self._fade_ns)
            self._last_N = self._fade_from_N * remaining
        return self._last_N

    def stop(self) -> float:
        """Emergency stop: no force at all.

        Returns
        -------
        float
            Zero.
        """
        self._fade_from_N = None
        self._last_N = 0.0
        return 0.0
