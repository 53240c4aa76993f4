"""A stopped command stops its workers: Ctrl-C or SIGTERM ends the jobs a process pool is running (their work is
lost, nothing else), and `crowdfm` turns SIGTERM into the same clean-up as Ctrl-C (exit status 143, one line).

Before, a SIGTERM to `crowdfm bench --workers 2` ended the main process only: its workers ran their episodes to
the end and wrote them into the output folder after the command had gone."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from crowdfm import cli
from crowdfm.parallel import PoolExecutor


def slow_job(folder: str) -> None:
    """Marks that it started, sleeps, marks that it finished (which a stopped pool must never reach)."""
    Path(folder, f"started_{os.getpid()}").write_text("")
    time.sleep(60)
    Path(folder, "finished").write_text("")


def _wait_for(predicate, seconds: float) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not yet reaped) counts as gone
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.parametrize("interrupt", [KeyboardInterrupt, cli.Terminated])
def test_an_interrupt_ends_the_running_jobs_of_a_pool(tmp_path, interrupt):
    start = time.monotonic()
    with pytest.raises(interrupt):
        with PoolExecutor(2) as pool:
            jobs = [pool.submit(slow_job, str(tmp_path)) for _ in range(3)]  # 2 run, 1 waits
            assert _wait_for(lambda: len(list(tmp_path.glob("started_*"))) == 2, 30), "the workers never started"
            raise interrupt()
    assert time.monotonic() - start < 30  # not the 60 s of a job
    pids = [int(p.name.split("_")[1]) for p in tmp_path.glob("started_*")]
    assert len(pids) == 2 and _wait_for(lambda: not any(_alive(pid) for pid in pids), 10)
    time.sleep(0.5)
    assert not (tmp_path / "finished").exists() and len(list(tmp_path.glob("started_*"))) == 2  # the third never ran
    assert all(job.future.cancelled() or job.future.done() for job in jobs)


def test_another_error_lets_the_running_jobs_finish(tmp_path):
    with pytest.raises(ValueError):
        with PoolExecutor(2) as pool:
            pool.submit(short_job, str(tmp_path))
            assert _wait_for(lambda: (tmp_path / "short_started").exists(), 30)
            raise ValueError("a failure in the loop")
    assert (tmp_path / "short_finished").exists()  # shutdown waited for it


def short_job(folder: str) -> None:
    Path(folder, "short_started").write_text("")
    time.sleep(1.0)
    Path(folder, "short_finished").write_text("")


def sigterm_myself() -> None:
    """A command that is sent SIGTERM while it works."""
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(30)
    raise AssertionError("SIGTERM did not stop the command")


def test_sigterm_stops_a_command_with_one_line_and_status_143(monkeypatch, capsys):
    monkeypatch.setitem(cli.COMMANDS, "sigterm-test", (f"{__name__}:sigterm_myself", "test"))
    before = signal.getsignal(signal.SIGTERM)
    assert cli.main(["sigterm-test"]) == 143
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["crowdfm sigterm-test: terminated (finished work is kept; run again to resume)"]
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is restored
