"""crowdfm.io (atomic writes, stale temporaries, hashes, output folders), the thread policy, and the SHA-256 of
checkpoint weights that config.json keeps."""

import json
import os
import subprocess
import sys

import pytest
import torch

from crowdfm.errors import CheckpointError, ConfigError, DataError
from crowdfm.io import (
    atomic_write,
    ensure_output_dir,
    file_sha256,
    remove_stale_temporaries,
    temp_path,
    write_json_atomic,
)
from crowdfm.paths import WEIGHTS_DIR
from crowdfm.threads import set_torch_threads, torch_threads


def _dead_pid() -> int:
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    return int(done.stdout)


def test_atomic_write_replaces_whole_files_and_cleans_up_on_failure(tmp_path):
    path = tmp_path / "sub" / "a.json"
    write_json_atomic(path, {"x": 1})
    assert json.loads(path.read_text()) == {"x": 1}
    assert temp_path(path).name == f".a.json.{os.getpid()}.tmp"

    def half_then_fail(tmp):
        tmp.write_text('{"x": ')
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(path, half_then_fail)
    assert json.loads(path.read_text()) == {"x": 1}  # the previous version, whole
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.json"]  # no temporary left
    with pytest.raises(TypeError):
        write_json_atomic(path, {"x": object()})  # not JSON: fails before touching the file
    assert json.loads(path.read_text()) == {"x": 1}
    atomic_write(path, lambda tmp: tmp.write_text("[2]"), fsync=True)
    assert json.loads(path.read_text()) == [2]


def test_an_interrupt_that_the_writers_cleanup_turned_into_an_error_stays_an_interrupt(tmp_path):
    """torch.save interrupted by Ctrl-C mid-write: its zip writer's exit raises RuntimeError ("unexpected pos") over
    the KeyboardInterrupt, and the CLI then printed a traceback and exit status 1 instead of its one-line stop (130)."""
    from crowdfm.cli import Terminated

    class ZipWriter:  # like torch's: the exit finalises the archive, and fails when the write was cut short
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 2103232 vs 2103120")

    path = tmp_path / "checkpoint.zip"
    for interrupt in (KeyboardInterrupt, Terminated):
        def cut(tmp, interrupt=interrupt):
            with ZipWriter():
                tmp.write_bytes(b"PK half")
                raise interrupt

        with pytest.raises(interrupt):
            atomic_write(path, cut)
        assert list(tmp_path.iterdir()) == []  # nothing half-written left

    def plain_error(tmp):
        with ZipWriter():
            pass

    with pytest.raises(RuntimeError, match="unexpected pos"):  # no interrupt behind it: the error itself
        atomic_write(path, plain_error)


def test_remove_stale_temporaries_keeps_live_writers(tmp_path):
    dead = tmp_path / f".trace.npz.{_dead_pid()}.tmp"
    unnamed = tmp_path / "shard_00001.h5.tmp"
    mine = temp_path(tmp_path / "trace.npz")
    parent = tmp_path / f".other.npz.{os.getppid()}.tmp"
    keep = tmp_path / "trace.npz"
    for p in (dead, unnamed, mine, parent, keep):
        p.write_bytes(b"x")
    assert remove_stale_temporaries(tmp_path) == sorted([dead.name, unnamed.name])
    assert all(p.exists() for p in (mine, parent, keep))
    assert remove_stale_temporaries(tmp_path / "missing") == []


def test_file_sha256_and_output_folders(tmp_path):
    (tmp_path / "f").write_bytes(b"abc")
    assert file_sha256(tmp_path / "f") == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    with pytest.raises(DataError, match="nothing.txt"):
        file_sha256(tmp_path / "nothing.txt")
    assert ensure_output_dir(tmp_path / "a" / "b") == tmp_path / "a" / "b"  # missing parents are made
    assert (tmp_path / "a" / "b").is_dir() and not list((tmp_path / "a" / "b").iterdir())  # the probe is gone
    with pytest.raises(ConfigError, match="is a file"):
        ensure_output_dir(tmp_path / "f")
    with pytest.raises(ConfigError, match="cannot create"):
        ensure_output_dir(tmp_path / "f" / "x", "out")


def test_torch_threads_sets_and_restores():
    from threadpoolctl import threadpool_limits

    previous = torch.get_num_threads()
    # set_torch_threads pins the BLAS pools too: threadpool_limits puts them back on exit
    with threadpool_limits(limits=None, user_api="blas"):
        try:
            set_torch_threads(2)
            with torch_threads(1):
                assert torch.get_num_threads() == 1
            assert torch.get_num_threads() == 2
            for bad in (0, True, 1.5):
                with pytest.raises(ConfigError, match="torch_threads"):
                    set_torch_threads(bad)
        finally:
            torch.set_num_threads(previous)


@pytest.mark.parametrize("kind", ["flow", "scorer"])
def test_shipped_config_json_holds_the_weights_sha256(kind):
    saved = json.loads((WEIGHTS_DIR / kind / "config.json").read_text())
    assert saved["weights_sha256"] == file_sha256(WEIGHTS_DIR / kind / "model.safetensors")


def test_saved_checkpoints_hash_their_weights_and_refuse_changed_bytes(tmp_path):
    from crowdfm.models.checkpoint import load_model, save_model
    from crowdfm.models.encoders import EncoderConfig
    from crowdfm.models.flow import FlowModel, FlowModelConfig
    from crowdfm.models.unet import UNetConfig

    torch.manual_seed(0)
    config = FlowModelConfig(encoder=EncoderConfig(d_model=16, point_hidden=16, ped_heads=2, fusion_layers=1,
                                                   fusion_heads=2), unet=UNetConfig(channels=(16,), time_dim=8))
    folder = save_model(FlowModel(config), tmp_path / "flow")
    saved = json.loads((folder / "config.json").read_text())
    assert saved["weights_sha256"] == file_sha256(folder / "model.safetensors")
    assert not [p.name for p in folder.iterdir() if p.name.endswith(".tmp")]
    load_model(folder)
    data = bytearray((folder / "model.safetensors").read_bytes())
    data[-3] ^= 0x01  # one flipped bit in the last tensor's bytes: the layout still parses
    (folder / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"model\.safetensors is corrupted"):
        load_model(folder)
    del saved["weights_sha256"]  # a checkpoint from before the hash: loads unchecked
    (folder / "config.json").write_text(json.dumps(saved))
    load_model(folder)
