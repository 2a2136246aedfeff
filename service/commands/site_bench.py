"""`apc bench site --hosts H --controllers N`: the site drill. H hosts (network namespaces where the machine
allows, loopback otherwise: service.commands.site_topology), each with its own Zenoh router (meshed with the
others) and its own fleet (`apc serve --site FILE --host NAME`: primary for the controllers it prefers,
standby for the others'), N CSTH plants emulated by one process connected to every router. Then: kill -9 of
a host's fleet and router, let it rejoin; split the network and heal it; in turn. Accepted operator
requests are sent to the primaries just before each kill.

Counted at the plants (their epoch fences, plant/<id>/status), after the drill: `takeover_max_steps` /
`takeover_p99_steps` (plant steps from an epoch's last applied command to the next epoch's first),
`two_commander_steps` (steps run on inputs of two commanders, or with one epoch from two instances),
`stale_commands_applied` (commands of an older epoch applied after a newer one's first); at the
primaries: `requests_lost` (accepted requests whose setpoint is not in force at the end). Prints figures;
asserts nothing."""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from apc_common.bus import Bus
from apc_common.zenoh_settings import ZenohSettings
from service.availability.site import load_site
from service.commands.fleet_bench import ROOT, SCENARIO
from service.commands.site_drill import LEASE_S, Drill, by_fault, plant_figures, steady
from service.commands.site_topology import Topology, make_topology

ROUTER = """
import json, sys
from apc_common.bus import Bus
from apc_common.zenoh_settings import ZenohSettings
bus = Bus(ZenohSettings.model_validate_json(sys.argv[1]))
print("ready", flush=True)
sys.stdin.read()
"""
# Wall seconds the bench waits for the site to settle (before a fault, after one).
SETTLE_TIMEOUT_S = 180.0
# How long a router is given to join the mesh before its host's fleet starts.
ROUTER_MESH_S = 3.0


class Observer:
    """The bench's own session on the plant network: which instance holds each controller's primary token
    and which instances are alive (liveliness), the operator requests, the plants' counters."""

    def __init__(self, plant_endpoints: list[str], zenoh_file: Path | None) -> None:
        self.bus = Bus(ZenohSettings(mode="peer", connect=plant_endpoints, listen=[], multicast_scouting=False,
                                     config_file=zenoh_file))
        self.lock = threading.Lock()
        self.primaries: dict[str, set[str]] = {}
        self.instances: dict[str, set[str]] = {}
        self.bus.on_liveliness("apc/*/primary/*", lambda k, alive: self._token(self.primaries, k, alive))
        self.bus.on_liveliness("apc/*/instance/*", lambda k, alive: self._token(self.instances, k, alive))

    def _token(self, table: dict[str, set[str]], key: str, alive: bool) -> None:
        parts = key.split("/")
        plant, instance = parts[1], parts[-1]
        with self.lock:
            (table.setdefault(plant, set()).add if alive else table.setdefault(plant, set()).discard)(instance)

    def roles(self) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
        with self.lock:
            return ({k: set(v) for k, v in self.primaries.items()}, {k: set(v) for k, v in self.instances.items()})

    def wait(self, done: Any, timeout: float = SETTLE_TIMEOUT_S, poll_s: float = 0.1) -> float | None:
        """Seconds until `done(primaries, instances)` holds (polled), or None at the timeout."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if done(*self.roles()):
                return time.monotonic() - t0
            time.sleep(poll_s)
        return None

    def wait_paired(self, plants: list[str], hosts: int, timeout: float = SETTLE_TIMEOUT_S) -> float | None:
        """Seconds until every controller has one primary token, and one primary and a standby following it
        (its replica under 3 s old) among the fleets: the routers meshed again, the replicas flowing."""
        tokens = steady(plants, hosts)

        def done(primaries: dict[str, set[str]], instances: dict[str, set[str]]) -> bool:
            if not tokens(primaries, instances):
                return False
            roles: dict[str, list[tuple[str, Any]]] = {}
            for fleet in self.fleets().values():
                for plant, c in fleet["controllers"].items():
                    roles.setdefault(plant, []).append((c.get("role"), c.get("replica_age_s")))
            return all(sorted(r for r, _ in roles.get(p, [])) == ["primary", "standby"]
                       and all(age is not None and age < 3.0 for r, age in roles[p] if r == "standby") for p in plants)

        return self.wait(done, timeout, poll_s=0.5)

    def request(self, plant: str, value: float) -> dict[str, Any] | None:
        payload = json.dumps({"op": "set_setpoint", "signal": "temperature", "value": value}).encode()
        replies = self.bus.query(f"apc/{plant}/ops", payload, timeout=5.0)
        return json.loads(replies[0]) if replies else None

    def setpoint(self, plant: str) -> float | None:
        replies = self.bus.query(f"apc/{plant}/status", timeout=5.0)
        return json.loads(replies[0])["setpoints"]["temperature"] if replies else None

    def fleets(self) -> dict[str, dict[str, Any]]:
        """Each host's fleet status (`apc-fleet/<site>-<host>/status`), by fleet name."""
        replies = self.bus.query_keyed("apc-fleet/*/status", timeout=5)
        return {json.loads(p)["name"]: json.loads(p) for _key, p in replies}

    def plants(self) -> dict[str, dict[str, Any]]:
        replies = self.bus.query_keyed("plant/*/status", timeout=10)
        return {json.loads(p)["plant_id"]: json.loads(p) for _key, p in replies}

    def close(self) -> None:
        self.bus.close()


