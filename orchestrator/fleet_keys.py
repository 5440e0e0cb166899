"""``clusterslam keys init --fleet DIR --robots r1 ... rN``: a fleet's CA, one certificate and
private key per member (the robots, the world, the orchestrator, a router), the roster and
its access-control policy (``protocol.fleet``), made with the ``cryptography`` package.

Keys are ECDSA P-256, certificates X.509 v3 signed with SHA-256, each member's common name
its name and its subject alternative names those of ``KeysParams.hosts``: a session connects
to a locator such as ``tls/127.0.0.1:PORT`` and checks the peer's certificate names that host.
Each robot also gets an Ed25519 key that signs its merges (``NAME.ed25519``), its public half
in the roster. The private keys are written unencrypted, readable by their owner only.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import tomli_w
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, ed25519
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from orchestrator.netns import ROUTER_ADDRESS
from protocol.fleet import (
    CA_CERT_FILE,
    CA_KEY_FILE,
    ORCHESTRATOR,
    POLICY_FILE,
    ROSTER_FILE,
    ROUTER,
    WORLD,
    FleetError,
    Roster,
    access_policy,
    member_files,
    roster_of,
    roster_table,
    signing_key_file,
)
from protocol.params import Params, positive

CA_NAME = "clusterslam fleet CA"


@dataclass(frozen=True)
class KeysParams(Params):
    """What ``keys init`` makes."""

    valid_days: int = positive(365)  # every certificate, the CA's too, from the moment it is made
    # the names every member's certificate answers to: zenoh checks the host of the locator it
    # connects to (a listener on 127.0.0.1 advertises tls/127.0.0.1:PORT)
    hosts: tuple[str, ...] = ("localhost", "127.0.0.1", "::1")
    router: str = ROUTER  # the name of the site router's member
    # the router's certificate also names these: its address in a --secure --netns run's plan,
    # and a site router's hosts (keys init --router-host)
    router_hosts: tuple[str, ...] = (ROUTER_ADDRESS,)


def fleet_roster(robots: list[str], params: KeysParams = KeysParams()) -> Roster:
    """The roster of a fleet of ``robots``, the world, the orchestrator and a router."""
    members = {r: "robot" for r in robots}
    clash = sorted(set(members) & {WORLD, ORCHESTRATOR, params.router})
    if clash or len(members) != len(robots):
        raise FleetError(
            f"--robots: robot names must be distinct and not {WORLD}, {ORCHESTRATOR} or {params.router}"
        )
    members |= {WORLD: "world", ORCHESTRATOR: "orchestrator", params.router: "router"}
    return roster_of(roster_table(Roster(members)), "--robots")


def _subject_names(hosts) -> list[x509.GeneralName]:
    names = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return names


def certificate_hosts(path: Path) -> list[str]:
    """The DNS names and IP addresses (as text) that the certificate in ``path`` names."""
    cert = x509.load_pem_x509_certificate(path.read_bytes())
    try:
        names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return []
    return [*names.get_values_for_type(x509.DNSName), *map(str, names.get_values_for_type(x509.IPAddress))]


def _certificate(subject: str, public_key, issuer: str, ca_key, start, days: int, hosts=None, ca=False):
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
        .issuer_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, issuer)]))
        .public_key(public_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(start - datetime.timedelta(minutes=5))  # a clock a little behind
        .not_valid_after(start + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
    )
    if ca:
        builder = builder.add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True
        )
    else:
        builder = builder.add_extension(x509.SubjectAlternativeName(_subject_names(hosts)), critical=False)
        builder = builder.add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
    return builder.sign(ca_key, hashes.SHA256())


def _pem_key(key) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _pem_cert(cert) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _write(path: Path, data: bytes, private: bool = False) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def init_fleet(fleet_dir: Path, robots: list[str], params: KeysParams = KeysParams()) -> Roster:
    """Make the fleet of ``robots`` in ``fleet_dir`` (a new or empty directory)."""
    roster = fleet_roster(robots, params)
    if fleet_dir.exists() and (not fleet_dir.is_dir() or any(fleet_dir.iterdir())):
        raise FleetError(f"{fleet_dir}: exists and is not an empty directory")
    fleet_dir.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = _certificate(CA_NAME, ca_key.public_key(), CA_NAME, ca_key, now, params.valid_days, ca=True)
    _write(fleet_dir / CA_KEY_FILE, _pem_key(ca_key), private=True)
    _write(fleet_dir / CA_CERT_FILE, _pem_cert(ca))
    for name in roster.members:
        key = ec.generate_private_key(ec.SECP256R1())
        hosts = (*params.hosts, *params.router_hosts) if name == params.router else params.hosts
        cert = _certificate(name, key.public_key(), CA_NAME, ca_key, now, params.valid_days, hosts)
        cert_path, key_path = member_files(fleet_dir, name)
        _write(key_path, _pem_key(key), private=True)
        _write(cert_path, _pem_cert(cert))
    signing_keys = {}
    for robot in roster.robots:
        key = ed25519.Ed25519PrivateKey.generate()
        _write(signing_key_file(fleet_dir, robot), _pem_key(key), private=True)
        raw = serialization.Encoding.Raw, serialization.PublicFormat.Raw
        signing_keys[robot] = key.public_key().public_bytes(*raw)
    roster = replace(roster, signing_keys=signing_keys)
    _write(fleet_dir / ROSTER_FILE, tomli_w.dumps(roster_table(roster)).encode())
    _write(fleet_dir / POLICY_FILE, json.dumps(access_policy(roster), indent=1).encode())
    return roster


def add_arguments(p) -> None:
    p.add_argument("action", choices=["init"], help="init: make a new fleet")
    p.add_argument("--fleet", required=True, type=Path, metavar="DIR", help="the fleet directory to make")
    p.add_argument("--robots", required=True, nargs="+", metavar="NAME", help="the robots' names, e.g. r1 r2")
    p.add_argument(
        "--router-host",
        action="append",
        default=[],
        metavar="HOST",
        help="a name or address the router's certificate also answers to, e.g. a site router's "
        f"(repeatable; it always names {', '.join(KeysParams.router_hosts)}, a --secure --netns run's)",
    )


def main(args) -> int:
    params = KeysParams()
    try:
        params = replace(params, router_hosts=(*params.router_hosts, *args.router_host))
        roster = init_fleet(args.fleet, args.robots, params)
    except (FleetError, OSError) as e:
        print(f"clusterslam keys: error: {e}", file=sys.stderr)
        return 2
    print(f"clusterslam keys: fleet of {', '.join(roster.members)} in {args.fleet}")
    return 0
