"""crowdfm.provenance.machine: the keys, JSON, torch only when imported, and no git checkout."""

import json
import os
import subprocess
import sys

import numpy as np

from crowdfm import provenance

KEYS = {"platform", "processor", "python", "cpu_count", "cpu_affinity", "load_average", "numpy", "torch",
        "torch_threads", "omp_num_threads", "crowdfm_commit", "cpu_model", "time"}


def test_machine_keys_and_json():
    m = provenance.machine()
    assert set(m) == KEYS
    assert json.loads(json.dumps(m)) == m  # plain JSON values only (lists, not tuples)
    assert m["cpu_count"] == os.cpu_count() and m["numpy"] == np.__version__ and m["platform"]
    assert m["load_average"] is None or (len(m["load_average"]) == 3 and all(x >= 0 for x in m["load_average"]))
    assert m["omp_num_threads"] == os.environ.get("OMP_NUM_THREADS")
    assert m["time"].endswith("+00:00")
    assert m["cpu_model"] is None or (isinstance(m["cpu_model"], str) and m["cpu_model"])


def test_cpu_model_reads_the_first_model_name_line(tmp_path, monkeypatch):
    import builtins

    fake = tmp_path / "cpuinfo"
    fake.write_text("processor\t: 0\nmodel name\t: Some CPU 9000\nprocessor\t: 1\nmodel name\t: Other\n")
    real_open = builtins.open
    monkeypatch.setattr(builtins, "open", lambda path, *a, **k: real_open(fake if path == "/proc/cpuinfo" else path, *a, **k))
    assert provenance.cpu_model() == "Some CPU 9000"
    fake.write_text("processor\t: 0\n")
    assert provenance.cpu_model() is None
    fake.unlink()
    assert provenance.cpu_model() is None


def test_torch_only_when_imported(monkeypatch):
    monkeypatch.delitem(sys.modules, "torch", raising=False)
    m = provenance.machine()
    assert m["torch"] is None and m["torch_threads"] is None
    assert "torch" not in sys.modules  # machine() does not import it

    class FakeTorch:
        __version__ = "9.9"

        @staticmethod
        def get_num_threads():
            return 3

    monkeypatch.setitem(sys.modules, "torch", FakeTorch)
    m = provenance.machine()
    assert m["torch"] == "9.9" and m["torch_threads"] == 3


def test_outside_a_git_checkout(monkeypatch):
    def no_git(*args, **kwargs):
        raise FileNotFoundError("git")

    monkeypatch.setattr(subprocess, "run", no_git)
    m = provenance.machine()
    assert m["crowdfm_commit"] is None and set(m) == KEYS
    json.dumps(m)


def test_git_error_gives_no_commit(monkeypatch):
    def failing(*args, **kwargs):  # git present, not a repository: exit status 128, nothing on stdout
        return subprocess.CompletedProcess(args, 128, stdout="", stderr="fatal: not a git repository")

    monkeypatch.setattr(subprocess, "run", failing)
    assert provenance.machine()["crowdfm_commit"] is None


def test_no_load_average(monkeypatch):
    def unsupported():
        raise OSError("no load average")

    monkeypatch.setattr(os, "getloadavg", unsupported)
    assert provenance.load_average() is None and provenance.machine()["load_average"] is None


def test_bench_machine_is_the_helper():
    from crowdfm.eval import bench

    assert bench.machine is provenance.machine
