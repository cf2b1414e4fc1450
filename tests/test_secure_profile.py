"""The secure profile: mutual TLS, user/password and ACL keep forged master states and e-stops away.

Both tests run the same scenario, on loopback and across two network namespaces: a throw-away CA and
certificates, the generated configuration of every role, the slave and the master (which also listens,
for the e-stop operator and the recorder), and an observer with the recorder's identity. Once both run,
one attacker process tries, all at once, every way in it could have (no credentials, a certificate
without a password, a wrong password, a certificate from another CA, the slave's identity, certificates
and passwords of different roles, the identity of a role that may not publish control streams) and from
each publishes master states 1000 m away, stamped with the live master's epoch and sequence numbers far
ahead (the slave would accept them, and then refuse the real master's as out of order), garbage, and
e-stop engagements. None may reach either station: no emergency stop, no forged sequence number echoed in
the feedback, no rejection of the kinds an arriving attack causes, no jump of the slave. Two controls
show the observation would have caught them: the legitimate e-stop operator stops and re-arms both
stations, and a peer holding the master's stolen key and password gets through. A first, quick test
checks the generator's files.

This module also runs as ``python -m tests.test_secure_profile observe|attack ...``: the observer and
the attacker run as processes, inside the namespaces when there are namespaces.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from common.messages import envelope
from runtime.secure_profile import (
    ROLES,
    Topology,
    load_identities,
    make_test_certificates,
    session_config,
    write_profile,
)
from runtime.transport import free_loopback_port
from tests.conftest import SCENARIOS
from tests.stations import netns_unavailable, two_hosts

#: Real-time processes: these tests run on their own, before the parallel part of the suite.
pytestmark = pytest.mark.realtime

PAPER = SCENARIOS / "paper_example.toml"
#: Forged master states carry sequence numbers this far ahead of the live master's.
FORGED_AHEAD = 10**6
FORGED_POSITION_M = 1000.0
#: Rejections an arriving attack would cause; "stale" and "from_future" are left out, since a loaded
#: machine's stalls cause those.
ATTACK_REJECTIONS = ("malformed", "wrong_version", "non_finite", "foreign_epoch", "duplicate", "out_of_order",
                     "seq_jump")
#: Attacks refused before any session exists (TLS or user/password), and attacks by a peer that
#: authenticates but whose identity the slave's ACL does not let publish.
REFUSED_AT_AUTHENTICATION = ("no_credentials", "certificate_only", "wrong_password", "foreign_ca",
                             "slave_identity")
REFUSED_BY_ACL = ("slave_certificate_estop_password", "master_certificate_estop_password",
                  "recorder_certificate_master_password", "recorder_identity")


# -- the observer and the attacker (run as processes) ---------------------------------------------


def _observe(pair: str, config_file: str) -> None:
    import zenoh

    from common.messages import MasterState, SlaveFeedback, SlaveTruth, Status
    from common.wire import WireDecoder

    # A Status carries NaN latencies while its station receives nothing: it is data, not garbage.
    decoders = {"master/status": WireDecoder(Status, require_finite=False),
                "slave/status": WireDecoder(Status, require_finite=False),
                "master/state": WireDecoder(MasterState), "slave/feedback": WireDecoder(SlaveFeedback),
                "slave/truth": WireDecoder(SlaveTruth)}
    lock = threading.Lock()
    seen: dict = {"status": {}, "master": None, "max_feedback_master_seq": -1, "max_abs_slave_m": 0.0,
                  "counts": {}}
    prefix = f"teleop/{pair}/"

    def on_sample(sample: zenoh.Sample) -> None:
        name = str(sample.key_expr)[len(prefix):]
        decoder = decoders.get(name)
        message = decoder.decode(sample.payload.to_bytes()) if decoder else None
        if message is None or isinstance(message, str):
            return
        with lock:
            seen["counts"][name] = seen["counts"].get(name, 0) + 1
            if isinstance(message, Status):
                seen["status"][message.station] = {"state": message.state,
                                                   "rejected": dict(message.rejected.items()),
                                                   "transitions": message.transitions, "ticks": message.ticks}
            elif isinstance(message, MasterState):
                seen["master"] = {"epoch": message.epoch, "seq": message.seq}
            elif isinstance(message, SlaveFeedback):
                seen["max_feedback_master_seq"] = max(seen["max_feedback_master_seq"], message.master_seq)
            else:
                seen["max_abs_slave_m"] = max(seen["max_abs_slave_m"], abs(message.slave_position_m))

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(zenoh.Config.from_file(config_file)) as session:
        session.declare_subscriber(f"{prefix}**", on_sample)
        while not stop.wait(0.1):
            with lock:
                line = json.dumps(seen)
            print(line, flush=True)


def _attack(pair: str, epoch: str, seq: int, estop: bool, attacks: list[str]) -> None:
    import zenoh

    from common.messages import EmergencyStop, MasterState
    from common.wire import encode

    def one(config_file: str, name: str) -> dict:
        with zenoh.open(zenoh.Config.from_file(config_file)) as session:
            deadline = time.monotonic() + 3.0
            while not list(session.info.peers_zid()) and time.monotonic() < deadline:
                time.sleep(0.05)
            peers = len(list(session.info.peers_zid()))
            state = session.declare_publisher(f"teleop/{pair}/master/state")
            # Whether a station declared its master/state subscriber to us, i.e. whether our puts will
            # be sent at all (they are then dropped, if at all, by the station's ingress rule).
            deadline = time.monotonic() + (2.0 if peers else 0.0)
            while not state.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.05)
            matching = state.matching_status.matching
            for i in range(200):
                state.put(encode(MasterState(
                    **envelope(seq + FORGED_AHEAD + i, time.monotonic_ns(), time.time_ns(), epoch),
                    position_m=FORGED_POSITION_M, velocity_m_per_s=0.0, operator_force_N=0.0,
                    feedback_force_N=0.0, reference_m=FORGED_POSITION_M, tick=10**9)))
                time.sleep(0.001)
            wrong_version = MasterState(schema_version=99, **envelope(0, 0, 0), position_m=0.0,
                                        velocity_m_per_s=0.0, operator_force_N=0.0, feedback_force_N=0.0,
                                        reference_m=0.0)
            for garbage in (b"\x00garbage", b"", encode(wrong_version)):
                state.put(garbage)
            # The e-stop as its operator sends it, and as one station passes it on to the other.
            for i in range(5 if estop else 0):
                command = encode(EmergencyStop(**envelope(i, time.monotonic_ns(), time.time_ns()),
                                               engaged=True, reason=f"attack {name}"))
                for target in ("estop", "slave/estop/relay", "master/estop/relay"):
                    for _ in session.get(f"teleop/{pair}/{target}", payload=command, timeout=0.2):
                        pass
                time.sleep(0.02)
            time.sleep(0.3)
        return {"name": name, "peers": peers, "matching": matching}

    # All at once, as several intruders would: the attack phase then lasts seconds, not tens of them.
    results: list[dict] = []
    threads = []
    for item in attacks:
        name, _, config_file = item.partition("=")
        threads.append(threading.Thread(target=lambda c=config_file, n=name: results.append(one(c, n))))
        threads[-1].start()
    for thread in threads:
        thread.join()
    for result in results:
        print(json.dumps(result), flush=True)


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.test_secure_profile")
    commands = parser.add_subparsers(dest="command", required=True)
    observe = commands.add_parser("observe")
    observe.add_argument("--pair", required=True)
    observe.add_argument("-c", dest="config", required=True)
    attack = commands.add_parser("attack")
    attack.add_argument("--pair", required=True)
    attack.add_argument("--epoch", required=True)
    attack.add_argument("--seq", type=int, required=True)
    attack.add_argument("--no-estop", dest="estop", action="store_false")
    attack.add_argument("attacks", nargs="+", metavar="NAME=CONFIG")
    args = parser.parse_args(argv)
    if args.command == "observe":
        _observe(args.pair, args.config)
    else:
        _attack(args.pair, args.epoch, args.seq, args.estop, args.attacks)
    return 0


# -- the scenario ---------------------------------------------------------------------------------


class _Observer:
    """Reads the observer process's snapshots as they come (a full pipe would stall it)."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.latest: dict | None = None
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            try:
                self.latest = json.loads(line)
            except json.JSONDecodeError:
                continue

    def status(self, station: str) -> dict:
        return (self.latest or {}).get("status", {}).get(station, {})

    def wait_for(self, predicate, timeout_s: float, what: str) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.latest is not None and predicate(self):
                return self.latest
            time.sleep(0.05)
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; last: {self.latest}")