def write_site(tmp: Path, topo: Topology, controllers: int, zenoh_file: Path | None) -> Path:
    """The site file: host i's router, controller k preferring host k mod H (its standby the next host)."""
    lines = ['[site]', 'name = "bench"', 'state_dir = "state"', '']
    if zenoh_file is not None:
        lines += ['[zenoh]', f'config_file = "{zenoh_file}"', '']
    for i, ep in enumerate(topo.endpoints):
        lines += ['[[hosts]]', f'name = "h{i}"', f'router = "{ep.mesh}"', f'listen = "{ep.listen}"',
                  f'local = "{ep.local}"', '']
    for k in range(controllers):
        lines += ['[[controllers]]', f'plant_id = "csth-{k}"', f'prefer = "h{k % topo.hosts}"', '']
    path = tmp / "site.toml"
    path.write_text("\n".join(lines))
    return path


def _stamp(proc: subprocess.Popen, path: Path, t0: float) -> None:
    with open(path, "ab") as log:
        assert proc.stdout is not None
        for line in proc.stdout:
            log.write(b"%9.3f " % (time.monotonic() - t0) + line)
            log.flush()


class Site:
    """The processes of the site: per host a router and a fleet; the plants."""

    def __init__(self, topo: Topology, site_file: Path, controllers: int, duration_s: float, tmp: Path,
                 zenoh_file: Path | None) -> None:
        self.topo, self.site_file, self.controllers, self.tmp = topo, site_file, controllers, tmp
        self.zenoh_file = zenoh_file
        self.t0 = time.monotonic()
        self.env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
        self.routers: dict[int, subprocess.Popen] = {}
        self.fleets: dict[int, subprocess.Popen] = {}
        plants = ["--connect=" + ep.plant for ep in topo.endpoints]
        self.emulator = self._spawn(None, [
            sys.executable, "-m", "plant_emulator.process", "--scenario", str(SCENARIO), "--count", str(controllers),
            "--id", "csth", "--duration-s", str(duration_s), "--mode", "peer", *plants, "--no-multicast", "--quiet",
            *(["--zenoh-config", str(zenoh_file)] if zenoh_file is not None else [])], "emulator")

    def _spawn(self, host: int | None, argv: list[str], name: str) -> subprocess.Popen:
        """`argv` on `host`, its output to `<name>.log` with the bench's clock in front of each line."""
        argv = argv if host is None else self.topo.command(host, argv)
        proc = subprocess.Popen(argv, cwd=ROOT, env={**self.env, "PYTHONUNBUFFERED": "1"}, stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        threading.Thread(target=_stamp, args=(proc, self.tmp / f"{name}.log", self.t0), daemon=True).start()
        return proc

    def start_router(self, i: int) -> None:
        settings = load_site(self.site_file).router_settings(f"h{i}")
        if self.zenoh_file is not None:
            settings = ZenohSettings(**settings.model_dump(exclude_unset=True), config_file=self.zenoh_file)
        self.routers[i] = self._spawn(i, [sys.executable, "-c", ROUTER, settings.model_dump_json()], f"router-h{i}")

    def start_fleet(self, i: int) -> None:
        self.fleets[i] = self._spawn(i, [sys.executable, "-m", "service.cli", "serve", "--site", str(self.site_file),
                                         "--host", f"h{i}"], f"fleet-h{i}")

    def start_host(self, i: int) -> None:
        """A host coming back: its router, then (meshed meanwhile) its fleet."""
        self.start_router(i)
        time.sleep(ROUTER_MESH_S)
        self.start_fleet(i)

    def kill_host(self, i: int) -> None:
        for proc in (self.fleets.pop(i), self.routers.pop(i)):
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)

    def close(self) -> None:
        for proc in [*self.fleets.values(), self.emulator]:
            proc.send_signal(signal.SIGTERM)
        for proc in [*self.fleets.values(), self.emulator]:
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
        for proc in self.routers.values():
            proc.kill()
            proc.wait(timeout=30)


