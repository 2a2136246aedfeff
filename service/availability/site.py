"""A site: the hosts of an APC installation, which controllers each prefers, and the routers that join them.

A site file (TOML) says which hosts exist and, per host, its Zenoh router's endpoint; which controllers
there are and which host each prefers. Every controller runs as a hot-standby pair
(service.availability.standby): its primary on its preferred host, its standby on another (`standby`,
default: the next host of the list). Each host runs one fleet (`apc serve --site FILE --host NAME`):
the controllers it prefers and those it stands by for, each with its own epoch, replica and takeover,
all on one Zenoh session to that host's router. The routers are meshed (each connects to every other
host's endpoint) and the plants connect to more than one router (docs/deploy.md "A site").

Placement is static with a preference, as APC servers are run: at a cold start of the whole site the
preferred host's instance waits `startup_wait_s` for another primary, the other host's that plus
`PREFERENCE_MARGIN_S` (`[redundancy] defer_start_s`), so the preferred one takes the role. After a
takeover nothing moves back by itself (a hand-over is an operator's decision): a host that comes back is
standby for all its controllers. Who commands is decided by the plant's epoch fence (apc_common.fence),
never by this file or an orchestrator: no consensus of our own.

    [site]
    name = "plant-1"          # the fleets are named <name>-<host>: keys apc-fleet/<name>-<host>/...
    state_dir = "state"       # each host's state root: <state_dir>/<host>/<plant id> (relative to this file)
    workers = 2
    [zenoh]                   # the fleets' session settings beyond the router (e.g. config_file: credentials)
    config_file = "zenoh-service.json5"
    [[hosts]]
    name = "apc-a"
    router = "tcp/10.0.0.1:7447"
    [[hosts]]
    name = "apc-b"
    router = "tcp/10.0.0.2:7447"
    [[controllers]]
    config = "csth-1.toml"    # relative to this file; without it the built-in CSTH
    plant_id = "csth-1"
    prefer = "apc-a"
    standby = "apc-b"         # default: the host after `prefer` in [[hosts]]
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from apc_common.errors import describe
from apc_common.wire import Name
from apc_common.zenoh_settings import ZenohSettings
from service.availability.fleet import FleetPlan, Member
from service.config import ConfigError, ServiceConfig, load_config
from service.config.sections import RedundancySettings

# How much longer the instance on the host a controller does not prefer listens for a primary at start: long
# enough for the preferred host's fleet to build its controllers and its router to join the mesh when the
# whole site starts at once (a cold start with the preferred host down costs this much more, once).
PREFERENCE_MARGIN_S = 20.0


class SiteSection(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: Name = "site"
    state_dir: Path = Path("state")
    workers: int = Field(2, ge=1, le=64)
    startup_wait_s: float = Field(2.0, gt=0, description="the preferred instance's [redundancy] startup_wait_s")


class SiteHost(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: Name
    router: str = Field(min_length=1, description="this host's router endpoint, e.g. tcp/10.0.0.1:7447")
    listen: str | None = Field(None, description="where its router listens (default: `router`)")
    local: str | None = Field(None, description="how this host's fleet reaches its own router (default: `router`)")


class SiteController(BaseModel):
    model_config = ConfigDict(extra="forbid")

    config: Path | None = None
    plant_id: Name
    prefer: Name
    standby: Name | None = None


class SiteFile(BaseModel):
    model_config = ConfigDict(extra="forbid")

    site: SiteSection = Field(default_factory=SiteSection)
    zenoh: ZenohSettings | None = None
    hosts: list[SiteHost] = Field(min_length=2)
    controllers: list[SiteController] = Field(min_length=1)

    @model_validator(mode="after")
    def _placement(self) -> SiteFile:
        names = [h.name for h in self.hosts]
        if len(set(names)) != len(names):
            raise ValueError(f"hosts: each needs its own name, got {names}")
        ids = [c.plant_id for c in self.controllers]
        if len(set(ids)) != len(ids):
            raise ValueError("controllers: each plant_id once")
        for c in self.controllers:
            for field in ("prefer", "standby"):
                host = getattr(c, field)
                if host is not None and host not in names:
                    raise ValueError(f"controllers.{c.plant_id}.{field}: {host!r} is not one of the hosts {names}")
            if self.standby_of(c) == c.prefer:
                raise ValueError(f"controllers.{c.plant_id}: its standby must be on another host than {c.prefer!r}")
        return self

    def host(self, name: str) -> SiteHost:
        for h in self.hosts:
            if h.name == name:
                return h
        raise ConfigError(f"--host: {name!r} is not one of the site's hosts {[h.name for h in self.hosts]}")

    def standby_of(self, c: SiteController) -> str:
        if c.standby is not None:
            return c.standby
        names = [h.name for h in self.hosts]
        return names[(names.index(c.prefer) + 1) % len(names)]

    def controllers_on(self, host: str) -> list[SiteController]:
        """What `host` runs: the controllers it prefers (primary at a cold start) and those it stands by for."""
        return [c for c in self.controllers if host in (c.prefer, self.standby_of(c))]

    def router_settings(self, host: str) -> ZenohSettings:
        """The router of `host`: listening on its endpoint, connected to every other host's (the mesh)."""
        me = self.host(host)
        return ZenohSettings(mode="router", listen=[me.listen or me.router], multicast_scouting=False,
                             connect=[h.router for h in self.hosts if h.name != host])


def load_site(path: Path) -> SiteFile:
    try:
        return SiteFile.model_validate(tomllib.loads(Path(path).read_text()))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:  # a binary file: not UTF-8
        raise ConfigError(f"{path}: cannot read site file: {err}") from None
    except ValidationError as err:
        raise ConfigError(f"{path}: invalid site file: {describe(err)}") from None


def _loader(path: Path | None, c: SiteController, state_dir: Path,
            redundancy: dict[str, Any]) -> Callable[[], ServiceConfig]:
    def load() -> ServiceConfig:
        cfg = load_config(path)
        return cfg.model_copy(update={"plant_id": c.plant_id, "state_dir": state_dir,
                                      "redundancy": RedundancySettings.model_validate(redundancy)})

    return load


def site_plan(path: Path, host: str) -> FleetPlan:
    """The fleet `host` runs (`apc serve --site FILE --host NAME`); raises ConfigError naming the field."""
    site = load_site(path)
    me = site.host(host)
    base = Path(path).resolve().parent
    root = base / site.site.state_dir / host
    members = []
    for i, c in enumerate(site.controllers_on(host)):
        redundancy = {"mode": "auto", "instance": host, "startup_wait_s": site.site.startup_wait_s,
                      "defer_start_s": 0.0 if c.prefer == host else PREFERENCE_MARGIN_S}
        config = None if c.config is None else base / c.config
        members.append(Member(c.plant_id, i, _loader(config, c, root / c.plant_id, redundancy)))
    given = site.zenoh.model_dump(exclude_unset=True) if site.zenoh is not None else {}
    # Its own router first; another host's while its own is down (a client has one router at a time).
    routers = [me.local or me.router, *(h.router for h in site.hosts if h.name != host)]
    zenoh = ZenohSettings(**(given | {"mode": "client", "connect": routers, "multicast_scouting": False}))
    return FleetPlan(f"{site.site.name}-{host}", site.site.workers, zenoh, members, root)


__all__ = ["PREFERENCE_MARGIN_S", "SiteFile", "load_site", "site_plan"]
