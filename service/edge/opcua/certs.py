"""Self-signed OPC UA application certificates (OPC 10000-6 §6.2.2): `apc bridge certs`.

An application instance certificate names the application URI in its subject alternative
names (servers check it against the client's application description). A site would rather
use certificates from its own CA; these are for tests, the emulator and a first install.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class CertPaths:
    certificate: Path  # DER
    private_key: Path  # PEM, unencrypted: keep it readable only by its process


def make_certificate(out_dir: Path, name: str, application_uri: str, *, server: bool,
                     hosts: tuple[str, ...] = ("localhost", "127.0.0.1"), days: int = 365) -> CertPaths:
    """Write `<name>-cert.der` and `<name>-key.pem` into `out_dir` (mode 0600 for the key)."""
    from asyncua.crypto.cert_gen import (
        dump_private_key_as_pem,
        generate_private_key,
        generate_self_signed_app_certificate,
    )
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding
    from cryptography.x509.oid import ExtendedKeyUsageOID

    out_dir.mkdir(parents=True, exist_ok=True)
    alt: list[x509.GeneralName] = [x509.UniformResourceIdentifier(application_uri)]
    for host in hosts:
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            alt.append(x509.DNSName(host))
    usage = [ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH]
    key = generate_private_key()
    cert = generate_self_signed_app_certificate(key, name, {"organizationName": "apc-ftcs"}, alt, usage, days)
    paths = CertPaths(out_dir / f"{name}-cert.der", out_dir / f"{name}-key.pem")
    paths.certificate.write_bytes(cert.public_bytes(Encoding.DER))
    paths.private_key.touch(mode=0o600)
    paths.private_key.write_bytes(dump_private_key_as_pem(key))
    return paths
