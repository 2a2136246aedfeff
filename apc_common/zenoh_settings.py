"""The settings tables of the service configuration that describe an edge: [zenoh] and [rerun].

They live here, beside `service.config`, so that reading or validating a configuration loads
neither zenoh nor rerun: the numeric core and the supervisor import `service.config`, and
must stay free of the adapters. `ZenohSettings.to_config` builds the session configuration
for `apc_common.bus` and imports zenoh only when it is called (that is, when a session opens).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr

if TYPE_CHECKING:
    import zenoh

# What a session's links may hold in flight, unless its config file says otherwise: small, so that a
# flood's backlog waits in the sender's per-priority queues (a router's), where the plant's samples and the
# operators' queries overtake it, not in the kernel's socket buffers or a half-sent batch, which are first
# come first served. Linux grows the buffers to megabytes, Zenoh's batches are 64 KiB: seconds of junk at a
# Python subscriber's pace. A link's batch size is the smaller of its two ends', so the service's own
# setting bounds what a router sends it. Measured under a junk flood (docs/reliability.md): status p50
# 251–291 ms with the defaults, 37–51 ms with these; a status reply (≈ 5 kB) is sent in two fragments.
TCP_BUFFER_BYTES = 8192  # the kernel doubles it
BATCH_BYTES = 4096
_SMALL_LINKS = {"transport/link/tcp/so_rcvbuf": TCP_BUFFER_BYTES, "transport/link/tcp/so_sndbuf": TCP_BUFFER_BYTES,
                "transport/link/tx/batch_size": BATCH_BYTES}

# ZenohSettings field -> its path in a Zenoh configuration.
_ZENOH_CONFIG_PATHS = {
    "mode": "mode",
    "connect": "connect/endpoints",
    "listen": "listen/endpoints",
    "multicast_scouting": "scouting/multicast/enabled",
}


class ZenohSettings(BaseModel):
    """How to open a session. A `config_file` is loaded first; the fields set explicitly here
    then override it (unset fields leave the file's values alone)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    mode: Literal["peer", "client", "router"] = "peer"
    connect: list[str] = Field(default_factory=list)
    listen: list[str] = Field(default_factory=list)
    multicast_scouting: bool = True
    config_file: Path | None = None
    user: str | None = None
    password: SecretStr | None = None

    def effective(self) -> dict[str, Any]:
        """Mode, endpoints and scouting as the session will use them (file values, then fields)."""
        conf = self.to_config()
        return {name: json.loads(conf.get_json(path)) for name, path in _ZENOH_CONFIG_PATHS.items()}

    def to_config(self) -> zenoh.Config:
        import zenoh  # the adapter's library, loaded only when a session is configured

        conf = zenoh.Config.from_file(str(self.config_file)) if self.config_file else zenoh.Config()
        explicit = self.model_fields_set if self.config_file else set(type(self).model_fields)
        for field, path in _ZENOH_CONFIG_PATHS.items():
            value = getattr(self, field)
            # An empty endpoint list leaves zenoh's default (a peer listens on a random port).
            if field in explicit and value != []:
                conf.insert_json5(path, json.dumps(value))
        defaults = zenoh.Config()  # what a file that does not set a value leaves
        for path, value in _SMALL_LINKS.items():
            if conf.get_json(path) == defaults.get_json(path):
                conf.insert_json5(path, str(value))
        if self.user is not None and self.password is not None:
            conf.insert_json5(
                "transport/auth/usrpwd",
                json.dumps({"user": self.user, "password": self.password.get_secret_value()}),
            )
        return conf


def zenoh_from_environment(table: dict[str, Any], env: Mapping[str, str]) -> dict[str, Any]:
    """A [zenoh] table with the deployment's environment overrides: APC_ZENOH_CONNECT and APC_ZENOH_LISTEN
    (comma-separated endpoints), APC_ZENOH_MODE."""
    zenoh = dict(table)
    if "APC_ZENOH_CONNECT" in env:
        zenoh["connect"] = [e for e in env["APC_ZENOH_CONNECT"].split(",") if e]
    if "APC_ZENOH_LISTEN" in env:
        zenoh["listen"] = [e for e in env["APC_ZENOH_LISTEN"].split(",") if e]
    if "APC_ZENOH_MODE" in env:
        zenoh["mode"] = env["APC_ZENOH_MODE"]
    return zenoh
