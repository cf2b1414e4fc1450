"""The acknowledged emergency stop, between the e-stop command and the stations' responders, on loopback.

Each "station" here is the stations' own :class:`runtime.emergency_stop.EmergencyStopResponder` on a zenoh
session of its own, with a state that follows its latch as a station's tick makes it do; ``teleop-estop``
runs in-process. The topologies are those of docs/commands.md: the master connected to the listening
slave and the e-stop to the slave only, or everyone a client of a router. The real stations, in two
network namespaces and behind a router, are in tests/test_stations_network.py.
"""

from __future__ import annotations

import contextlib
import uuid
from collections.abc import Iterator

import pytest
import zenoh

from common.messages import envelope
from common.safety import ESTOP, RUNNING
from runtime import estop
from runtime.emergency_stop import EmergencyStopResponder
from runtime.transport import free_loopback_port, peer_config


def client_config(router_port: int) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{router_port}"]')
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


@contextlib.contextmanager
def station(pair: str, role: str, config: zenoh.Config) -> Iterator[EmergencyStopResponder]:
    """A station's e-stop responder on a session of its own; its state follows its latch."""
    with zenoh.open(config) as session:
        sent: list[str] = []
        responder: EmergencyStopResponder | None = None

        def state() -> str:
            return ESTOP if responder is not None and responder.engaged else RUNNING

        peer = "slave" if role == "master" else "master"
        responder = EmergencyStopResponder(session, pair, role, peer, state,
                                           lambda stream: envelope(0, 0, 0),
                                           lambda stream, ack: sent.append(stream), lambda text: None)
        try:
            yield responder
        finally:
            responder.close()


def run_estop(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    code = estop.main(list(args))
    return code, capsys.readouterr().err


@contextlib.contextmanager
def two_hosts(pair: str) -> Iterator[tuple[int, EmergencyStopResponder, EmergencyStopResponder]]:
    """The two hosts of docs/commands.md: the slave listens, the master connects to it."""
    port = free_loopback_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with station(pair, "slave", peer_config(listen=[endpoint])) as slave, \
            station(pair, "master", peer_config(connect=[endpoint])) as master:
        yield port, master, slave


def test_an_engage_through_the_slave_alone_reaches_and_is_acknowledged_by_both(capsys) -> None:
    pair = f"e-{uuid.uuid4().hex[:6]}"
    with two_hosts(pair) as (port, master, slave):
        endpoint = f"tcp/127.0.0.1:{port}"
        code, err = run_estop(capsys, "engage", "--pair", pair, "-e", endpoint, "--reason", "t")
        assert code == 0, err
        assert master.engaged and slave.engaged
        assert "acknowledged by master" in err and "and slave" in err and "now estop" in err, err
        code, err = run_estop(capsys, "rearm", "--pair", pair, "-e", f"tcp/127.0.0.1:{port}")
        assert code == 0, err
        assert not master.engaged and not slave.engaged
        assert "rearm acknowledged by master" in err and "now running" in err, err


def test_an_engage_to_a_pair_with_no_station_fails_and_says_so(capsys) -> None:
    with two_hosts(f"e-{uuid.uuid4().hex[:6]}") as (port, master, slave):
        code, err = run_estop(capsys, "engage", "--pair", "lab2", "-e", f"tcp/127.0.0.1:{port}",
                              "--timeout", "1")
        assert code == 1, err
        assert "no station of pair lab2 acknowledged the engage" in err, err
        assert not master.engaged and not slave.engaged


def test_a_missing_station_is_named_and_fails_unless_it_is_not_expected(capsys) -> None:
    pair = f"e-{uuid.uuid4().hex[:6]}"
    port = free_loopback_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with station(pair, "slave", peer_config(listen=[endpoint])) as slave:
        code, err = run_estop(capsys, "engage", "--pair", pair, "-e", endpoint, "--timeout", "1")
        assert code == 1 and slave.engaged, err
        assert "acknowledged by slave" in err and "NOT by the master" in err, err
        code, err = run_estop(capsys, "engage", "--pair", pair, "-e", endpoint, "--expect", "slave")
        assert code == 0, err


def test_an_engage_through_a_router_is_acknowledged_by_both(capsys) -> None:
    pair = f"e-{uuid.uuid4().hex[:6]}"
    port = free_loopback_port()
    router_config = zenoh.Config()
    router_config.insert_json5("mode", '"router"')
    router_config.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    router_config.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(router_config), station(pair, "slave", client_config(port)) as slave, \
            station(pair, "master", client_config(port)) as master:
        code, err = run_estop(capsys, "engage", "--pair", pair, "--mode", "client", "-e",
                              f"tcp/127.0.0.1:{port}")
        assert code == 0 and master.engaged and slave.engaged, err


def test_the_expected_stations_are_checked(capsys) -> None:
    for value in ("", "operator", "master,robot"):
        with pytest.raises(SystemExit) as exited:
            estop.main(["engage", "--expect", value])
        assert exited.value.code == 2
        assert "argument --expect" in capsys.readouterr().err
