"""Helpers for tests that run the station processes: ports, processes that are always stopped, and a
collector that listens to every key of a pair.

Loopback only, unique ports, multicast scouting off; every process started is killed by pid at the end
of the test, whatever happens.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import zenoh

from common.messages import (
    MASTER_STATUS,
    SLAVE_STATUS,
    STREAM_TYPES,
    Status,
)
from common.wire import WireDecoder
from runtime.transport import peer_config

#: As the recorder decodes: a Status with NaN latencies (no input in its window) is data, not garbage.
DECODERS = {name: WireDecoder(kind, require_finite=False) for name, kind in STREAM_TYPES.items()}


class Processes:
    """Starts station processes and kills every one of them at the end."""

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, module: str, *args: str, prefix: tuple[str, ...] = ()) -> subprocess.Popen:
        """Run ``python -m module args`` (after ``prefix``, e.g. ``ip netns exec NS``)."""
        proc = subprocess.Popen(
            [*prefix, sys.executable, "-m", module, *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        self.procs[name] = proc
        return proc

    def stop_all(self) -> None:
        """Kill every process, and echo what each wrote to standard error (pytest shows it on a failure).

        A process still running is first sent SIGUSR2, on which the stations and the recorder print their
        threads' stacks: where one that should have ended is stuck.
        """
        running = [proc for proc in self.procs.values() if proc.poll() is None]
        for proc in running:
            proc.send_signal(signal.SIGUSR2)
        if running:
            time.sleep(0.2)
        for name, proc in self.procs.items():
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=30)
            if proc.stderr is not None and not proc.stderr.closed:
                err = proc.stderr.read()
                proc.stderr.close()
                if err:
                    print(f"--- {name} (exit code {proc.returncode}), its standard error:\n{err}",
                          file=sys.stderr)

    def output(self, name: str, timeout_s: float = 30.0) -> tuple[int, str]:
        """Wait for a process to end; its exit code and standard error."""
        _, err = self.procs[name].communicate(timeout=timeout_s)
        return self.procs[name].returncode, err


def station_args(config: Path, pair: str, listen: int | None, connect: list[int], *extra: str) -> list[str]:
    args = ["--config", str(config), "--pair", pair, "--quiet", *extra]
    if listen is not None:
        args += ["-l", f"tcp/127.0.0.1:{listen}"]
    for port in connect:
        args += ["-e", f"tcp/127.0.0.1:{port}"]
    return args


class Collector:
    """Every decoded message of a pair, with its arrival time (the collector's monotonic clock)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.messages: dict[str, list[tuple[int, object]]] = defaultdict(list)

    def on_sample(self, pair: str, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr)[len(f"teleop/{pair}/"):]
        decoder = DECODERS.get(name)
        if decoder is None:
            return
        message = decoder.decode(sample.payload.to_bytes())
        if not isinstance(message, str):
            with self.lock:
                self.messages[name].append((time.monotonic_ns(), message))

    def get(self, name: str) -> list:
        with self.lock:
            return [m for _, m in self.messages[name]]

    def wait_for(self, predicate, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate(self):
                return
            time.sleep(0.05)
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; {self.describe()}")

    def describe(self) -> str:
        """What was received: messages per stream and each station's newest Status (for a failure)."""
        with self.lock:
            counts = {name: len(messages) for name, messages in self.messages.items() if messages}
        parts = [f"received {counts or 'nothing'}"]
        for station in ("master", "slave"):
            status = self.latest_status(station)
            if status is not None:
                parts.append(f"{station}: {status.state}, round trip {status.round_trip_ns} ns, latency p50 "
                             f"{status.latency_p50_ms} ms, rejected {dict(status.rejected)}, "
                             f"transitions {status.transitions}")
        return "; ".join(parts)

    def latest_status(self, station: str) -> Status | None:
        statuses = self.get(MASTER_STATUS if station == "master" else SLAVE_STATUS)
        return statuses[-1] if statuses else None


@contextmanager
def collector(pair: str, port: int) -> Iterator[Collector]:
    """Listen on ``port`` (the stations connect to it, so it sees them from their first message)."""
    sink = Collector()
    with zenoh.open(peer_config(listen=[f"tcp/127.0.0.1:{port}"])) as session:
        session.declare_subscriber(f"teleop/{pair}/**", lambda sample: sink.on_sample(pair, sample))
        yield sink


@dataclass(frozen=True)
class HostPair:
    """Two network namespaces joined by a veth pair: host A at ``addr_a``, host B at ``addr_b``."""

    prefix_a: tuple[str, ...]
    prefix_b: tuple[str, ...]
    addr_a: str
    addr_b: str


def netns_unavailable() -> str | None:
    """Why two network namespaces cannot be made here, or None when they can."""
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    if shutil.which("ip") is None:
        return "iproute2's ip command is not installed"
    probe = subprocess.run(["ip", "netns", "list"], capture_output=True, check=False)
    if probe.returncode != 0:
        return f"ip netns is unavailable: {probe.stderr.decode().strip()}"
    return None


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@contextmanager
def two_hosts(second_octet: int) -> Iterator[HostPair]:
    """Make two namespaces joined by a veth pair, and delete them (and the veth) afterwards.

    The addresses are a /30 of 10.<second_octet>.x.0 inside namespaces made here: no other host can see
    them. Commands run in a host with its prefix, e.g. ``("ip", "netns", "exec", name)``.
    """
    tag = uuid.uuid4().hex[:6]
    host_a, host_b = f"tha{tag}", f"thb{tag}"
    subnet = int(tag[:2], 16)
    addr_a, addr_b = f"10.{second_octet}.{subnet}.1", f"10.{second_octet}.{subnet}.2"
    try:
        _ip("netns", "add", host_a)
        _ip("netns", "add", host_b)
        _ip("link", "add", f"va{tag}", "type", "veth", "peer", "name", f"vb{tag}")
        _ip("link", "set", f"va{tag}", "netns", host_a)
        _ip("link", "set", f"vb{tag}", "netns", host_b)
        for host, dev, addr in ((host_a, f"va{tag}", addr_a), (host_b, f"vb{tag}", addr_b)):
            _ip("-n", host, "addr", "add", f"{addr}/30", "dev", dev)
            _ip("-n", host, "link", "set", dev, "up")
            _ip("-n", host, "link", "set", "lo", "up")
        yield HostPair(("ip", "netns", "exec", host_a), ("ip", "netns", "exec", host_b), addr_a, addr_b)
    finally:
        for host in (host_a, host_b):
            subprocess.run(["ip", "netns", "del", host], check=False, capture_output=True)
