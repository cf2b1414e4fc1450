"""The pair id: what every command that takes ``--pair`` accepts.

A pair's streams live under ``teleop/<ID>/``, so the id is one chunk of a zenoh key expression. A chunk
with ``*``, ``**``, ``?`` or ``$`` is a pattern or is refused by zenoh: ``--pair '*'`` would make a slave
follow every pair's master, ``--pair 'a*b'`` makes zenoh raise at the first subscription. A ``/`` would
make several chunks, which the recorder's ``teleop/<ID>/**`` and the secure profile's access rules would
read differently. So the id is kept to characters that are plain in every key, in a certificate's name
and in a file name, and short enough for the secure profile's test certificates (:data:`MAX_PAIR_LENGTH`).

Use :func:`pair_id` as the ``type`` of every ``--pair`` option::

    parser.add_argument("--pair", type=pair_id, default="default", metavar="ID", help=PAIR_HELP)

argparse then refuses a bad id with ``PROG: error: argument --pair: <reason>`` and exit code 2, before
any session is opened.
"""

from __future__ import annotations

import argparse
import re

#: Longest pair id. The secure profile's test CA is named ``teleop <ID> test CA <8 hex digits>`` and a
#: certificate's common name may have at most 64 characters (RFC 5280).
MAX_PAIR_LENGTH = 40
_PAIR_ID = re.compile(r"[A-Za-z0-9_.-]+")
#: The help text of a ``--pair`` option, with the rule spelt out.
PAIR_RULE = f"1 to {MAX_PAIR_LENGTH} letters, digits, '_', '.' or '-'"
PAIR_HELP = f"the master-slave pair: keys live under teleop/<ID>/; {PAIR_RULE} (default: default)"


class PairIdError(argparse.ArgumentTypeError, ValueError):
    """A pair id that cannot be used.

    An :class:`argparse.ArgumentTypeError`, so that argparse prints its reason after the option's name,
    and a :class:`ValueError` for callers outside argparse.
    """


def pair_id(text: str) -> str:
    """Check a pair id (see the module docstring for the rule and why).

    Parameters
    ----------
    text : str
        The id, as given on the command line.

    Returns
    -------
    str
        ``text``, unchanged.

    Raises
    ------
    PairIdError
        When the id is empty, too long, or has a character other than ASCII letters, digits, ``_``,
        ``.`` and ``-``; the message says which and why.
    """
    # fullmatch, not match with "$": "$" also matches before a trailing newline.
    if not _PAIR_ID.fullmatch(text):
        raise PairIdError(f"pair id {text!r} must be letters, digits, '_', '.' or '-' only (it is one chunk "
                          "of the zenoh keys teleop/<ID>/...; '*', '?', '$', '#' and '/' would make it a "
                          "pattern, several chunks or an invalid key)")
    if len(text) > MAX_PAIR_LENGTH:
        raise PairIdError(f"pair id {text[:MAX_PAIR_LENGTH]}... has {len(text)} characters; at most "
                          f"{MAX_PAIR_LENGTH} are allowed (it is part of the secure profile's certificate "
                          "names, which X.509 limits to 64 characters)")
    return text


def pair_from_name(name: str) -> str:
    """A valid pair id made from a name (a scenario's): the same name always gives the same id.

    Parameters
    ----------
    name : str
        Any text.

    Returns
    -------
    str
        ``name`` with every character that :func:`pair_id` refuses replaced by ``_``, cut to
        :data:`MAX_PAIR_LENGTH` characters; ``default`` for an empty name.
    """
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)[:MAX_PAIR_LENGTH] or "default"
