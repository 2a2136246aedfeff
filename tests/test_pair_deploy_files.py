"""The hot-standby pair's deployment files (docs/availability.md), checked without Docker or systemd:
the compose override's two instances run the service image with `--redundancy auto`, distinct
instance names and state volumes, and commands `apc serve --check` accepts; the systemd drop-in
replaces the unit's command by the same one with `--redundancy auto`."""

from __future__ import annotations

import argparse
import shlex
import subprocess
from pathlib import Path
from typing import Any

import pytest
from test_docker_files import APC, DOCKER, _command, _parse_yaml, _serve_args, _unit, _volumes

from service.commands.serve import add_controller_arguments, config_from_args


@pytest.fixture(scope="module")
def pair() -> dict[str, Any]:
    return _parse_yaml((DOCKER / "compose.pair.yaml").read_text())


@pytest.fixture(scope="module")
def base() -> dict[str, Any]:
    return _parse_yaml((DOCKER / "compose.yaml").read_text())


def _merged(base: dict[str, Any], pair: dict[str, Any], name: str) -> dict[str, Any]:
    """A service as `docker compose -f compose.yaml -f compose.pair.yaml` sees it (keys override)."""
    return base["services"].get(name, {}) | pair["services"][name]


def test_the_override_makes_two_instances_of_the_service_image(base: dict[str, Any], pair: dict[str, Any],
                                                                 tmp_path: Path) -> None:
    assert set(pair["services"]) == {"service", "service-b"}
    volumes = set(base["volumes"]) | set(pair["volumes"])
    instances, states = [], []
    for name in pair["services"]:
        service = _merged(base, pair, name)
        assert service["image"] == base["services"]["service"]["image"]
        command = _command(service)
        assert command[0] == "serve"
        args = _serve_args(service, tmp_path / name)
        done = subprocess.run([str(APC), "serve", *args, "--check"], capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        parser = argparse.ArgumentParser()
        add_controller_arguments(parser)
        cfg = config_from_args(parser.parse_args(args))
        assert cfg.redundancy.mode == "auto"
        instances.append(cfg.redundancy.instance)
        state = _volumes(service)[command[command.index("--state-dir") + 1]]
        assert state in volumes
        states.append(state)
        for src in _volumes(service).values():
            assert src in volumes or (DOCKER / src).is_file(), f"{name}: {src}"
    assert len(set(instances)) == 2 and len(set(states)) == 2, "each instance its own name and state"
    assert "zenoh-router" in pair["services"]["service-b"]["depends_on"]


def test_the_override_s_commands_are_strings_as_the_base_s(base: dict[str, Any], pair: dict[str, Any]) -> None:
    # podman-compose 1.0.3 (Debian 12's) appends an override's list to the base's list instead of
    # replacing it, which made instance a run `serve ... serve ... --redundancy auto`; a string
    # replaces a string there as in docker compose. make deploy-test runs the pair with it.
    assert isinstance(base["services"]["service"]["command"], str)
    for name in pair["services"]:
        assert isinstance(pair["services"][name]["command"], str), name


def test_the_systemd_drop_in_runs_the_unit_s_command_as_one_of_a_pair() -> None:
    lines = [ln.strip() for ln in (DOCKER / "apc-service.pair.conf").read_text().splitlines()
             if ln.strip() and not ln.lstrip().startswith("#")]
    assert lines[0] == "[Service]"
    assert lines[1] == "ExecStart=" and len(lines) == 3  # the unit's command reset, then replaced
    pair_cmd = shlex.split(lines[2].removeprefix("ExecStart="))
    unit_cmd = shlex.split(_unit()["Service"]["ExecStart"])
    assert pair_cmd[: len(unit_cmd)] == unit_cmd
    parser = argparse.ArgumentParser()
    add_controller_arguments(parser)
    parsed = parser.parse_args([a.replace("%H", "host-1") for a in pair_cmd[2:]])
    assert parsed.redundancy == "auto" and parsed.instance == "host-1"