def _zenoh_file(tmp: Path, lease_s: float | None) -> Path | None:
    """Every session's Zenoh settings beyond the bench's flags: the link lease (what tells a lost link), if set."""
    if lease_s is None:
        return None
    path = tmp / "zenoh-lease.json5"
    path.write_text(json.dumps({"transport": {"link": {"tx": {"lease": int(lease_s * 1000), "keep_alive": 4}}}}))
    return path


def bench_site(hosts: int, controllers: int, kills: int, splits: int, loopback_only: bool = False,
               lease_s: float | None = None, seed: int = 0) -> dict[str, Any]:
    topo, why = make_topology(hosts, loopback_only, f"s{os.getpid() % 10000}")
    if not topo.can_split:
        splits = 0
    tmp = Path(tempfile.mkdtemp(prefix="apc-bench-site-"))
    zenoh_file = _zenoh_file(tmp, lease_s)
    site = obs = None
    t0 = time.monotonic()
    try:
        site = Site(topo, write_site(tmp, topo, controllers, zenoh_file), controllers, 7200.0, tmp, zenoh_file)
        obs = Observer([ep.plant for ep in topo.endpoints], zenoh_file)
        for i in range(hosts):  # the whole site at once: routers, then every fleet together
            site.start_router(i)
        time.sleep(ROUTER_MESH_S)
        for i in range(hosts):
            site.start_fleet(i)
        drill = Drill(site, obs, topo, random.Random(seed), lease_s or LEASE_S)
        drill.run(kills, splits)
        time.sleep(3.0)  # the last commands applied and counted
        lost = sum(obs.setpoint(p) != v for p, v in drill.accepted.items())
        figures = plant_figures(obs.plants())
    finally:
        if obs is not None:
            obs.close()
        if site is not None:
            site.close()
        topo.close()
    return {"controllers": controllers, "hosts": hosts, "kills": sum(f["fault"] == "kill" for f in drill.faults),
            "splits": sum(f["fault"] == "split" for f in drill.faults), **figures,
            "requests_sent": drill.sent, "requests_accepted": len(drill.accepted), "requests_lost": lost,
            "rejoined_as_standby": sum(f["fault"] == "kill" and bool(f["rejoined_as_standby"]) for f in drill.faults),
            "network": topo.kind, "network_why": why or None, "lease_s": lease_s or LEASE_S,
            "unsettled": drill.unsettled,
            "by_fault": by_fault(drill.faults), "startup": drill.startup, "faults": drill.faults,
            "wall_s": round(time.monotonic() - t0, 1), "logs": str(tmp)}


def run_site_bench(args: argparse.Namespace) -> int:
    figures = bench_site(args.hosts, args.controllers, args.kills, args.splits, args.loopback, args.lease_s)
    if args.json:
        print(json.dumps(figures))
        return 0
    for key in ("controllers", "hosts", "network", "network_why", "lease_s", "kills", "splits", "unsettled",
                "takeovers", "takeover_max_steps", "silent_steps_max", "by_fault",
                "takeover_p99_steps", "two_commander_steps", "stale_commands_applied", "stale_commands_refused",
                "requests_accepted", "requests_lost", "rejoined_as_standby", "wall_s"):
        print(f"{key}: {figures[key]}")
    return 0