def _both(state: str):
    return lambda o: o.status("master").get("state") == state and o.status("slave").get("state") == state


def _write_json(path: Path, config: dict) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(config))
    return str(path)


def _attack_configs(
    tmp: Path, pki: Path, foreign: Path, identities: dict, topology: Topology
) -> dict[str, str]:
    """One peer configuration per attack, dialling both stations, with no ACL of its own."""
    targets = [topology.slave_endpoint, topology.master_endpoint]
    ca = pki / "ca.pem"
    master, slave = identities["master"], identities["slave"]
    estop, recorder = identities["estop"], identities["recorder"]

    def peer(cert_dir: Path | None, role: str | None, user: str | None, password: str | None) -> dict:
        cert = cert_dir / f"{role}.pem" if cert_dir else None
        key = cert_dir / f"{role}.key" if cert_dir else None
        return session_config([], targets, ca, cert, key, user=user, password=password)

    configs = {
        "no_credentials": peer(None, None, None, None),
        "certificate_only": peer(pki, "master", None, None),
        "wrong_password": peer(pki, "master", master.user, master.password + "x"),
        # The right CA name, the master's common name and password: only the issuer is wrong.
        "foreign_ca": peer(foreign, "master", master.user, master.password),
        "slave_identity": peer(pki, "slave", slave.user, slave.password),
        "slave_certificate_estop_password": peer(pki, "slave", estop.user, estop.password),
        # A role is its certificate and its password together: either alone is not enough.
        "master_certificate_estop_password": peer(pki, "master", estop.user, estop.password),
        "recorder_certificate_master_password": peer(pki, "recorder", master.user, master.password),
        "recorder_identity": peer(pki, "recorder", recorder.user, recorder.password),
        "stolen_master_identity": peer(pki, "master", master.user, master.password),
    }
    return {name: _write_json(tmp / "attacks" / f"{name}.json5", c) for name, c in configs.items()}


