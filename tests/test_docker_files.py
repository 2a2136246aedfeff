"""Checks of the deployment files in docker/ that need no Docker engine: Zenoh configs load,
the compose file's structure and cross-references hold, every command it (and the systemd
unit) runs exists and accepts its arguments, the Dockerfile copies files that exist, and the
router stand-in (zenoh_router.py) serves the secured profile. Building the images and running
the stack is `make deploy-test` (docker/deploy_test.py), with podman.

compose.yaml is read by `_parse_yaml`, a parser of the small YAML subset the file uses (block
mappings, block lists of scalars, JSON-style flow lists and quoted strings); anything else in
the file is an error, not a silent mis-read. PyYAML is deliberately not a dependency.
"""

from __future__ import annotations

import argparse
import configparser
import json
import re
import shlex
import shutil
import signal
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path
from typing import Any

import pytest
import zenoh

from plant_emulator.scenario import load_scenario
from service.commands.serve import add_controller_arguments, config_from_args

REPO = Path(__file__).resolve().parents[1]
DOCKER = REPO / "docker"
ZENOH_DIR = DOCKER / "zenoh"
APC = Path(sys.executable).with_name("apc")
RERUN = Path(sys.executable).with_name("rerun")
CLIENTS = {"zenoh-service.json5": "apc-service", "zenoh-plant.json5": "plant-emulator",
           "zenoh-operator.json5": "operator", "zenoh-engineer.json5": "engineer", "zenoh-viewer.json5": "viewer"}


# ---- a parser for the YAML subset of compose.yaml ----

def _scalar(text: str) -> Any:
    if text.startswith(("[", '"')):
        return json.loads(text)
    if text[:1] in "{'&*!|>" or ": " in text:
        raise ValueError(f"unsupported YAML: {text!r}")
    return text


def _parse_yaml(source: str) -> dict[str, Any]:
    lines = []
    for n, raw in enumerate(source.splitlines(), 1):
        if "\t" in raw:
            raise ValueError(f"line {n}: tab")
        body = raw.split(" #", 1)[0].rstrip() if not raw.lstrip().startswith("#") else ""
        if body:
            lines.append((len(body) - len(body.lstrip(" ")), body.strip(), n))

    def block(i: int, indent: int) -> tuple[Any, int]:
        is_list = lines[i][1].startswith("- ")
        node: Any = [] if is_list else {}
        while i < len(lines) and lines[i][0] == indent:
            _, text, n = lines[i]
            if is_list != text.startswith("- "):
                raise ValueError(f"line {n}: list and mapping mixed")
            if is_list:
                node.append(_scalar(text[2:].strip()))
                i += 1
                continue
            key, sep, rest = text.partition(":")
            if not sep or key in node:
                raise ValueError(f"line {n}: expected a new 'key:'")
            rest = rest.strip()
            i += 1
            if rest:
                node[key] = _scalar(rest)
            elif i < len(lines) and lines[i][0] > indent:
                node[key], i = block(i, lines[i][0])
            else:
                node[key] = None
        if i < len(lines) and lines[i][0] > indent:
            raise ValueError(f"line {lines[i][2]}: unexpected indentation")
        return node, i

    node, end = block(0, 0)
    assert end == len(lines)
    return node


def test_yaml_subset_parser_reads_what_it_should_and_rejects_the_rest() -> None:
    text = 'a:\n  b: x  # note\n  c: ["p", "q"]\n  d:\n    - "1:2"\n    - y\ne:\n'
    assert _parse_yaml(text) == {"a": {"b": "x", "c": ["p", "q"], "d": ["1:2", "y"]}, "e": None}
    for bad in ("a:\n  - x\n  b: y\n", "a: {b: c}\n", "a:\n  - b: c\n", "a: x\n  b: y\n"):
        with pytest.raises(ValueError):
            _parse_yaml(bad)


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return _parse_yaml((DOCKER / "compose.yaml").read_text())


