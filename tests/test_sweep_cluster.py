"""``sweep --scheduler``: the batches on a Dask cluster (two worker processes on loopback).

The reference is the same sweep run locally, by the same command: the cluster must give the same
sweep.csv, also when one of its workers is killed while it runs a batch.
"""

from __future__ import annotations

import os
import signal
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from scenarios.cli import main
from tests.conftest import PAPER, cli_process, wait_while_running

distributed = pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def cluster() -> Iterator[tuple[str, distributed.Client]]:
    # Every port the cluster opens is a free one on loopback, its dashboard's too (None means 8787).
    with distributed.LocalCluster(processes=True, n_workers=2, threads_per_worker=1, host="127.0.0.1",
                                  dashboard_address="127.0.0.1:0") as local, \
            distributed.Client(local.scheduler_address, set_as_default=False) as client:
        yield local.scheduler_address, client


# Four batches (a batch holds runs of one length), two runs each.
GRID = ["--set", "duration_s=2,2.5,3,3.5", "--set", "controller.K2=0.5,2",
        "--set", "link.master_to_slave.loss=0.1"]


def sweep(out: Path, *more: str) -> str:
    assert main(["sweep", str(PAPER), *GRID, "--out", str(out), "--quiet", *more]) == 0
    return (out / "sweep.csv").read_text()


def test_a_sweep_on_a_cluster_gives_the_local_sweep_csv(tmp_path: Path,
                                                         cluster: tuple[str, distributed.Client]) -> None:
    address, _ = cluster
    local = sweep(tmp_path / "local")
    assert sweep(tmp_path / "cluster", "--scheduler", address, "--record") == local
    assert len(local.splitlines()) == 9
    for i in range(8):
        assert (tmp_path / "cluster" / "runs" / str(i) / "summary.json").read_text() == (
            tmp_path / "local" / "runs" / str(i) / "summary.json").read_text()
        assert (tmp_path / "cluster" / "runs" / str(i) / "recording.mcap").stat().st_size > 0


def test_a_killed_workers_batch_is_run_again(tmp_path: Path, cluster: tuple[str, distributed.Client]) -> None:
    address, client = cluster
    # Long runs, so that a worker is killed while it is in a batch (loading its compiled loops or
    # running them: either way the batch is lost with it).
    grid = ["--set", "duration_s=400,401", "--set", "controller.K2=0.5,2"]
    local = tmp_path / "local"
    assert main(["sweep", str(PAPER), *grid, "--out", str(local), "--quiet"]) == 0
    with cli_process("sweep", str(PAPER), *grid, "--scheduler", address, "--out", str(tmp_path / "remote"),
                     "--quiet") as proc:
        busy: list[str] = []

        def taken() -> bool:
            busy[:] = [worker for worker, keys in client.processing().items() if keys]
            return bool(busy)

        wait_while_running(proc, taken, 120, "a worker taking a batch")
        victim = busy[0]  # at once: a batch of these runs lasts a fraction of a second
        pid = client.run(os.getpid, workers=[victim])[victim]
        os.kill(pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert pid not in client.run(os.getpid).values()  # the batch went to a worker that was alive
    assert (tmp_path / "remote" / "sweep.csv").read_text() == (local / "sweep.csv").read_text()


def test_an_unreachable_scheduler_is_bad_input_at_once(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as free:
        free.bind(("127.0.0.1", 0))
        port = free.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    start = time.monotonic()
    code = main(["sweep", str(PAPER), "--set", "controller.K2=1,2", "--scheduler", address,
                 "--out", str(tmp_path)])
    assert code == 2 and time.monotonic() - start < 3.0
    err = capsys.readouterr().err
    assert address in err and "connection refused" in err
    assert not (tmp_path / "sweep.csv").exists()


def test_a_scheduler_that_is_no_address_is_bad_input(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sweep", str(PAPER), "--set", "controller.K2=1,2", "--scheduler", "tcp://nohost.invalid:1",
                 "--out", str(tmp_path)]) == 2
    assert "nohost.invalid" in capsys.readouterr().err
