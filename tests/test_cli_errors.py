"""Every bad command line gets exit status 2 and exactly one stderr line, `crowdfm CMD: error: ...`, that names the
file, element, field or value at fault (issue 12, the reliability probe's bad command lines and files).

Each case fails before an episode runs, or within the first planning cycles of a 1 s episode in a package world.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
from pathlib import Path

import pytest

from crowdfm.cli import main
from crowdfm.paths import WEIGHTS_DIR

RUN = ["run", "--scenario", "plaza", "--episodes", "1", "--time-limit", "1"]


def run_args(planner: str, *config: str) -> callable:
    def build(tmp: Path) -> list[str]:
        extra = ["--planner-config", *config] if config else []
        return [*RUN, "--planner", planner, "--out", str(tmp / "out"), *extra]

    return build


def write(tmp: Path, name: str, content: str | bytes) -> Path:
    path = tmp / name
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return path


def file_out(tmp: Path) -> list[str]:
    write(tmp, "results.txt", "not a folder")
    return [*RUN, "--planner", "goal", "--out", str(tmp / "results.txt")]


def out_under_file(tmp: Path) -> list[str]:
    write(tmp, "results.txt", "not a folder")
    return [*RUN, "--planner", "goal", "--out", str(tmp / "results.txt" / "run")]


def truncated_run_json(tmp: Path) -> list[str]:
    args = [*RUN, "--planner", "goal", "--out", str(tmp / "out")]
    (tmp / "out").mkdir()
    write(tmp / "out", "run.json", '{"planner": "goal", "scen')
    return args


def checkpoint(tmp: Path, edit) -> list[str]:
    """The shipped flow checkpoint copied to tmp/ckpt, its config.json edited by edit(dict) (or the weights'
    bytes by edit(bytearray) when edit takes `weights`), used by crowdfm."""
    folder = tmp / "ckpt"
    shutil.copytree(WEIGHTS_DIR / "flow", folder)
    saved = json.loads((folder / "config.json").read_text())
    if getattr(edit, "weights", False):
        data = bytearray((folder / "model.safetensors").read_bytes())
        edit(data)
        (folder / "model.safetensors").write_bytes(bytes(data))
    else:
        edit(saved)
        (folder / "config.json").write_text(json.dumps(saved))
    return run_args("crowdfm", f"checkpoint={folder}")(tmp)


def no_config_key(saved: dict) -> None:
    del saved["config"]


def null_encoder(saved: dict) -> None:
    saved["config"]["encoder"] = None


def flip_bytes(data: bytearray) -> None:
    for i in range(len(data) // 2, len(data) // 2 + 8):
        data[i] ^= 0xFF


flip_bytes.weights = True


def scenario(xml: str):
    def build(tmp: Path) -> list[str]:
        path = write(tmp, "bad.xml", f'<?xml version="1.0" encoding="UTF-8"?>\n<scenario>\n{xml}\n</scenario>\n')
        return ["run", "--planner", "goal", "--scenario", str(path), "--episodes", "1", "--time-limit", "1",
                "--out", str(tmp / "out")]

    return build


WALLS = '<obstacle x1="0" y1="0" x2="8" y2="0"/>\n<waypoint id="robot_start" x="1" y="1" r="0.5"/>\n' \
        '<waypoint id="robot_goal" x="6" y="1" r="0.5"/>'
ETH_ROW = "10\t1\t{x}\t2.0\n"


def human(command: str, content: str | bytes | None):
    """`command --human FILE` where FILE holds `content` (None: does not exist)."""

    def build(tmp: Path) -> list[str]:
        path = tmp / "people.txt" if content is None else write(tmp, "people.txt", content)
        return [command, "--human", str(path), "--out", str(tmp / "out"), "--no-progress"]

    return build


CASES = [
    # --planner-config values checked against the constructor's and the config dataclass's annotations
    pytest.param(run_args("dwa", "robot=5"), ["robot", "RobotSpec", "5"], id="dwa-robot-int"),
    pytest.param(run_args("dwa", "config=fast"), ["config", "'fast'"], id="dwa-config-preset-string"),
    pytest.param(run_args("dwa", "config=1"), ["config", "DWAConfig", "1"], id="dwa-config-int"),
    pytest.param(run_args("dwa", "basis=1"), ["basis", "BernsteinBasis"], id="dwa-basis-int"),
    pytest.param(run_args("dwa", "num_v=2.5"), ["num_v", "int", "2.5"], id="dwa-float-for-int"),
    pytest.param(run_args("goal", "steer.turn_time=fast"), ["steer.turn_time", "float", "'fast'"], id="goal-nested-str"),
    pytest.param(run_args("crowdfm", "seed=abc"), ["seed", "int", "'abc'"], id="crowdfm-seed-str"),
    pytest.param(run_args("crowdfm", "guidance=1"), ["guidance", "GuidanceConfig", "guidance.FIELD"],
                 id="crowdfm-guidance-int"),
    pytest.param(run_args("crowdfm", "num_samples=True"), ["num_samples", "int", "True"], id="crowdfm-bool-for-int"),
    pytest.param(run_args("crowdfm", "config=fast"), ["config", "CrowdFMConfig", "'fast'"], id="crowdfm-config-str"),
    pytest.param(run_args("crowdfm", "guidance.scale=high"), ["guidance.scale", "float", "'high'"],
                 id="crowdfm-nested-str"),
    pytest.param(run_args("crowdfm", "steps=100000"), ["steps", "100000"], id="crowdfm-steps-huge"),
    # run arguments and --out
    pytest.param(lambda tmp: [*RUN, "--planner", "goal", "--seed", "-1", "--out", str(tmp / "out")], ["seed", "-1"],
                 id="negative-seed"),
    pytest.param(lambda tmp: [*RUN, "--planner", "goal", "--torch-threads", "0", "--out", str(tmp / "out")],
                 ["torch_threads", "0"], id="zero-threads"),
    pytest.param(file_out, ["results.txt", "is a file"], id="out-is-a-file"),
    pytest.param(out_under_file, ["results.txt", "cannot create"], id="out-under-a-file"),
    pytest.param(truncated_run_json, ["run.json"], id="truncated-run-json"),
    # checkpoints
    pytest.param(lambda tmp: checkpoint(tmp, no_config_key), ["config.json", '"config"'], id="checkpoint-no-config"),
    pytest.param(lambda tmp: checkpoint(tmp, null_encoder), ["config.json", "encoder"], id="checkpoint-null-encoder"),
    pytest.param(lambda tmp: checkpoint(tmp, flip_bytes), ["model.safetensors", "sha256"], id="checkpoint-flipped-bytes"),
    # PEDSIM scenario files
    pytest.param(scenario(WALLS + "\n<obstacle x1='0' y1='0'"), ["bad.xml", "malformed XML"], id="xml-malformed"),
    # (an unknown element is a warning, as pedsim_ros ignores it; a known one in the wrong place is an error)
    pytest.param(scenario(WALLS + '\n<addwaypoint id="a"/>'), ["bad.xml", "addwaypoint", "not allowed"],
                 id="xml-misplaced-element"),
    pytest.param(scenario(WALLS + '\n<obstacle x1="0" y1="3" x2="8"/>'), ["bad.xml", "obstacle", "y2"],
                 id="xml-missing-attribute"),
    pytest.param(scenario(WALLS + '\n<obstacle x1="0" y1="3" x2="eight" y2="3"/>'), ["bad.xml", "x2", "eight"],
                 id="xml-non-numeric"),
    # ETH/UCY files
    pytest.param(human("hlp", b"\x89PNG\r\n\x1a\n\x00\xff\xfe binary"), ["people.txt", "not a text file"],
                 id="hlp-binary"),
    pytest.param(human("hlp", None), ["people.txt"], id="hlp-missing"),
    pytest.param(human("hlp", "10 1 2.0\n"), ["people.txt:1", "4 columns"], id="hlp-three-columns"),
    pytest.param(human("hlp", ETH_ROW.format(x=1.0) + ETH_ROW.replace("10", "20", 1).format(x="1e300")),
                 ["people.txt:2", "1e+300"], id="hlp-huge-values"),
    pytest.param(human("train-scorer", None), ["people.txt"], id="train-scorer-missing"),
    pytest.param(human("train-scorer", b"\x00\xff\xfe\xfd"), ["people.txt", "not a text file"],
                 id="train-scorer-binary"),
]


class _Hang(Exception):
    pass


def _alarm(signum, frame):
    raise _Hang("still running after the test's time limit")


@pytest.mark.parametrize("build, names", CASES)
def test_bad_command_line_gives_one_error_line(build, names, tmp_path, capsys):
    argv = build(tmp_path)
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(90)  # a hang fails the case instead of the suite (generous: a loaded machine imports slowly)
    try:
        code = main(argv)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    err = capsys.readouterr().err
    lines = err.strip("\n").splitlines()
    assert code == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith(f"crowdfm {argv[0]}: error: "), err
    for name in names:
        assert name in lines[0], f"{name!r} not in {lines[0]!r}"


def test_read_only_out_folder(tmp_path, capsys):
    folder = tmp_path / "locked"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        if os.access(folder, os.W_OK):
            pytest.skip("this user writes into read-only folders (root)")
        assert main([*RUN, "--planner", "goal", "--out", str(folder)]) == 2
    finally:
        folder.chmod(0o755)
    lines = capsys.readouterr().err.strip("\n").splitlines()
    assert len(lines) == 1 and "locked" in lines[0] and "not writable" in lines[0], lines