def _run_attacks(processes, prefix: tuple[str, ...], pair: str, live: dict, configs: dict[str, str],
                 names: tuple[str, ...], estop: bool = True) -> dict[str, dict]:
    args = ["attack", "--pair", pair, "--epoch", str(live["epoch"]), "--seq", str(live["seq"])]
    if not estop:
        args.append("--no-estop")
    proc = processes.start(f"attack-{names[0]}", "tests.test_secure_profile", *args,
                           *(f"{n}={configs[n]}" for n in names), prefix=prefix)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    reports = {r["name"]: r for r in map(json.loads, out.splitlines())}
    assert set(reports) == set(names), out
    return reports


def _secure_pair(processes, tmp: Path, slave_host: str, master_host: str, slave_prefix: tuple[str, ...],
                 master_prefix: tuple[str, ...], slave_listen: str | None = None,
                 master_listen: str | None = None, ports: tuple[int, int] = (7447, 7448)) -> None:
    pair = f"sec-{uuid.uuid4().hex[:8]}"
    slave_ep, master_ep = f"tls/{slave_host}:{ports[0]}", f"tls/{master_host}:{ports[1]}"
    topology = Topology(slave_ep, slave_listen or slave_ep, master_ep, master_listen or master_ep)
    hosts = {"slave": [slave_host], "master": [master_host]}
    pki = make_test_certificates(tmp / "pki", pair, hosts)
    foreign = make_test_certificates(tmp / "foreign", pair, hosts, ca_name=f"teleop {pair} test CA impostor")
    users = {role: f"teleop-{pair}-{role}" for role in ROLES}
    passwords = {role: uuid.uuid4().hex for role in ROLES}
    identities = load_identities(pki, topology, users, passwords)
    files = write_profile(tmp / "profile", pair, topology, identities, pki / "ca.pem")
    attacks = _attack_configs(tmp, pki, foreign, identities, topology)
    # Access, not timing, is under test: the normal scheduler spares the other processes on the machine.
    common = ["--config", str(PAPER), "--pair", pair, "--quiet", "--no-sched-fifo"]
    slave = processes.start("slave", "slave_station.station", *common, "-c", str(files["slave"]),
                            prefix=slave_prefix)
    master = processes.start("master", "master_station.station", *common, "-c", str(files["master"]),
                             prefix=master_prefix)
    observer = _Observer(processes.start("observer", "tests.test_secure_profile", "observe", "--pair", pair,
                                         "-c", str(files["recorder"]), prefix=master_prefix))
    observer.wait_for(_both("running"), 40, "both stations running under the secure profile")
    time.sleep(1.0)
    before = observer.latest
    live = before["master"]

    reports = _run_attacks(processes, master_prefix, pair, live, attacks,
                           REFUSED_AT_AUTHENTICATION + REFUSED_BY_ACL)
    time.sleep(0.5)
    after = observer.wait_for(_both("running"), 10, "both stations still running after the attacks")
    for name in REFUSED_AT_AUTHENTICATION:
        assert reports[name]["peers"] == 0, f"{name}: a session was established: {reports[name]}"
    for name in REFUSED_BY_ACL:
        assert reports[name]["peers"] >= 1, f"{name} should authenticate (the ACL stops it): {reports[name]}"
    # The slave declares its master/state subscriber to the recorder identity, so that attacker's forged
    # states were sent: only the slave's ingress rule dropped them.
    assert reports["recorder_identity"]["matching"], reports["recorder_identity"]
    for station in ("slave", "master"):
        # A loaded machine's stalls may trip the 50 ms watchdog (running -> safe -> running); an
        # emergency stop can only come from a message.
        changes = [t for t in after["status"][station]["transitions"]
                   if t not in before["status"][station]["transitions"]]
        assert not [t for t in changes if "-> estop" in t], f"the {station} was stopped: {changes}"
        was, now = before["status"][station]["rejected"], after["status"][station]["rejected"]
        for reason in ATTACK_REJECTIONS:
            assert now[reason] == was[reason], f"the {station} refused {reason} messages: an attack got in"
    forged_seq = live["seq"] + FORGED_AHEAD
    assert after["max_feedback_master_seq"] < forged_seq, "the slave used a forged master state"
    assert after["max_abs_slave_m"] < 1.0, "the slave moved towards a forged position"
    assert after["status"]["slave"]["ticks"] > before["status"]["slave"]["ticks"]

    # Control 1: the legitimate e-stop operator reaches both stations, and the observer sees it.
    for action, state in (("engage", "estop"), ("rearm", "running")):
        proc = processes.start(f"estop-{action}", "runtime.estop", action, "--pair", pair, "-c",
                               str(files["estop"]), prefix=master_prefix)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        observer.wait_for(_both(state), 10, f"both stations {state} after the e-stop operator's {action}")

    # Control 2: stolen master credentials are not something the profile can stop; the same forgery
    # then arrives (the states are refused as sequence jumps, the e-stop is obeyed), which shows that the
    # observation above would have seen it.
    live = observer.latest["master"]
    jumps = after["status"]["slave"]["rejected"]["seq_jump"]
    stolen = _run_attacks(processes, master_prefix, pair, live, attacks, ("stolen_master_identity",))
    assert stolen["stolen_master_identity"]["peers"] >= 1
    seen = observer.wait_for(lambda o: o.status("slave").get("state") == "estop"
                             and o.status("slave")["rejected"]["seq_jump"] > jumps,
                             10, "the stolen identity's forged state and e-stop at the slave")
    assert seen["max_abs_slave_m"] < 1.0, "the slave moved towards a forged position"
    malformed = after["status"]["slave"]["rejected"]["malformed"]
    assert seen["status"]["slave"]["rejected"]["malformed"] > malformed, "the garbage was not counted"

    for name, proc in (("slave", slave), ("master", master)):
        proc.send_signal(signal.SIGINT)
        code, err = processes.output(name, timeout_s=30)
        assert code == 0 and "stopped after" in err, err


