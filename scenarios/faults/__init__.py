"""The real-time fault suite (``teleop-scenario faults``): scripted faults, each with a verdict.

Each case (:mod:`scenarios.faults.cases`) runs the scenario (the paper example by default) for
:data:`scenarios.faults.cases.FAULT_RUN_S` on real processes, as ``run --mode realtime`` does, with one
fault injected about 2 s into the operation: through the link emulator (outage, burst loss, a delay
spike, a duplicate storm, reordering), by the runner (killing and restarting a station, killing the
recorder, a CPU hog on the second core) or by a station (a clock step, signalled by the runner). What
its recording shows (:mod:`scenarios.faults.evidence`) is then judged (:mod:`scenarios.faults.judging`),
and the command (:mod:`scenarios.faults.command`) prints a table of the verdicts.
"""
