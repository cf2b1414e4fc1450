"""Command-line input of the stations, the e-stop, the router and the secure-profile generator.

Bad input must end with ``PROG: error: ...`` naming the option and the reason, exit code 2, before any
zenoh session is opened, and never with a traceback. The processes started here are bounded by a timeout
and killed by pid in a ``finally``; they listen or connect on loopback only, on free ports, with
scouting off (the commands' default).
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from runtime import estop, router, secure_profile
from runtime.transport import add_zenoh_arguments, free_loopback_port, zenoh_config, zenoh_options
from tests.conftest import PAPER, ROOT

# runtime.pair and runtime.endpoint's endpoint check are imported by the tests that use them, so that
# every other test here still runs (and fails for its own reason) on a tree without them.

#: runtime.pair.MAX_PAIR_LENGTH (checked by test_plain_pair_ids_are_accepted).
MAX_PAIR_LENGTH = 40
#: Long enough for an interpreter to start and refuse its arguments on a loaded machine; a command that
#: does not refuse them runs until this kills it, and the test fails.
TIMEOUT_S = 10.0


def run_command(module: str, *args: str, timeout_s: float = TIMEOUT_S) -> tuple[int, str]:
    """Run ``python -m module args``; its exit code and standard error. Fails the test on a timeout."""
    proc = subprocess.Popen([sys.executable, "-m", module, *args], cwd=ROOT, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        pytest.fail(f"{module} {' '.join(args)} still ran after {timeout_s} s; stderr: {err[-2000:]}")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, err


def slave_args(*extra: str) -> list[str]:
    return ["--config", str(PAPER), "--no-sched-fifo", "--quiet", "-l",
            f"tcp/127.0.0.1:{free_loopback_port()}", *extra]


def assert_refused(code: int, err: str, *words: str) -> None:
    assert code == 2, err
    assert "Traceback" not in err, err
    for word in words:
        assert word in err, err


# -- 1: the pair id ---------------------------------------------------------------------------------

BAD_PAIRS = ["a*b", "a?b", "$", "*", "**", "a/b", "a#b", "", "lab\n", "é", "x" * (MAX_PAIR_LENGTH + 1)]


@pytest.mark.parametrize("pair", ["a*b", "a?b", "$", "*", "**"])
def test_a_station_refuses_a_pair_that_is_not_one_plain_key_chunk(pair: str) -> None:
    # 'a*b' made zenoh raise at the first subscription; '*' and '**' were accepted, and a slave then
    # followed every pair's master.
    code, err = run_command("slave_station.station", *slave_args("--pair", pair))
    assert_refused(code, err, "teleop-slave: error: argument --pair:", repr(pair))


def test_the_estop_refuses_a_pattern_as_pair() -> None:
    code, err = run_command("runtime.estop", "engage", "--pair", "a*b", "-e",
                            f"tcp/127.0.0.1:{free_loopback_port()}", "--timeout", "0")
    assert_refused(code, err, "teleop-estop: error: argument --pair:", "'a*b'")


@pytest.mark.parametrize("pair", BAD_PAIRS)
def test_one_pair_rule_serves_every_command(pair: str, tmp_path: Path, capsys) -> None:
    from runtime.pair import PairIdError, pair_id

    with pytest.raises(PairIdError) as refused:
        pair_id(pair)
    assert isinstance(refused.value, ValueError)  # for callers outside argparse
    # The secure profile applies the same rule (its library function and its command line).
    with pytest.raises(secure_profile.ProfileError, match="pair id"):
        secure_profile._check_pair(pair)
    with pytest.raises(SystemExit) as exited:
        secure_profile.main(["--pair", pair, "--out", str(tmp_path / "p"), "--slave-endpoint",
                             "tls/127.0.0.1:7447", "--make-test-certificates"])
    assert exited.value.code == 2
    assert "teleop-secure-profile: error: argument --pair: pair id" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()


@pytest.mark.parametrize("pair", ["default", "lab1", "run-123456789", "A.b_c-9", "x" * MAX_PAIR_LENGTH])
def test_plain_pair_ids_are_accepted(pair: str) -> None:
    from runtime import pair as module

    assert module.MAX_PAIR_LENGTH == MAX_PAIR_LENGTH
    assert module.pair_id(pair) == pair


def test_the_longest_pair_id_still_makes_test_certificates(tmp_path: Path) -> None:
    # An id of 60 characters made cryptography raise on the certificates' common names (64 at most).
    pair = "x" * MAX_PAIR_LENGTH
    assert secure_profile.main(["--pair", pair, "--out", str(tmp_path / "p"), "--slave-endpoint",
                                "tls/127.0.0.1:7447", "--make-test-certificates"]) == 0


# -- 2: numbers ------------------------------------------------------------------------------------

BAD_NUMBERS = [
    ("--duration-s", "nan", "0 to 31536000 s"),
    ("--duration-s", "inf", "0 to 31536000 s"),
    ("--duration-s", "-1", "0 to 31536000 s"),
    ("--spin-us", "nan", "1000 us"),
    ("--spin-us", "-100", "1000 us"),
    ("--spin-us", "1e12", "1000 us"),
    ("--spin-us", "1001", "1000 us"),
    ("--clock-offset-ms", "nan", "-86400000 to 86400000 ms"),
    ("--clock-offset-ms", "1e300", "-86400000 to 86400000 ms"),
    ("--clock-offset-ms", "-inf", "-86400000 to 86400000 ms"),
    ("--clock-step-ms", "nan", "-86400000 to 86400000 ms"),
    ("--clock-step-ms", "9e7", "-86400000 to 86400000 ms"),
]


@pytest.mark.parametrize(("option", "value", "allowed"), BAD_NUMBERS)
def test_a_station_refuses_a_number_out_of_range_at_startup(option: str, value: str, allowed: str) -> None:
    code, err = run_command("slave_station.station", *slave_args(f"{option}={value}"))
    assert_refused(code, err, "teleop-slave: error:", option, allowed)
    assert value in err or f"{float(value):g}" in err, err


def test_the_spin_range_is_one_tick_of_the_scenario() -> None:
    # At 4 kHz a tick is 250 us: the default 150 us still fits, 300 does not.
    code, err = run_command("slave_station.station",
                            *slave_args("--set", "timing.rate_hz=4000", "--spin-us", "300"))
    assert_refused(code, err, "--spin-us 300", "250 us", "4000 Hz")


def test_the_ranges_are_in_the_help() -> None:
    done = subprocess.run([sys.executable, "-m", "master_station.station", "--help"], cwd=ROOT,
                          capture_output=True, text=True, timeout=TIMEOUT_S, check=False)
    assert done.returncode == 0, done.stderr
    flat = " ".join(done.stdout.split())
    for words in ("0 to 31536000", "0 to one tick", "-86400000 to 86400000",
                  f"1 to {MAX_PAIR_LENGTH} letters"):
        assert words in flat, done.stdout


def test_a_station_with_edge_values_starts() -> None:
    # The bounds themselves are accepted: the station gets as far as its loop.
    args = slave_args("--spin-us", "0", "--clock-offset-ms", "-86400000", "--clock-step-ms", "86400000",
                      "--duration-s", "31536000", "-e", "tcp/localhost:1")
    args.remove("--quiet")
    proc = subprocess.Popen([sys.executable, "-m", "slave_station.station", *args], cwd=ROOT,
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    try:
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.append(proc.stderr.readline()), daemon=True)
        reader.start()
        reader.join(TIMEOUT_S)
        assert lines and "started: epoch" in lines[0], lines
    finally:
        proc.kill()
        proc.wait()


# -- 3: the secure-profile generator ---------------------------------------------------------------


def profile(tmp_path: Path, *extra: str) -> list[str]:
    return ["--pair", "lab1", "--out", str(tmp_path / "profile"), "--slave-endpoint", "tls/127.0.0.1:7447",
            "--make-test-certificates", *extra]


def test_the_profile_refuses_an_out_directory_it_cannot_create(tmp_path: Path, capsys) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    args = profile(tmp_path)
    args[args.index("--out") + 1] = str(blocker / "x")
    assert secure_profile.main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("teleop-secure-profile: error: --out ") and "Not a directory" in err, err


@pytest.mark.parametrize("days", ["-1", "0", "100000000", "nan", "inf"])
def test_the_profile_refuses_a_validity_out_of_range(days: str, tmp_path: Path, capsys) -> None:
    assert secure_profile.main(profile(tmp_path, "--days", days)) == 2
    err = capsys.readouterr().err
    assert err.startswith("teleop-secure-profile: error: --days ") and "3650" in err, err
    assert not (tmp_path / "profile").exists(), "nothing is written for bad input"


def test_the_profile_refuses_a_binary_password_file(tmp_path: Path, capsys) -> None:
    for name, data in (("latin1", b"\xff\xfepass\n"), ("nul", b"pa\x00ss\n")):
        secret = tmp_path / name
        secret.write_bytes(data)
        assert secure_profile.main(profile(tmp_path, "--password-file", f"slave={secret}")) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"teleop-secure-profile: error: --password-file slave={secret}: "), err


@pytest.mark.parametrize("endpoint", ["tls/héllo:7447", "tls/999.1.1.1:7447", "tls/[zz]:7447",
                                      "tls/::1:7447", "tls/127.0.0.1:99999"])
def test_the_profile_refuses_an_endpoint_no_certificate_or_zenoh_could_use(endpoint: str, tmp_path: Path,
                                                                            capsys) -> None:
    args = profile(tmp_path)
    args[args.index("--slave-endpoint") + 1] = endpoint
    assert secure_profile.main(args) == 2
    assert capsys.readouterr().err.startswith("teleop-secure-profile: error: "), endpoint


def test_the_profile_command_is_named_as_installed(capsys) -> None:
    with pytest.raises(SystemExit):
        secure_profile.main(["--help"])
    assert capsys.readouterr().out.startswith("usage: teleop-secure-profile ")
    code, err = run_command("runtime.secure_profile", "--pair", "lab1")
    assert code == 2 and err.startswith("usage: teleop-secure-profile "), err


# -- 4: the e-stop says when it reached no one ------------------------------------------------------


def test_the_estop_that_reaches_no_one_says_so_and_fails() -> None:
    code, err = run_command("runtime.estop", "engage", "--timeout", "0.5", "-e",
                            f"tcp/127.0.0.1:{free_loopback_port()}")
    assert code == 1, err
    assert "could not reach any zenoh peer or router" in err and "NOT sent" in err, err
    assert "Traceback" not in err


def test_the_estop_timeout_is_checked(capsys) -> None:
    for value in ("nan", "-1", "61"):
        with pytest.raises(SystemExit) as exited:
            estop.main(["engage", "--timeout", value])
        assert exited.value.code == 2
        assert "argument --timeout:" in capsys.readouterr().err


# -- 5: connect endpoints that can never be dialled ------------------------------------------------


@pytest.mark.parametrize(("module", "args"), [
    ("master_station.station", ["--config", str(PAPER), "--no-sched-fifo", "--quiet"]),
    ("runtime.estop", ["engage", "--timeout", "0"]),
    ("runtime.router", ["-l", "tcp/127.0.0.1:0"]),
])
def test_an_invalid_ipv4_connect_endpoint_is_refused(module: str, args: list[str]) -> None:
    # The master waited forever "for the slave" on this address.
    code, err = run_command(module, *args, "-e", "tcp/999.1.1.1:1")
    assert_refused(code, err, "error: --connect tcp/999.1.1.1:1:", "not an IPv4 address")


@pytest.mark.parametrize("endpoints", ['["tcp/999.1.1.1:1"]',
                                       '{peer: ["tcp/127.0.0.1:7447", "tcp/999.1.1.1:1"]}'])
def test_an_invalid_connect_endpoint_in_a_zenoh_file_is_refused_naming_the_file(tmp_path: Path,
                                                                                endpoints: str) -> None:
    # zenoh takes a list, or one list per session mode; either way the master waited forever.
    config = tmp_path / "zenoh.json5"
    config.write_text(f"{{connect: {{endpoints: {endpoints}}}}}")
    code, err = run_command("master_station.station", "--config", str(PAPER), "--no-sched-fifo", "--quiet",
                            "-c", str(config))
    assert_refused(code, err, f"error: {config}: connect/endpoints: tcp/999.1.1.1:1:", "not an IPv4 address")


def test_connect_flags_replace_the_zenoh_file_s_endpoints(tmp_path: Path) -> None:
    config = tmp_path / "zenoh.json5"
    config.write_text('{connect: {endpoints: ["tcp/999.1.1.1:1"]}}')
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    args = parser.parse_args(["-c", str(config), "-e", "tcp/127.0.0.1:7447"])
    config = zenoh_config(zenoh_options(args))
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_a_connect_host_that_does_not_resolve_is_refused(monkeypatch) -> None:
    from runtime.endpoint import connect_endpoint_problem

    def no_such_host(*args, **kwargs):
        raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")

    monkeypatch.setattr(socket, "getaddrinfo", no_such_host)
    problem = connect_endpoint_problem("tcp/slave.lab.invalid:7447")
    assert problem is not None and "'slave.lab.invalid' does not resolve" in problem


@pytest.mark.parametrize(("endpoint", "words"), [
    ("tcp/127.0.0.1:99999", "port from 1 to 65535"),
    ("tcp/127.0.0.1:0", "port from 1 to 65535"),
    ("tcp/127.0.0.1", "port from 1 to 65535"),
    ("tcp/:7447", "no host"),
    ("tcp/1.2.3:7447", "not an IPv4 address"),
    ("tls/[zz]:7447", "not an IPv6 address"),
    ("tcp/::1:7447", "in brackets"),
    ("nonsense", "PROTOCOL/ADDRESS"),
])
def test_connect_endpoint_problems(endpoint: str, words: str) -> None:
    from runtime.endpoint import connect_endpoint_problem

    problem = connect_endpoint_problem(endpoint)
    assert problem is not None and words in problem, problem


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tls/localhost:7447",
                                      "udp/127.0.0.1:7447?iface=lo", "unixsock-stream//tmp/zenoh.sock"])
def test_connect_endpoints_that_may_work_pass(endpoint: str) -> None:
    from runtime.endpoint import connect_endpoint_problem

    assert connect_endpoint_problem(endpoint) is None


# -- 6: --help is plain text ------------------------------------------------------------------------


@pytest.mark.parametrize("command", [router.main, estop.main])
def test_help_has_no_rst_markup(command, capsys) -> None:
    with pytest.raises(SystemExit) as exited:
        command(["--help"])
    assert exited.value.code == 0
    out = capsys.readouterr().out
    assert "``" not in out and ":data:" not in out, out
    assert "teleop-" in out


def test_free_loopback_ports_asked_for_together_are_distinct(monkeypatch) -> None:
    # A station, its peer and a collector each bind one of several ports asked for before any is bound;
    # the kernel may offer a probed port again once the probe is closed. Here it offers 40001 twice.
    import runtime.transport as transport

    offered = iter([40001, 40001, 40002])

    class Probe:
        def __enter__(self) -> Probe:
            return self

        def __exit__(self, *exc: object) -> None:
            pass

        def bind(self, address: tuple[str, int]) -> None:
            assert address[0] == "127.0.0.1"

        def getsockname(self) -> tuple[str, int]:
            return "127.0.0.1", next(offered)

    monkeypatch.setattr(transport, "_HANDED_OUT", set())
    monkeypatch.setattr(transport.socket, "socket", Probe)
    assert [transport.free_loopback_port(), transport.free_loopback_port()] == [40001, 40002]


def test_listener_ports_are_drawn_below_the_ephemeral_range() -> None:
    # A port of the ephemeral range can become the local end of any outgoing connection between the
    # probe and the listener's bind.
    from runtime.transport import _ephemeral_low, free_loopback_port

    low = _ephemeral_low()
    if low <= 20000:
        pytest.skip(f"no room below this kernel's ephemeral range (it starts at {low})")
    ports = [free_loopback_port() for _ in range(50)]
    assert len(set(ports)) == 50 and all(20000 <= port < low for port in ports)