# ---- Zenoh configurations ----

@pytest.mark.parametrize("path", sorted(DOCKER.rglob("*.json5")), ids=lambda p: p.name)
def test_every_shipped_zenoh_config_loads(path: Path) -> None:
    zenoh.Config.from_file(str(path))


def test_the_secured_profile_is_complete() -> None:
    assert {p.name for p in ZENOH_DIR.glob("*.json5")} == {"zenoh-router.json5", *CLIENTS}


def _credentials() -> dict[str, str]:
    lines = (ZENOH_DIR / "credentials.txt").read_text().splitlines()
    return dict(line.split(":", 1) for line in lines if line.strip())


@pytest.mark.parametrize("name", sorted(CLIENTS))
def test_client_configs_are_clients_of_the_router_with_dictionary_credentials(name: str) -> None:
    conf = zenoh.Config.from_file(str(ZENOH_DIR / name))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/zenoh-router:7447"]
    user = json.loads(conf.get_json("transport/auth/usrpwd/user"))
    assert user == CLIENTS[name]
    assert _credentials()[user] == json.loads(conf.get_json("transport/auth/usrpwd/password"))


def test_router_subjects_name_the_dictionary_identities() -> None:
    conf = zenoh.Config.from_file(str(ZENOH_DIR / "zenoh-router.json5"))
    assert json.loads(conf.get_json("access_control/default_permission")) == "deny"
    subjects = json.loads(conf.get_json("access_control/subjects"))
    assert sorted(u for s in subjects for u in s["usernames"]) == sorted(_credentials())


def test_tls_snippets_of_the_security_doc_are_valid_zenoh_configs() -> None:
    snippets = re.findall(r"```json5\n(.*?)```", (REPO / "docs" / "security.md").read_text(), re.S)
    assert len(snippets) == 2
    for snippet in snippets:
        conf = zenoh.Config.from_json5(snippet)  # unknown tls keys are rejected here
        assert json.loads(conf.get_json("transport/link/tls/root_ca_certificate")).endswith("ca.pem")


# ---- Dockerfile ----

def _dockerfile() -> list[tuple[str, str]]:
    text = (DOCKER / "Dockerfile").read_text().replace("\\\n", " ")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    return [(ln.split(None, 1)[0].upper(), ln.split(None, 1)[1]) for ln in lines]


def _stages() -> dict[str, str]:
    """Stage name → what it is built FROM."""
    return {name: image for image, name in (arg.split(" AS ") for op, arg in _dockerfile() if op == "FROM")}


# Made on the host before a build (`pip wheel . -w wheels/`), not kept in the repository.
WHEELHOUSE = "wheels"


def test_dockerfile_copies_files_that_exist() -> None:
    copies = [shlex.split(arg) for op, arg in _dockerfile() if op == "COPY"]
    assert copies
    for *sources, _dest in copies:
        if sources[0].startswith("--from="):
            continue  # from an earlier stage, not the context
        for src in sources:
            if src == WHEELHOUSE:
                continue
            assert (REPO / src).exists(), f"COPY {src}: no such file in the build context"


