"""docs/your-plant.md runs as written: its ```sh blocks (experiment, identification, check,
simulation and fault drill) and its ```sh feedforward block (the feed meter as a measured disturbance)
here, its ```sh zenoh block (emulator and service over Zenoh) under `-m slow`, with a free loopback port
for 7447. The commands run from a scratch directory that sees the repository's examples/, so they write
nothing into the tree."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from service.cli import main

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "your-plant.md"


def blocks(tag: str) -> list[str]:
    """The command lines of the doc's fenced blocks whose info string is exactly `tag`."""
    found = re.findall(r"^```([^\n]*)\n(.*?)^```", DOC.read_text(), flags=re.S | re.M)
    return [line for info, body in found if info.strip() == tag for line in body.splitlines() if line.strip()]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("tutorial")
    (work / "examples").symlink_to(REPO / "examples")
    return work


def run_line(line: str, cwd: Path, monkeypatch: pytest.MonkeyPatch) -> int:
    argv = shlex.split(line)
    if argv[0] == "apc":
        monkeypatch.chdir(cwd)
        return main(argv[1:])
    return subprocess.run(argv, cwd=cwd, check=False).returncode


def test_the_tutorial_from_experiment_to_fault_drill(workdir, monkeypatch):
    lines = blocks("sh")
    assert [line.split()[:2] for line in lines if line.startswith("apc")] == [
        ["apc", "excite"], ["apc", "identify"], ["apc", "serve"], ["apc", "simulate"]]
    for line in lines:
        assert run_line(line, workdir, monkeypatch) == 0, line
    drill = json.loads((workdir / "wb" / "drill.json").read_text())
    assert drill["isolations"]["found"] == {"sensor:top_composition": True, "actuator:steam": True}
    assert drill["isolations"]["false_alarms"] == 0 and drill["isolations"]["unisolated"] == 0


def test_the_tutorial_feedforward_on_the_feed_meter(workdir, monkeypatch):
    """Section 7: the feed meter as a measured disturbance halves (at least) each composition's ISE of the
    same seed's run of the section-3 model (measured 0.44 × and 0.07 ×), no false isolation in either."""
    if not (workdir / "wb" / "wood-berry.json").exists():
        test_the_tutorial_from_experiment_to_fault_drill(workdir, monkeypatch)
    lines = blocks("sh feedforward")
    assert [line.split()[:2] for line in lines if line.startswith("apc")] == [
        ["apc", "excite"], ["apc", "identify"], ["apc", "simulate"], ["apc", "simulate"]]
    for line in lines:
        assert run_line(line, workdir, monkeypatch) == 0, line
    without, with_ff = (json.loads((workdir / "wb" / f).read_text()) for f in ("no-ff.json", "ff.json"))
    assert json.loads((workdir / "wb" / "wood-berry-ff.json").read_text())["disturbance_names"] == ["feed_flow"]
    for name, ise in with_ff["metrics"]["ise"].items():
        assert ise <= 0.5 * without["metrics"]["ise"][name], (name, ise, without["metrics"]["ise"][name])
    assert with_ff["isolations"]["false_alarms"] == without["isolations"]["false_alarms"] == 0


@pytest.mark.slow
def test_the_tutorial_over_zenoh(workdir, monkeypatch, free_port):
    if not (workdir / "wb" / "wood-berry.json").exists():
        test_the_tutorial_from_experiment_to_fault_drill(workdir, monkeypatch)
    port = str(free_port())
    background = []
    try:
        for line in blocks("sh zenoh"):
            line = line.replace("7447", port)
            argv = shlex.split(line.removesuffix("&"))
            assert argv[0] == "apc"
            command = [sys.executable, "-m", "service.cli", *argv[1:]]
            if line.endswith("&"):
                background.append(subprocess.Popen(command, cwd=workdir))
            else:
                assert subprocess.run(command, cwd=workdir, timeout=300).returncode == 0, line
    finally:
        for proc in background:
            proc.terminate()
            proc.wait(timeout=30)
    events = [json.loads(line) for line in (workdir / "wb" / "state" / "events.jsonl").read_text().splitlines()]
    isolated = [f"{e['location']['type']}:{e['location']['signal']}" for e in events if e["kind"] == "fault_isolated"]
    assert isolated == ["sensor:top_composition", "actuator:steam"]
