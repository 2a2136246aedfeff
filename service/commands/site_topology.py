"""Where `apc bench site` puts its hosts: network namespaces joined by veth links (`ip netns`, as root), or
loopback when the machine does not allow them.

Namespaces: one per host (`apc-site-<i>`). Each pair of hosts shares a link (the routers' mesh: a split
takes these down), and each host has a link to the plant network, the bench's own namespace, where the
emulator and the bench's observer run (a host cut from everything takes its plant link down too). The
addresses are 198.18.0.0/15 (RFC 2544's range for such tests), on these links only: no traffic leaves
the machine. Loopback: every router on 127.0.0.1 at its own port; a host can be killed, the network
cannot be split (`can_split` False)."""

from __future__ import annotations

import shutil
import socket
import subprocess
from dataclasses import dataclass, field

ROUTER_PORT = 7447


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@dataclass
class Endpoints:
    """A host's router as each party reaches it."""

    listen: str  # where it listens
    mesh: str  # how the other hosts' routers reach it
    local: str  # how its own fleet reaches it
    plant: str  # how the plants and the bench's observer reach it


@dataclass
class Topology:
    hosts: int
    kind: str = "loopback"
    endpoints: list[Endpoints] = field(default_factory=list)
    can_split: bool = False

    def command(self, host: int, argv: list[str]) -> list[str]:
        """`argv` run on host `host`."""
        return argv

    def split(self, cut: list[int]) -> None:
        raise RuntimeError("loopback: the network cannot be split (network namespaces need root and iproute2)")

    def heal(self) -> None:
        pass

    def close(self) -> None:
        pass


def loopback(hosts: int) -> Topology:
    ports = [_free_port() for _ in range(hosts)]
    eps = [Endpoints(f"tcp/127.0.0.1:{p}", f"tcp/127.0.0.1:{p}", f"tcp/127.0.0.1:{p}", f"tcp/127.0.0.1:{p}")
           for p in ports]
    return Topology(hosts, "loopback", eps, False)


class Namespaces(Topology):
    """Hosts in network namespaces (see the module docstring); `close` deletes them."""

    def __init__(self, hosts: int, tag: str) -> None:
        super().__init__(hosts, "netns", [], True)
        self.tag = tag
        self.names = [f"apc-{tag}-{i}" for i in range(hosts)]
        self.mesh_links: dict[tuple[int, int], tuple[str, str]] = {}  # (i, j) → the link's two interface names
        self.plant_links: list[str] = []  # the plant-side interface of each host's plant link
        self._made: list[str] = []
        try:
            self._build()
        except (subprocess.CalledProcessError, OSError):
            self.close()
            raise

    def _build(self) -> None:
        for ns in self.names:
            _ip("netns", "add", ns)
            self._made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        mesh: dict[int, str] = {}
        k = 0
        for i in range(self.hosts):
            for j in range(i + 1, self.hosts):
                a, b = f"{self.tag}m{i}{j}a", f"{self.tag}m{i}{j}b"
                self._veth(a, self.names[i], f"198.18.{k}.1", b, self.names[j], f"198.18.{k}.2")
                self.mesh_links[(i, j)] = (a, b)
                mesh.setdefault(i, f"198.18.{k}.1")
                mesh.setdefault(j, f"198.18.{k}.2")
                k += 1
        for i, ns in enumerate(self.names):
            host_if, plant_if = f"{self.tag}p{i}h", f"{self.tag}p{i}p"
            self._veth(host_if, ns, f"198.19.{i}.1", plant_if, None, f"198.19.{i}.2")
            self.plant_links.append(plant_if)
            self.endpoints.append(Endpoints(f"tcp/0.0.0.0:{ROUTER_PORT}", f"tcp/{mesh[i]}:{ROUTER_PORT}",
                                            f"tcp/127.0.0.1:{ROUTER_PORT}", f"tcp/198.19.{i}.1:{ROUTER_PORT}"))

    def _veth(self, a: str, ns_a: str, addr_a: str, b: str, ns_b: str | None, addr_b: str) -> None:
        _ip("link", "add", a, "type", "veth", "peer", "name", b)
        for name, ns, addr in ((a, ns_a, addr_a), (b, ns_b, addr_b)):
            if ns is not None:
                _ip("link", "set", name, "netns", ns)
            prefix = ["-n", ns] if ns is not None else []
            _ip(*prefix, "addr", "add", f"{addr}/30", "dev", name)
            _ip(*prefix, "link", "set", name, "up")

    def command(self, host: int, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.names[host], *argv]

    def _set(self, state: str, cut: list[int]) -> None:
        for (i, j), (a, _b) in self.mesh_links.items():
            if i in cut or j in cut:
                _ip("-n", self.names[i], "link", "set", a, state)
        for i in cut:
            if len(cut) == 1:  # one host cut from everything: its plant link too
                _ip("link", "set", self.plant_links[i], state)

    def split(self, cut: list[int]) -> None:
        """Links down: with one host, every link of it (it reaches neither the others nor the plants);
        with several, the mesh links among and out of them (each still reaches the plants)."""
        self._cut = cut
        self._set("down", cut)

    def heal(self) -> None:
        self._set("up", getattr(self, "_cut", []))
        self._cut = []

    def close(self) -> None:
        for ns in self._made:
            subprocess.run(["ip", "netns", "delete", ns], capture_output=True)
        for name in self.plant_links:  # the root namespace's ends (gone with their peers, normally)
            subprocess.run(["ip", "link", "delete", name], capture_output=True)
        self._made = []


def make_topology(hosts: int, loopback_only: bool, tag: str) -> tuple[Topology, str]:
    """Namespaces where this machine allows them, else loopback; and why, when it is loopback."""
    if loopback_only:
        return loopback(hosts), "asked for (--loopback)"
    if shutil.which("ip") is None:
        return loopback(hosts), "no `ip` (iproute2) on this machine"
    try:
        return Namespaces(hosts, tag), ""
    except (subprocess.CalledProcessError, OSError) as err:
        reason = err.stderr.strip() if isinstance(err, subprocess.CalledProcessError) and err.stderr else str(err)
        return loopback(hosts), f"network namespaces refused: {reason}"
