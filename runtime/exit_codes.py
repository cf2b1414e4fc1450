"""The exit statuses every command returns, one meaning each.

A script that runs ``teleop-scenario``, a station or ``teleop-estop`` tells the outcomes apart by these
alone, so that no command gives a number another one uses for something else.
"""

from __future__ import annotations

#: It worked: the run was stable, the case passed, the certificate holds, the command was sent.
EXIT_OK = 0
#: It ran and failed: a run unstable, a process that died, a fault case failed, not certified, an
#: e-stop that reached no one.
EXIT_FAILED = 1
#: Bad input: the command line, a scenario or configuration file, an output that cannot be written.
EXIT_BAD_INPUT = 2
#: It ran and could not decide: certify found the loop stable wherever it looked, but could not prove it
#: between all of those places.
EXIT_INCONCLUSIVE = 3
#: Ctrl-C, after what ran until then was stopped and written (128 + SIGINT, as a shell reports a
#: death by it).
EXIT_INTERRUPTED = 130
#: The reader of the output went away (``| head``), as a shell reports a death by SIGPIPE.
EXIT_BROKEN_PIPE = 141
