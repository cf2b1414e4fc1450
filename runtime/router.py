"""``teleop-router``: a zenoh router for multi-host setups, as a Python process.

Stations in client mode (``--mode client -e tcp/ROUTER:7447``) exchange data through it; peers that
also listen find each other through it with gossip. Runs until SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from runtime.bad_input import bad_input, help_from_docstring
from runtime.exit_codes import EXIT_OK
from runtime.signals import stop_on_signals
from runtime.transport import ZenohConfigError, add_zenoh_arguments, open_session, zenoh_config, zenoh_options

#: Where a router listens when neither -l nor a configuration file says.
DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-router``.

    Parameters
    ----------
    argv : list of str, optional
        The arguments.

    Returns
    -------
    int
        0 after a clean stop, 2 for bad input or a session that cannot be opened.
    """
    description, epilog = help_from_docstring(__doc__)
    parser = argparse.ArgumentParser(prog="teleop-router", description=description, epilog=epilog)
    add_zenoh_arguments(parser, default_mode="router")
    options = zenoh_options(parser.parse_args(argv))
    if not options.listen and not options.config_file:
        options = dataclasses.replace(options, listen=(DEFAULT_LISTEN,))
    try:
        session = open_session(zenoh_config(options), options.config_file)
    except (ZenohConfigError, ConnectionError) as error:
        return bad_input("teleop-router", str(error))
    stop = stop_on_signals()
    with session:
        print(f"teleop-router: routing on {', '.join(options.listen) or 'the configured endpoints'}",
              file=sys.stderr, flush=True)
        stop.wait()
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
