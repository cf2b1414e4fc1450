"""The batch engine: many offline runs stepped together with the single-run engine's exact mathematics.

:func:`scenarios.batch.engine.run_many` runs any mix of scenarios and returns each one's summary (or
what the caller keeps of it); :mod:`scenarios.batch.engine` says what is batched and what runs alone.
This module stays light: a command imports the engine only when it runs something.
"""


class SchedulerError(Exception):
    """A Dask scheduler cannot be used for a sweep: the message names its address and the reason."""