def test_generator_writes_one_private_bundle_per_host(tmp_path: Path, capsys) -> None:
    import zenoh

    from runtime.secure_profile import main

    out = tmp_path / "profile"
    args = ["--pair", "lab1", "--out", str(out), "--slave-endpoint", "tls/192.0.2.10:7447",
            "--slave-listen", "tls/0.0.0.0:7447", "--master-endpoint", "tls/192.0.2.20:7448"]
    assert main([*args, "--make-test-certificates"]) == 0
    for role in ROLES:
        config = out / role / f"{role}.json5"
        zenoh.Config.from_file(str(config))  # zenoh 1.10 accepts every key
        for secret in (config, out / role / f"{role}.key"):
            assert secret.stat().st_mode & 0o077 == 0, f"{secret} is readable by others"
    # A listener admits only the roles that connect to it.
    admitted = {line.split(":")[0] for line in (out / "slave" / "users.txt").read_text().splitlines()}
    assert admitted == {"teleop-lab1-master", "teleop-lab1-estop", "teleop-lab1-recorder"}
    admitted = {line.split(":")[0] for line in (out / "master" / "users.txt").read_text().splitlines()}
    assert admitted == {"teleop-lab1-estop", "teleop-lab1-recorder"}
    assert not (out / "estop" / "users.txt").exists() and not (out / "pki" / "ca.key").stat().st_mode & 0o077
    # The slave's certificate names 192.0.2.10; a slave dialled elsewhere would fail verify_name_on_connect.
    moved = list(args)
    moved[moved.index("--slave-endpoint") + 1] = "tls/192.0.2.99:7447"
    capsys.readouterr()
    assert main([*moved, "--certs", str(out / "pki")]) == 2
    assert "verify_name_on_connect" in capsys.readouterr().err


def test_secure_profile_on_loopback(processes, tmp_path: Path) -> None:
    ports = (free_loopback_port(), free_loopback_port())
    _secure_pair(processes, tmp_path, "127.0.0.1", "127.0.0.1", (), (), ports=ports)


def test_secure_profile_across_two_network_namespaces(processes, tmp_path: Path) -> None:
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    with two_hosts(214) as hosts:
        try:
            # The slave binds every address of its host, as on a real one; the others dial its veth address.
            _secure_pair(processes, tmp_path, hosts.addr_a, hosts.addr_b, hosts.prefix_a, hosts.prefix_b,
                         slave_listen="tls/0.0.0.0:7447")
        finally:
            processes.stop_all()


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
