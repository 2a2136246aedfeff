"""`apc emulate --opcua ENDPOINT`: the scenario plant as an OPC UA server, as a DCS would expose it.

The plant is the emulator's own `ScenarioPlant` (built and stepped as over Zenoh); only the I/O
differs. Address space (namespace `urn:apc-ftcs:plant-emulator`, index 2), under
Objects/<id>, string node ids:

    <id>.meas.<name>      every measurement (outputs and extras), read only; a dropped-out
                          sensor is written with status BadSensorFailure
    <id>.in.<name>        every input, writable; the value held is applied at the next sample
                          (zero-order hold); a value outside the input's range or not finite is
                          refused with BadOutOfRange and changes nothing
    <id>.applied.<name>   every input's read-back: the value its output block applied over the
                          step that ended at the sample (after the range clip and the scenario's
                          rate limit), read only
    <id>.truth.<name>     noise- and fault-free measurements; <id>.truth_in.<name> the true
                          inputs, <id>.dist.<name> the disturbances (read only)
    <id>.seq, <id>.t_s    the sample's number and plant time

Every value of a sample carries the same SourceTimestamp: the plant clock, t_s seconds after
1970-01-01T00:00:00Z (so a bridge with time_origin_unix = 0 reads plant time). Security:
`--opcua-security` none | sign | sign_encrypt (Basic256Sha256; repeatable), `--opcua-cert`,
`--opcua-key`, `--opcua-trust DIR` (only client certificates found there are accepted) and
`--opcua-users FILE` (`user:password` lines; anonymous sessions are then refused).
asyncua is imported when the server runs, so the emulator without `--opcua` never needs it.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import signal
import sys
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from plant_emulator.scenario import Sample, ScenarioPlant

NAMESPACE_URI = "urn:apc-ftcs:plant-emulator"
PLANT_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)


def add_opcua_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--opcua", metavar="ENDPOINT", default=None,
                        help="serve the plant as an OPC UA server on ENDPOINT (opc.tcp://host:port/path) "
                             "instead of Zenoh")
    parser.add_argument("--opcua-security", action="append", choices=("none", "sign", "sign_encrypt"),
                        default=None, help="offered security: none, or Basic256Sha256 sign / sign_encrypt "
                                           "(repeatable; default none)")
    parser.add_argument("--opcua-cert", type=Path, help="server certificate (DER or PEM)")
    parser.add_argument("--opcua-key", type=Path, help="server private key (PEM)")
    parser.add_argument("--opcua-trust", type=Path, help="folder of trusted client certificates")
    parser.add_argument("--opcua-users", type=Path, help="file of user:password lines")


def read_users(path: Path) -> dict[str, str]:
    users = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip() and not line.lstrip().startswith("#"):
            user, sep, password = line.strip().partition(":")
            if not sep or not user:
                raise ValueError(f"{path}:{n}: expected user:password")
            users[user] = password
    return users


def plant_time(t_s: float) -> datetime:
    return PLANT_EPOCH + timedelta(seconds=t_s)


class OpcuaPlant:
    """The address space of one plant and the writes of one sample into it."""

    def __init__(self, server: Any, plant: ScenarioPlant, plant_id: str) -> None:
        self.server, self.plant, self.plant_id = server, plant, plant_id
        self.refused = 0
        self.applied_writes = 0

    async def build(self) -> None:
        from asyncua import ua

        self.ua = ua
        spec = self.plant.spec
        idx = await self.server.register_namespace(NAMESPACE_URI)
        root = await self.server.nodes.objects.add_object(ua.NodeId(self.plant_id, idx), self.plant_id)
        s = self.plant.sample()

        async def var(sid: str, name: str, value: float, kind: Any = ua.VariantType.Double) -> Any:
            return await root.add_variable(ua.NodeId(f"{self.plant_id}.{sid}", idx), name, ua.Variant(value, kind))

        self.meas = {n: await var(f"meas.{n}", n, s.measured.get(n, math.nan)) for n in spec.measurement_names}
        self.truth = {n: await var(f"truth.{n}", f"truth_{n}", s.true_outputs[n]) for n in spec.measurement_names}
        self.truth_in = {n: await var(f"truth_in.{n}", f"truth_in_{n}", s.inputs[n]) for n in spec.input_names}
        self.dist = {n: await var(f"dist.{n}", f"dist_{n}", v) for n, v in s.disturbances.items()}
        self.seq = await var("seq", "seq", s.seq, ua.VariantType.Int64)
        self.t_s = await var("t_s", "t_s", s.t_s)
        self.inputs = {n: await var(f"in.{n}", n, s.commands[n]) for n in spec.input_names}
        self.applied = {n: await var(f"applied.{n}", f"applied_{n}", s.commands[n]) for n in spec.input_names}
        for sig in spec.inputs:
            node = self.inputs[sig.name]
            await node.set_writable()
            self.server.set_attribute_value_setter(node.nodeid, self._range_check(sig.low, sig.high))

    def _range_check(self, low: float, high: float) -> Any:
        ua = self.ua

        def setter(node_data: Any, attr: Any, dv: Any) -> None:
            value = dv.Value.Value if dv.Value is not None else None
            if not isinstance(value, float) or not math.isfinite(value) or not low <= value <= high:
                self.refused += 1
                raise ua.UaStatusCodeError(ua.StatusCodes.BadOutOfRange)
            node_data.attributes[attr].value = dv
            self.applied_writes += 1

        return setter

    def commands(self) -> dict[str, float]:
        return {n: float(self.server.read_attribute_value(node.nodeid).Value.Value)
                for n, node in self.inputs.items()}

    async def publish(self, s: Sample) -> None:
        """Write one sample; all its values share the plant-clock source timestamp."""
        ua = self.ua
        stamp = plant_time(s.t_s)

        def dv(value: float | None, kind: Any = ua.VariantType.Double) -> Any:
            if value is None:
                return ua.DataValue(StatusCode=ua.StatusCode(ua.StatusCodes.BadSensorFailure), SourceTimestamp=stamp)
            return ua.DataValue(ua.Variant(value, kind), SourceTimestamp=stamp)

        writes = [(self.meas[n], dv(s.measured.get(n))) for n in self.meas]
        writes += [(self.truth[n], dv(s.true_outputs[n])) for n in self.truth]
        writes += [(self.truth_in[n], dv(s.inputs[n])) for n in self.truth_in]
        writes += [(self.applied[n], dv(s.commands[n])) for n in self.applied]
        writes += [(self.dist[n], dv(s.disturbances[n])) for n in self.dist]
        writes += [(self.seq, dv(s.seq, ua.VariantType.Int64)), (self.t_s, dv(s.t_s))]
        for node, value in writes:
            await self.server.write_attribute_value(node.nodeid, value)


async def _server(args: argparse.Namespace, plant_id: str) -> Any:
    """The OPC UA server the flags ask for: endpoint, security policies, users, certificate, trust list."""
    from asyncua import Server, ua
    from asyncua.crypto.permission_rules import User, UserRole
    from asyncua.crypto.truststore import TrustStore
    from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions

    users = read_users(args.opcua_users) if args.opcua_users else None

    class PasswordUsers:
        def get_user(self, iserver: Any, username: str | None = None, password: str | None = None,
                     certificate: Any = None) -> Any:
            if users is not None and username in users and users[username] == password:
                return User(role=UserRole.User, name=username)
            return None

    server = Server(user_manager=PasswordUsers() if users is not None else None)
    await server.init()
    server.set_endpoint(args.opcua)
    server.set_server_name(f"apc-ftcs plant emulator ({plant_id})")
    policies = {"none": ua.SecurityPolicyType.NoSecurity,
                "sign": ua.SecurityPolicyType.Basic256Sha256_Sign,
                "sign_encrypt": ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt}
    server.set_security_policy([policies[m] for m in (args.opcua_security or ["none"])])
    if users is not None:
        server.set_identity_tokens([ua.UserNameIdentityToken])
    if args.opcua_cert:
        await server.load_certificate(str(args.opcua_cert))
        await server.load_private_key(str(args.opcua_key))
    if args.opcua_trust:
        store = TrustStore([args.opcua_trust], [])
        await store.load()
        options = CertificateValidatorOptions.TRUSTED | CertificateValidatorOptions.TIME_RANGE
        server.set_certificate_validator(CertificateValidator(options, store))
    return server


async def serve(args: argparse.Namespace, plant: ScenarioPlant, plant_id: str) -> tuple[int, OpcuaPlant]:
    """Run the scenario on an OPC UA server until it ends or a signal arrives."""
    server = await _server(args, plant_id)
    space = OpcuaPlant(server, plant, plant_id)
    await space.build()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    published = 0
    async with server:
        if not args.quiet:
            print(f"emulating {plant.spec.kind} as {plant_id!r} on {args.opcua}: {plant.n_samples} samples, "
                  f"T = {plant.sample_time_s} s, time scale {args.time_scale}", flush=True)
        period = plant.sample_time_s / args.time_scale
        start = time.monotonic()
        sample = plant.sample()
        while True:
            await space.publish(sample)
            published += 1
            if sample.seq + 1 >= plant.n_samples:
                break
            # Absolute deadlines, as over Zenoh: a late sample does not shift the next ones.
            try:
                await asyncio.wait_for(stop.wait(), max(0.0, start + (sample.seq + 1) * period - time.monotonic()))
                break
            except TimeoutError:
                pass
            sample = plant.apply(space.commands())
    return published, space


def run_opcua(args: argparse.Namespace, plant: ScenarioPlant, plant_id: str) -> int:
    try:
        import asyncua  # noqa: F401  (the optional extra: say so rather than fail in the middle)
    except ImportError as err:
        print(f"error: --opcua needs asyncua ({err}); install it with: pip install '.[opcua]'", file=sys.stderr)
        return 2
    secured = set(args.opcua_security or ["none"]) - {"none"}
    if (secured or args.opcua_cert or args.opcua_key) and not (args.opcua_cert and args.opcua_key):
        print("error: --opcua-security sign/sign_encrypt needs both --opcua-cert and --opcua-key", file=sys.stderr)
        return 2
    # asyncua warns about every endpoint without security and every refused write; the refusals
    # are counted in the exit summary, the rest is noise for an emulator.
    logging.getLogger("asyncua").setLevel(logging.ERROR)
    published, space = asyncio.run(serve(args, plant, plant_id))
    print(f"samples={published} writes applied={space.applied_writes} refused={space.refused} "
          f"clipped={plant.clipped}", flush=True)
    return 0
