"""A Foxglove (and Lichtblick) layout with the panels of ``report.png``, on a pair's topics.

``teleop-scenario layout [--pair ID] [--out FILE]`` writes it; ``docs/foxglove_layout.json`` is the one for
the pair ``paper_example`` (the quick start's run). Positions, forces, errors and the phase are plotted
against the messages' Unix log time, and the stations' states shown as state transitions, so the same
layout serves every recording and the live view of the pair. The layout is the classic one that both
Foxglove and Lichtblick import (``configById`` and a mosaic of panels).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from common.messages import MASTER_STATE, MASTER_STATUS, SLAVE_STATUS, SLAVE_TRUTH, key
from runtime.bad_input import bad_input
from runtime.exit_codes import EXIT_OK
from runtime.pair import PAIR_RULE, pair_id
from scenarios.prog import PROG

#: The pair of the shipped layout, and where it is.
SHIPPED_PAIR = "paper_example"
SHIPPED = Path(__file__).resolve().parents[2] / "docs" / "foxglove_layout.json"

#: Each panel: its id, its title, and its series as (stream, field, label).
PLOTS: tuple[tuple[str, str, tuple[tuple[str, str, str], ...]], ...] = (
    ("Plot!positions", "positions (m)", (
        (MASTER_STATE, "reference_m", "reference x_ref"),
        (MASTER_STATE, "position_m", "master x_M"),
        (SLAVE_TRUTH, "slave_position_m", "slave x_S"),
    )),
    ("Plot!forces", "forces (N)", (
        (SLAVE_TRUTH, "environment_force_N", "true F_E"),
        (SLAVE_TRUTH, "held_estimate_N", "held estimate F̄"),
        (MASTER_STATE, "feedback_force_N", "displayed on the master"),
    )),
    ("Plot!errors", "errors", (
        (SLAVE_TRUTH, "tracking_error_m", "tracking error at the slave (m)"),
        (SLAVE_TRUTH, "estimate_error_N", "estimate error F̄ − F_E (N)"),
    )),
    ("Plot!phase", "phase (1 estimate, 2 track)", (
        (SLAVE_TRUTH, "phase", "phase"),
    )),
)
STATES = ("StateTransitions!states", "station states", ((MASTER_STATUS, "state", "master"),
                                                        (SLAVE_STATUS, "state", "slave")))


def message_path(pair: str, stream: str, field: str) -> str:
    """A Foxglove message path to one field of one of the pair's topics.

    Parameters
    ----------
    pair : str
        The pair.
    stream : str
        The stream, e.g. ``master/state``.
    field : str
        The field.

    Returns
    -------
    str
        ``teleop/<pair>/<stream>.<field>``; the topic is quoted when the pair id holds a ``.``, which
        the message-path grammar would take for the start of the field.
    """
    topic = key(pair, stream)
    return f'"{topic}".{field}' if "." in topic else f"{topic}.{field}"


def layout(pair: str) -> dict[str, Any]:
    """The layout of a pair's topics.

    Parameters
    ----------
    pair : str
        The pair.

    Returns
    -------
    dict
        The layout, as Foxglove's and Lichtblick's "import layout" read it.
    """
    config: dict[str, Any] = {}
    for panel_id, title, series in PLOTS:
        config[panel_id] = {
            "title": title,
            "paths": [{"value": message_path(pair, stream, field), "label": label, "enabled": True,
                       "timestampMethod": "receiveTime"} for stream, field, label in series],
            "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True, "legendDisplay": "top",
            "isSynced": True, "xAxisVal": "timestamp",
        }
    panel_id, title, series = STATES
    config[panel_id] = {
        "title": title,
        "paths": [{"value": message_path(pair, stream, field), "label": label,
                   "timestampMethod": "receiveTime"} for stream, field, label in series],
        "isSynced": True,
    }
    ids = [p[0] for p in PLOTS] + [STATES[0]]
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {
            "direction": "column", "splitPercentage": 80,
            "first": {
                "direction": "column", "splitPercentage": 50,
                "first": {"direction": "row", "first": ids[0], "second": ids[1]},
                "second": {"direction": "row", "first": ids[2], "second": ids[3]},
            },
            "second": ids[4],
        },
    }


def render(pair: str) -> str:
    """The layout as the JSON text of a layout file.

    Parameters
    ----------
    pair : str
        The pair.

    Returns
    -------
    str
        Indented JSON, ending with a newline.
    """
    return json.dumps(layout(pair), indent=2, ensure_ascii=False) + "\n"


def command_layout(args: argparse.Namespace) -> int:
    """Write (or print) the layout of a pair.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line of ``layout``.

    Returns
    -------
    int
        0, or 2 when the file cannot be written.
    """
    text = render(args.pair)
    if args.out is None:
        print(text, end="")
        return EXIT_OK
    try:
        Path(args.out).write_text(text, encoding="utf-8")
    except OSError as error:
        return bad_input(PROG, f"--out {args.out}: cannot write: {error.strerror or error}")
    return EXIT_OK


def add_layout_parser(verbs: argparse._SubParsersAction) -> None:
    """Add the ``layout`` sub-command.

    Parameters
    ----------
    verbs : argparse._SubParsersAction
        The sub-command set of ``teleop-scenario``'s parser.
    """
    parser = verbs.add_parser(
        "layout", help="a Foxglove layout of a pair's topics",
        description="Write a Foxglove (or Lichtblick) layout with the panels of report.png (positions, "
                    "forces, errors, phase, and the stations' states) on the topics of a pair.")
    parser.add_argument("--pair", type=pair_id, default=SHIPPED_PAIR, metavar="ID",
                        help=f"the pair (a run's default is its scenario's name; default {SHIPPED_PAIR}); "
                             + PAIR_RULE)
    parser.add_argument("--out", metavar="FILE", help="the file to write (default: standard output)")
    parser.set_defaults(handler=command_layout)
