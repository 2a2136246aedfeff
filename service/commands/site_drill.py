"""The site drill's faults, in turn, and its figures as the plants count them (`apc bench site`:
service.commands.site_bench runs the processes)."""

from __future__ import annotations

import itertools
import json
import random
import sys
import time
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from service.commands.site_bench import Observer, Site
    from service.commands.site_topology import Topology

# Wall seconds a split lasts beyond Zenoh's lease (what tells a lost link; 10 s by default).
SPLIT_BEYOND_LEASE_S = 8.0
LEASE_S = 10.0


def _order(kills: int, splits: int) -> list[str]:
    """The faults in turn: a kill, a split, … then whatever is left of either."""
    order: list[str] = []
    while kills or splits:
        if kills:
            order.append("kill")
            kills -= 1
        if splits:
            order.append("split")
            splits -= 1
    return order


def steady(plants: list[str], hosts: int) -> Any:
    """Every controller with exactly one primary and both instances alive."""
    def done(primaries: dict[str, set[str]], instances: dict[str, set[str]]) -> bool:
        return all(len(primaries.get(p, ())) == 1 and len(instances.get(p, ())) == min(hosts, 2) for p in plants)
    return done


class Drill:
    """The faults, in turn, with what each showed at the observer (settle times, the rejoin's roles)."""

    def __init__(self, site: Site, obs: Observer, topo: Topology, rng: random.Random, lease_s: float) -> None:
        self.site, self.obs, self.topo, self.rng, self.lease_s = site, obs, topo, rng, lease_s
        self.plants = [f"csth-{k}" for k in range(site.controllers)]
        self.steady = steady(self.plants, topo.hosts)
        self.accepted: dict[str, float] = {}  # plant → the last accepted setpoint
        self.sent = self.refused = 0
        self.faults: list[dict[str, Any]] = []
        self.epochs: dict[str, set[int]] = {}  # per plant: the epochs seen applied so far
        self.startup: dict[str, Any] = {}
        self.silent: dict[str, int] = {}  # per plant: its longest run of steps without a command so far
        self.unsettled: str | None = None  # why the drill ended early, or None

    def run(self, kills: int, splits: int) -> None:
        """The faults in turn. A site that does not settle (every controller one primary and a standby
        following it, within the bench's settle timeout) ends the drill there, said in `unsettled`: the
        plants' counts so far are still the figures (a drill that raised printed none of them)."""
        if self.obs.wait_paired(self.plants, self.topo.hosts) is None:
            self.unsettled = "the site did not come up: every controller one primary and a standby following it"
            return
        self.startup = self._takeovers_since()  # the epochs of the start, not a fault's
        n_kill = n_split = 0
        for kind in _order(kills, splits):
            if self.obs.wait_paired(self.plants, self.topo.hosts) is None:
                self.unsettled = f"the site did not settle before fault {len(self.faults) + 1} ({kind})"
                return
            if kind == "kill":  # the host holding the most primaries (a kill that moves nothing proves nothing)
                primaries, _ = self.obs.roles()
                held = [sum(primaries.get(p) == {f"h{i}"} for p in self.plants) for i in range(self.topo.hosts)]
                self.faults.append(self.kill(max(range(self.topo.hosts), key=lambda i: (held[i], -((i - n_kill) % 2)))))
                n_kill += 1
            else:
                cut = list(range(self.topo.hosts)) if n_split % 2 == 0 else [n_split // 2 % self.topo.hosts]
                self.faults.append(self.split(cut))
                n_split += 1
            self.faults[-1] |= self._takeovers_since()
            print(f"apc bench site: {json.dumps(self.faults[-1])}", file=sys.stderr, flush=True)
        if self.obs.wait_paired(self.plants, self.topo.hosts) is None:
            self.unsettled = "the site did not settle after the last fault"

    def _takeovers_since(self) -> dict[str, Any]:
        """The epoch changes at the plants since the last fault (this fault's takeovers) and their gaps."""
        time.sleep(2.0)  # the new primaries' first commands applied
        gaps, silent = [], 0
        for plant, counters in self.obs.plants().items():
            seen = self.epochs.setdefault(plant, set())
            spans = _spans(counters)
            gaps += [first - last for (_, _, last), (e, first, _) in itertools.pairwise(spans) if e not in seen]
            seen.update(e for e, _, _ in spans)
            longest = counters.get("silent_steps_max", 0)  # grew during this fault: this fault's silence
            if longest > self.silent.get(plant, 0):
                silent = max(silent, longest)
            self.silent[plant] = longest
        return {"takeovers": len(gaps), "takeover_steps": sorted(gaps), "silent_steps": silent}

    def _requests(self, host: str, count: int = 5) -> None:
        """Setpoint requests to controllers whose primary is on `host` (the next kill's): accepted ones must
        survive it."""
        primaries, _ = self.obs.roles()
        mine = [p for p in self.plants if primaries.get(p) == {host}]
        for plant in self.rng.sample(mine, min(count, len(mine))):
            value = round(self.rng.uniform(10.6, 11.4), 3)
            reply = self.obs.request(plant, value)
            self.sent += 1
            if reply is not None and reply.get("accepted"):
                self.accepted[plant] = value
            else:
                self.refused += 1

    def kill(self, i: int) -> dict[str, Any]:
        host = f"h{i}"
        self._requests(host)
        self.site.kill_host(i)
        t_over = self.obs.wait(lambda p, _i: all(len(p.get(x, ())) == 1 and host not in p[x] for x in self.plants))
        time.sleep(2.0)  # a few plant steps on the new primaries before the host comes back
        self.site.start_host(i)
        t_back = self.obs.wait_paired(self.plants, self.topo.hosts)
        primaries, _ = self.obs.roles()
        standby = all(host not in primaries.get(p, ()) for p in self.plants)
        return {"fault": "kill", "host": host, "takeover_s": t_over, "rejoin_s": t_back, "rejoined_as_standby": standby}

    def split(self, cut: list[int]) -> dict[str, Any]:
        kind = "mesh" if len(cut) > 1 else "isolate"
        self.topo.split(cut)
        time.sleep(self.lease_s + SPLIT_BEYOND_LEASE_S)
        self.topo.heal()
        t_heal = self.obs.wait_paired(self.plants, self.topo.hosts)
        return {"fault": "split", "kind": kind, "cut": [f"h{i}" for i in cut],
                "split_s": self.lease_s + SPLIT_BEYOND_LEASE_S, "one_primary_after_heal_s": t_heal}


def _spans(counters: dict[str, Any]) -> list[tuple[int, int, int]]:
    """(epoch, first step, last step) of each pair epoch the plant applied, in epoch order."""
    return sorted((int(e), first, last) for e, (first, last) in counters["steps_by_epoch"].items() if int(e) > 0)


def plant_figures(plants: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The drill's figures as the plants' fences counted them (see the module docstring)."""
    takeovers, stale_applied, two, refused, handover = [], 0, 0, 0, 0
    for counters in plants.values():
        spans = _spans(counters)
        for (_, _, last), (_, first, _) in itertools.pairwise(spans):
            takeovers.append(first - last)
        for k, (_, _, last_old) in enumerate(spans):
            stale_applied += sum(max(0, last_old - first_new) for _, first_new, _ in spans[k + 1:])
        two += counters["steps_with_two_epochs"] + counters["steps_with_two_commanders"]
        refused += counters["stale_commands"]
        handover += counters["handover_steps"]
    silent = max((c.get("silent_steps_max", 0) for c in plants.values()), default=0)
    return {"takeovers": len(takeovers), "takeover_max_steps": max(takeovers, default=0),
            "silent_steps_max": silent,
            "takeover_p99_steps": float(np.percentile(takeovers, 99)) if takeovers else 0.0,
            "two_commander_steps": two, "stale_commands_applied": stale_applied,
            "stale_commands_refused": refused, "handover_steps": handover}


def by_fault(faults: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Takeovers per kind of fault (kill, split:mesh, split:isolate): count and the largest gap in plant steps."""
    out: dict[str, dict[str, Any]] = {}
    for f in faults:
        kind = f["fault"] if f["fault"] == "kill" else f"split:{f['kind']}"
        entry = out.setdefault(kind, {"faults": 0, "takeovers": 0, "takeover_max_steps": 0, "silent_steps_max": 0})
        entry["faults"] += 1
        entry["silent_steps_max"] = max(entry["silent_steps_max"], f["silent_steps"])
        entry["takeovers"] += f["takeovers"]
        entry["takeover_max_steps"] = max([entry["takeover_max_steps"], *f["takeover_steps"]])
    return out
