"""The site's deployment files (docs/deploy.md, "A site"), without Docker, systemd or Kubernetes: the site
file builds each host's fleet (`apc serve --site ... --host ... --check`), the per-host compose runs the
router meshed and the fleet of the host named by APC_HOST, the systemd drop-in is the unit with `--site`,
and the Kubernetes option keeps the two halves of a pair apart, whole CPUs with Guaranteed QoS and a local
volume per pod, its pods being the site file's hosts."""

from __future__ import annotations

import configparser
import re
import shlex

import pytest
from test_docker_files import DOCKER, _command, _parse_yaml, _volumes

from service.availability.site import load_site
from service.cli import main

SITE_DIR = DOCKER / "site"
K8S_DIR = DOCKER / "k8s"


def _runnable_copy(site_file, tmp_path):
    """The site file with the container paths it names replaced by this repository's files and a state root."""
    text = site_file.read_text().replace('"/etc/apc/zenoh-service.json5"', f'"{DOCKER / "zenoh/zenoh-service.json5"}"')
    text = text.replace('"/var/lib/apc"', f'"{tmp_path / "state"}"')
    copy = tmp_path / "site.toml"
    copy.write_text(text)
    return copy


@pytest.mark.parametrize("site_file", [SITE_DIR / "site.toml", K8S_DIR / "site-a.toml"])
def test_every_host_of_the_site_file_passes_the_check(site_file, tmp_path, capsys):
    site = load_site(site_file)
    copy = _runnable_copy(site_file, tmp_path)
    for host in site.hosts:
        assert main(["serve", "--site", str(copy), "--host", host.name, "--check"]) == 0, capsys.readouterr().err
        out = capsys.readouterr().out
        assert f'"name": "{site.site.name}-{host.name}"' in out
        # every controller on each host: its own and the other host's, as primary or standby
        assert all(f"== controller {c.plant_id}" in out for c in site.controllers)
    assert main(["serve", "--site", str(copy), "--host", "nobody", "--check"]) == 2
    assert "--host: 'nobody' is not one of the site's hosts" in capsys.readouterr().err


def test_the_per_host_compose_meshes_its_router_and_runs_the_hosts_fleet():
    compose = _parse_yaml((SITE_DIR / "compose.host.yaml").read_text())
    router, fleet = compose["services"]["zenoh-router"], compose["services"]["fleet"]
    assert router["command"][:2] == ["--config", "/etc/zenoh/zenoh-router.json5"]
    assert router["command"][2:] == ["--cfg", "connect/endpoints:${APC_MESH:?set APC_MESH}"]
    assert _command(fleet) == ["serve", "--site", "/etc/apc/site.toml", "--host", "${APC_HOST:?set", "APC_HOST}"]
    mounts = _volumes(fleet)
    assert (SITE_DIR / mounts["/etc/apc/site.toml"]).resolve() == (SITE_DIR / "site.toml").resolve()
    for service in (router, fleet):
        assert service["network_mode"] == "host"
        for dst, src in _volumes(service).items():
            assert src == "apc-site-state" or (SITE_DIR / src).exists(), (dst, src)
    assert mounts["/var/lib/apc"] == "apc-site-state" and "apc-site-state" in compose["volumes"]
    # the site's hosts reach their own router on 127.0.0.1 (host networking), the others by name
    assert {h.local for h in load_site(SITE_DIR / "site.toml").hosts} == {"tcp/127.0.0.1:7447"}


def test_the_systemd_drop_in_runs_the_unit_as_this_hosts_fleet():
    drop_in = configparser.ConfigParser(interpolation=None, strict=False)
    drop_in.optionxform = str
    text = (SITE_DIR / "apc-service.site.conf").read_text()
    drop_in.read_string(text)
    starts = [line.split("=", 1)[1] for line in text.splitlines() if line.startswith("ExecStart=")]
    assert starts[0] == ""  # clears the unit's command first
    exe, *args = shlex.split(starts[1])
    assert exe == "/opt/apc/venv/bin/apc" and args == ["serve", "--site", "/etc/apc/site.toml", "--host", "%H"]


def test_the_kubernetes_option_keeps_a_pairs_halves_apart_on_whole_cpus_and_local_volumes():
    text = (K8S_DIR / "apc-site.yaml").read_text()
    name = re.search(r"kind: StatefulSet\nmetadata:\n  name: (\S+)", text).group(1)
    replicas = int(re.search(r"replicas: (\d+)", text).group(1))
    pods = [f"{name}-{i}" for i in range(replicas)]
    assert [h.name for h in load_site(K8S_DIR / "site-a.toml").hosts] == pods
    assert "requiredDuringSchedulingIgnoredDuringExecution" in text and "topologyKey: kubernetes.io/hostname" in text
    for requests, limits in re.findall(r"requests: (\{cpu: [^}]*\})\n\s*limits: (\{cpu: [^}]*\})", text):
        assert requests == limits and re.search(r'cpu: "\d+"', requests)  # Guaranteed, whole CPUs
    assert 'args: ["serve", "--site", "/etc/apc/site.toml", "--host", "$(POD_NAME)"]' in text
    assert "volumeClaimTemplates" in text and "storageClassName: local-storage" in text
    assert "leader" not in re.sub(r"#.*", "", text).lower()  # the fence decides who commands, not an election
