"""Reading a zenoh configuration file (``-c/--zenoh-config``) that may be damaged or hostile.

zenoh's own reader turns some files into a crash or a process that waits for ever instead of an error:
its JSON5 parser recurses once per level of nesting and overflows the stack (a segmentation fault, not
an error) at some 30 000 levels; it panics on some values (a string starting with a multi-byte character
where a number belongs), which pyo3 raises as a ``PanicException``, which is no ``Exception``; and it
accepts connect endpoints that can never be dialled and retries them for ever. Each of these is refused
here with a :class:`ZenohConfigError` that names the file.
"""

from __future__ import annotations

import json

import zenoh

from runtime.endpoint import connect_endpoint_problem

#: Deepest nesting of brackets and braces accepted. Real configurations use fewer than ten levels.
MAX_CONFIG_NESTING = 128
_NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")


class ZenohConfigError(Exception):
    """A zenoh configuration that cannot be used; its message is ``SOURCE: KEY: REASON``.

    ``source`` is the configuration file or the command-line option (``--connect ENDPOINT``, ``--mode``),
    ``key`` the configuration key (``connect/endpoints``) or ``""`` when the whole source is wrong (the
    message is then ``SOURCE: REASON``), and ``reason`` what is wrong, in words a user can act on.
    """

    def __init__(self, source: str, key: str, reason: str) -> None:
        super().__init__(source, key, reason)
        self.source, self.key, self.reason = source, key, reason

    def __str__(self) -> str:
        return ": ".join(part for part in (self.source, self.key, self.reason) if part)


def zenoh_reason(error: zenoh.ZError) -> str:
    """The reason in a zenoh error, without the Rust source location it ends with (`` at /path/file.rs:12``).

    Parameters
    ----------
    error : zenoh.ZError
        The error.

    Returns
    -------
    str
        The reason, in zenoh's words.
    """
    return str(error).split(" at /")[0]


def _check_nesting(path: str) -> None:
    """Refuse a file nested deeper than :data:`MAX_CONFIG_NESTING` (brackets in strings count too)."""
    try:
        with open(path, "rb") as file:
            brackets = file.read().translate(None, _NOT_BRACKETS)
    except OSError:
        return  # zenoh says why it cannot read the file, in its own words
    depth = 0
    for byte in brackets:
        depth += 1 if byte in b"[{" else -1
        if depth > MAX_CONFIG_NESTING:
            raise ZenohConfigError(path, "", f"nested more than {MAX_CONFIG_NESTING} levels deep")


def _is_panic(error: BaseException) -> bool:
    """Whether an exception is a Rust panic inside zenoh (pyo3's ``PanicException``)."""
    return type(error).__name__ == "PanicException"


def read_config_file(path: str) -> zenoh.Config:
    """A zenoh configuration read from a JSON5 file.

    Parameters
    ----------
    path : str
        The file.

    Returns
    -------
    zenoh.Config
        What the file sets, for the command-line flags to override.

    Raises
    ------
    ZenohConfigError
        When the file cannot be read, is nested too deeply, or zenoh refuses or cannot parse it.
    """
    _check_nesting(path)
    try:
        return zenoh.Config.from_file(path)
    except zenoh.ZError as error:
        raise ZenohConfigError(path, "", zenoh_reason(error)) from None
    except BaseException as error:
        if not _is_panic(error):
            raise
        raise ZenohConfigError(path, "", f"zenoh cannot parse the file: {error}") from None


def check_file_endpoints(config: zenoh.Config, path: str) -> None:
    """Refuse a configuration file's connect endpoints that zenoh could never connect to.

    zenoh takes ``connect/endpoints`` as a list, or as an object with one list per session mode.

    Parameters
    ----------
    config : zenoh.Config
        The configuration read from the file.
    path : str
        The file, for the message.

    Raises
    ------
    ZenohConfigError
        For the first endpoint with a problem (:func:`runtime.endpoint.connect_endpoint_problem`).
    """
    value = json.loads(config.get_json("connect/endpoints"))
    lists = value.values() if isinstance(value, dict) else [value]
    for endpoints in lists:
        for endpoint in endpoints if isinstance(endpoints, list) else ():
            problem = connect_endpoint_problem(str(endpoint))
            if problem is not None:
                raise ZenohConfigError(path, "connect/endpoints", f"{endpoint}: {problem}")