def test_the_wheelhouse_is_the_only_install_source_and_is_not_committed() -> None:
    instructions = _dockerfile()
    assert ("COPY", f"{WHEELHOUSE} /tmp/wheels") in instructions
    pip_runs = [arg for op, arg in instructions if op == "RUN" and "pip install" in arg]
    assert len(pip_runs) == 1 and "--no-index --find-links /tmp/wheels" in pip_runs[0]
    # A wheel made there, or a base tarball, must not be committed: git says which it would ignore.
    if subprocess.run(["git", "rev-parse"], cwd=REPO, capture_output=True, timeout=30).returncode != 0:
        pytest.skip("not a git work tree (an export of the sources): nothing to ask git")
    paths = [f"{WHEELHOUSE}/x-1.0-py3-none-any.whl", "base.tar", "out/deploy-test/base.tar"]
    done = subprocess.run(["git", "check-ignore", *paths], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert done.stdout.split() == paths, "wheels/ and base tarballs must be git-ignored"


def test_dockerfile_base_user_and_entrypoint() -> None:
    instructions = _dockerfile()
    assert _stages() == {"install": "${BASE_IMAGE}", "base": "${BASE_IMAGE}", "emulator": "base",
                         "service": "base", "viewer": "base"}
    # The base image is a build argument, python:3.11-slim unless a site says otherwise.
    assert instructions[0] == ("ARG", "BASE_IMAGE=python:3.11-slim")
    users = [arg for op, arg in instructions if op == "USER"]
    assert users == ["apc"]
    entrypoints = [json.loads(arg) for op, arg in instructions if op == "ENTRYPOINT"]
    assert entrypoints == [["apc"], ["rerun"]]
    # The installed package finds its models through APC_MODELS_DIR, where models/ is copied.
    assert ("ENV", "APC_MODELS_DIR=/app/models") in instructions
    assert ("COPY", "models ./models") in instructions and ("WORKDIR", "/app") in instructions


# ---- compose ----

def _command(service: dict[str, Any]) -> list[str]:
    """A service's command as arguments: compose takes a list or a string split as a shell would."""
    command = service["command"]
    return shlex.split(command) if isinstance(command, str) else list(command)


def _volumes(service: dict[str, Any]) -> dict[str, str]:
    """Container path → host source of each mount (a path relative to docker/, or a volume name)."""
    mounts = {}
    for spec in service.get("volumes", []):
        src, dst, *_mode = spec.split(":")
        mounts[dst] = src
    return mounts


def _host_path(service: dict[str, Any], container_path: str) -> Path:
    """Where a path a command names comes from: a mounted file, or a file copied into the image."""
    mounted = _volumes(service).get(container_path)
    if mounted is not None:
        return (DOCKER / mounted).resolve()
    assert container_path.startswith("/app/"), f"{container_path}: neither mounted nor in the image"
    return REPO / container_path.removeprefix("/app/")


def test_compose_services_and_images(compose: dict[str, Any]) -> None:
    services = compose["services"]
    assert set(services) == {"zenoh-router", "emulator", "service", "viewer"}
    router_image, tag = services["zenoh-router"]["image"].split(":")
    assert router_image == "eclipse/zenoh"
    assert tag == version("eclipse-zenoh"), "router version must match the Python zenoh in the images"
    for name in ("emulator", "service", "viewer"):
        build = services[name]["build"]
        assert (DOCKER / build["context"] / build["dockerfile"]).resolve() == DOCKER / "Dockerfile"
        assert build["target"] in _stages()


def test_compose_mounts_exist_and_named_volumes_are_declared(compose: dict[str, Any]) -> None:
    for name, service in compose["services"].items():
        for src in _volumes(service).values():
            if src.startswith("."):
                assert (DOCKER / src).is_file(), f"{name}: mount source {src} missing"
            else:
                assert src in compose["volumes"], f"{name}: volume {src} not declared"


def test_router_reads_the_mounted_config_and_credentials(compose: dict[str, Any]) -> None:
    router = compose["services"]["zenoh-router"]
    flag, path = router["command"]
    assert flag == "--config"
    assert _host_path(router, path) == ZENOH_DIR / "zenoh-router.json5"
    conf = zenoh.Config.from_file(str(ZENOH_DIR / "zenoh-router.json5"))
    dictionary = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file"))
    assert _host_path(router, dictionary) == ZENOH_DIR / "credentials.txt"


# ---- the router stand-in (compose.python-router.yaml, zenoh_router.py) ----

@pytest.fixture(scope="module")
def python_router() -> dict[str, Any]:
    return _parse_yaml((DOCKER / "compose.python-router.yaml").read_text())


def test_the_python_router_override_runs_the_stand_in_with_the_router_s_command(
        compose: dict[str, Any], python_router: dict[str, Any]) -> None:
    assert set(python_router["services"]) == {"zenoh-router"}
    override = python_router["services"]["zenoh-router"]
    assert "command" not in override, "compose.yaml's command (zenohd's --config FILE) is the script's"
    # The service image holds the Zenoh Python library and is built by the stack itself.
    assert override["image"] == compose["services"]["service"]["image"]
    exe, script = override["entrypoint"]
    assert exe == "python"
    assert (DOCKER / _volumes(override)[script]).resolve() == DOCKER / "zenoh_router.py"
    assert script.rsplit("/", 1)[0] == "/etc/zenoh"  # beside the mounted config, not in the image's /app


def _router_config_on(tmp_path: Path, endpoint: str) -> Path:
    """The shipped router config with only its listen endpoint and dictionary path moved here."""
    text = (ZENOH_DIR / "zenoh-router.json5").read_text()
    assert text.count("tcp/[::]:7447") == 1 and text.count("/etc/zenoh/credentials.txt") == 1
    text = text.replace("tcp/[::]:7447", endpoint).replace("/etc/zenoh/credentials.txt",
                                                            str(ZENOH_DIR / "credentials.txt"))
    path = tmp_path / "zenoh-router.json5"
    path.write_text(text)
    return path


def _client(endpoint: str, password: str | None = None) -> zenoh.Session:
    conf = zenoh.Config.from_file(str(ZENOH_DIR / "zenoh-operator.json5"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if password is not None:
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return zenoh.open(conf)


def test_the_router_stand_in_serves_the_secured_profile_and_stops_on_sigterm(tmp_path: Path, free_port) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = _router_config_on(tmp_path, endpoint)
    router = subprocess.Popen([sys.executable, str(DOCKER / "zenoh_router.py"), "--config", str(config)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "up, config" in router.stdout.readline()
        session = _client(endpoint)  # the operator's shipped credentials: in the dictionary
        assert len(list(session.info.routers_zid())) == 1
        session.close()
        with pytest.raises(zenoh.ZError):  # authentication is on: a wrong password is refused
            _client(endpoint, password="wrong")
        router.send_signal(signal.SIGTERM)
        assert router.wait(timeout=10) == 0
    finally:
        if router.poll() is None:
            router.kill()
            router.wait()


def test_the_router_stand_in_exits_2_on_a_config_it_cannot_load(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    for path in (bad, tmp_path / "missing.json5"):
        done = subprocess.run([sys.executable, str(DOCKER / "zenoh_router.py"), "--config", str(path)],
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 2, done.stderr
        assert str(path) in done.stderr


@pytest.mark.parametrize("name", ["emulator", "service"])
def test_compose_commands_exist_and_answer_help(compose: dict[str, Any], name: str) -> None:
    subcommand = _command(compose["services"][name])[0]
    done = subprocess.run([str(APC), subcommand, "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert f"usage: apc {subcommand}" in done.stdout


def test_viewer_command_uses_options_rerun_has(compose: dict[str, Any]) -> None:
    instructions = _dockerfile()
    viewer_cmd = json.loads([arg for op, arg in instructions if op == "CMD"][-1])
    assert compose["services"]["viewer"]["build"]["target"] == "viewer"
    done = subprocess.run([str(RERUN), "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    for option in (a for a in viewer_cmd if a.startswith("--")):
        assert f"  {option}" in done.stdout, f"rerun has no {option}"
    published = [p.split("/")[0].split(":") for p in compose["services"]["viewer"]["ports"]]
    assert all(host_ip == "127.0.0.1" for host_ip, _, _ in published), "the viewer has no authentication"
    assert {container for *_, container in published} == {
        viewer_cmd[viewer_cmd.index(flag) + 1] for flag in ("--web-viewer-port", "--port")
    }


def test_emulator_command_scenario_and_zenoh_config_resolve(compose: dict[str, Any]) -> None:
    emulator = compose["services"]["emulator"]
    args = _command(emulator)
    assert args[0] == "emulate"
    scenario = _host_path(emulator, args[args.index("--scenario") + 1])
    assert scenario == REPO / "scenarios" / "csth-sequential.toml"
    load_scenario(scenario)
    assert _host_path(emulator, args[args.index("--zenoh-config") + 1]) == ZENOH_DIR / "zenoh-plant.json5"


def _serve_args(service: dict[str, Any], state_dir: Path) -> list[str]:
    """The compose service's `apc serve` arguments with container paths replaced by repo files."""
    args = _command(service)[1:]
    for flag in ("--config", "--zenoh-config"):
        i = args.index(flag) + 1
        args[i] = str(_host_path(service, args[i]))
    args[args.index("--state-dir") + 1] = str(state_dir)
    return args


def test_service_command_validates_and_is_a_router_client(compose: dict[str, Any], tmp_path: Path) -> None:
    service = compose["services"]["service"]
    command = _command(service)
    assert command[0] == "serve"
    state_dir = command[command.index("--state-dir") + 1]
    assert _volumes(service)[state_dir] in compose["volumes"], "state directory must be a named volume"
    args = _serve_args(service, tmp_path / "state")
    done = subprocess.run([str(APC), "serve", *args, "--check"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    parser = argparse.ArgumentParser()
    add_controller_arguments(parser)
    cfg = config_from_args(parser.parse_args(args))
    conf = cfg.zenoh.to_config()
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert cfg.rerun is not None and cfg.rerun.connect_grpc == "rerun+http://viewer:9876/proxy"


# ---- systemd unit ----

def _unit() -> configparser.ConfigParser:
    unit = configparser.ConfigParser(interpolation=None, strict=True)
    unit.optionxform = str  # systemd keys are case-sensitive
    unit.read_string((DOCKER / "apc-service.service").read_text())
    return unit


def test_systemd_unit_runs_apc_serve_with_its_state_directory() -> None:
    unit = _unit()
    svc = unit["Service"]
    assert svc["Restart"] == "always"
    assert svc["User"] not in ("root", "0")
    exe, subcommand, *args = shlex.split(svc["ExecStart"])
    assert Path(exe).name == "apc" and subcommand == "serve"
    parser = argparse.ArgumentParser()
    add_controller_arguments(parser)
    parsed = parser.parse_args(args)  # exits (fails the test) on an unknown or malformed option
    assert parsed.state_dir == Path("/var/lib") / svc["StateDirectory"]
    assert parsed.zenoh_config.name == "zenoh-service.json5" and parsed.config.name == "service.toml"
    assert unit["Install"]["WantedBy"] == "multi-user.target"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_finds_nothing_but_the_absent_install(tmp_path: Path) -> None:
    unit = tmp_path / "apc-service.service"
    unit.write_text((DOCKER / "apc-service.service").read_text())
    done = subprocess.run(["systemd-analyze", "verify", "--man=no", str(unit)],
                          capture_output=True, text=True, timeout=60)
    complaints = [ln for ln in (done.stdout + done.stderr).splitlines() if ln.strip()]
    assert all("/opt/apc/venv/bin/apc" in ln for ln in complaints), complaints


# ---- make deploy-test in CI ----

def test_ci_runs_the_deploy_test_after_the_test_suite() -> None:
    # .ci/run's first job stays `make test`; the deployment test follows it (docs/deploy.md).
    lines = [ln.strip() for ln in (REPO / ".ci" / "run").read_text().splitlines()]
    assert "make test" in lines and "make deploy-test" in lines
    assert lines.index("make test") < lines.index("make deploy-test")
    make = (REPO / "Makefile").read_text()
    assert "\ndeploy-test: $(STAMP)\n\t$(BIN)/python docker/deploy_test.py\n" in make
