"""A fleet's identity (``clusterslam run --secure``): its roster, every member's certificate
files, and the zenoh access-control policy built from the roster.

A fleet directory (``clusterslam keys init``) holds ``fleet.toml`` (the roster: each member's
name and role), the fleet CA's certificate ``ca.pem`` (and its key ``ca.key``, which no
process reads), and per member ``NAME.pem`` / ``NAME.key``, the certificate's common name
being the member's name; per robot also ``NAME.ed25519``, the Ed25519 key that signs its
merges (``agent.core.meeting.signing``), whose public half the roster lists under
``[signing_keys]`` so that every robot verifies every other's. Every session opens mTLS
links only (``tls/`` endpoints, a fleet certificate both ways) and enforces
``access_policy(roster)`` on what it receives: default deny, subjects by certificate common
name. ``access_policy`` and ``tls_settings`` are pure; ``load_roster`` and
``check_member_files`` read files and raise FleetError, one line naming the file.
"""

from __future__ import annotations

import datetime
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

from protocol.keys import ROOT, RUN_RE
from protocol.run import RunParams
from protocol.schema import robot_id

if TYPE_CHECKING:
    from cryptography import x509

# cryptography is imported by the functions that read a fleet's files, not with this module:
# every process imports it, and the library costs some 8 MB per process a plain run never needs

ROSTER_FILE = "fleet.toml"
CA_CERT_FILE = "ca.pem"
CA_KEY_FILE = "ca.key"
POLICY_FILE = "access_control.json"  # the policy of the roster, for a zenohd router or a reader
ROLES = ("robot", "world", "orchestrator", "router")
WORLD, ORCHESTRATOR = "world", "orchestrator"  # the one member of each of these roles
ROUTER = "router"  # the router member a fleet is made with, and a router's name by default
OBSERVER_TOKEN = "observer"  # the orchestrator's liveliness token is alive/observer
RUNS = f"{ROOT}/*"  # every run's key prefix: the policy holds for any run id
SIGNING_KEY_RE = re.compile(r"^[0-9a-f]{64}$")  # a raw Ed25519 public key in the roster, hex


class FleetError(ValueError):
    """A fleet directory, roster, certificate or key is unusable (one line, naming the file)."""


@dataclass(frozen=True)
class Roster:
    """The fleet's members: name -> role (``ROLES``), and each robot's public signing key
    (raw Ed25519, 32 bytes), once made."""

    members: dict[str, str]
    signing_keys: dict[str, bytes] = field(default_factory=dict)

    def of_role(self, role: str) -> list[str]:
        return [name for name, r in self.members.items() if r == role]

    @property
    def robots(self) -> list[str]:
        return self.of_role("robot")


def roster_of(table: dict, where: str) -> Roster:
    """The roster in a parsed ``fleet.toml`` (``[members]``, name = role); FleetError naming
    ``where`` and the entry if it is malformed."""
    members = table.get("members")
    if not isinstance(members, dict) or not members:
        raise FleetError(f"{where}: expected a [members] table of name = role")
    for name, role in members.items():
        if role not in ROLES:
            raise FleetError(
                f"{where}: member {name!r} has role {role!r}, expected one of {', '.join(ROLES)}"
            )
        if not RUN_RE.match(name):
            raise FleetError(f"{where}: member name {name!r} must match {RUN_RE.pattern}")
        if role == "robot":
            try:
                robot_id(name, "fleet")
            except ValueError as e:
                raise FleetError(f"{where}: {e}") from None
    for role in (WORLD, ORCHESTRATOR):
        named = [n for n, r in members.items() if r == role]
        if named != [role]:
            raise FleetError(f"{where}: expected exactly one {role} member named {role!r}, got {named}")
    signing_keys = table.get("signing_keys", {})
    if not isinstance(signing_keys, dict):
        raise FleetError(f"{where}: expected a [signing_keys] table of robot = hex key")
    for name, key in signing_keys.items():
        if members.get(name) != "robot":
            raise FleetError(f"{where}: signing key of {name!r}, which is not a robot member")
        if not isinstance(key, str) or not SIGNING_KEY_RE.match(key):
            raise FleetError(f"{where}: signing key of {name!r} must be 64 lowercase hex digits")
    return Roster(dict(members), {name: bytes.fromhex(key) for name, key in signing_keys.items()})


def roster_table(roster: Roster) -> dict:
    table: dict = {"members": dict(roster.members)}
    if roster.signing_keys:
        table["signing_keys"] = {name: key.hex() for name, key in roster.signing_keys.items()}
    return table


def _rule(rule_id: str, messages, keys, flows=("ingress",)) -> dict:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": list(flows),
        "messages": list(messages),
        "key_exprs": [f"{RUNS}/{k}" for k in keys],
    }


SENSOR_LEAVES = ("scan", "odom", "peers", "links")  # the world -> one robot's agent
ROBOT_LEAVES = ("cmd", "status", "map", "merges")  # robot X -> the world and the observers
ROBOT_QUERYABLES = ("map", "trajectory")  # robot X answers these, to the orchestrator only
ORCHESTRATOR_PUTS = ("stop", "release", "link-fault", "spawn", "restart")  # all under control/


def access_policy(roster: Roster) -> dict:
    """The zenoh ``access_control`` section every fleet session enforces on what it receives
    (``ingress``) from each member, by its certificate's common name; anything else is denied.
    A session sends (``egress``) whatever it declares to every member: it is the receiver
    that decides. The world puts the robots' sensor keys, the truth and its holds; robot X
    puts only its own ``robot/X/{cmd,status,map,merges}`` and ``peer/X/**``, and answers the
    orchestrator's queries on its map and trajectory; the orchestrator puts ``control/*``
    and asks the queries (``clusterslam ctl`` holds its certificate too). Each member
    subscribes only to what it reads and declares only its own liveliness token. A router
    forwards what its members send, having judged it by this same policy."""
    rules, subjects, policies = [], [], []
    everything = (
        "put",
        "delete",
        "declare_subscriber",
        "declare_queryable",
        "query",
        "reply",
        "liveliness_token",
        "declare_liveliness_subscriber",
        "liveliness_query",
    )
    rules.append(_rule("send-all", everything, ["**"], flows=("egress",)))
    alive = ("declare_liveliness_subscriber", "liveliness_query")

    def member(name: str, own_rules: list[dict]) -> None:
        subjects.append({"id": name, "cert_common_names": [name]})
        rules.extend(own_rules)
        policies.append(
            {"id": name, "subjects": [name], "rules": ["send-all", *(r["id"] for r in own_rules)]}
        )

    for name, role in roster.members.items():
        if role == "world":
            member(
                name,
                [
                    _rule(
                        "world-puts",
                        ["put"],
                        [*(f"robot/*/{leaf}" for leaf in SENSOR_LEAVES), "truth", "control/hold"],
                    ),
                    _rule(
                        "world-subscribes",
                        ["declare_subscriber"],
                        ["robot/*/cmd", *(f"control/{k}" for k in ORCHESTRATOR_PUTS)],
                    ),
                    _rule("world-token", ["liveliness_token"], ["alive/world"]),
                    _rule("world-liveliness", alive, ["alive/*"]),
                ],
            )
        elif role == "orchestrator":
            member(
                name,
                [
                    _rule("orchestrator-puts", ["put"], [f"control/{k}" for k in ORCHESTRATOR_PUTS]),
                    _rule(
                        "orchestrator-subscribes",
                        ["declare_subscriber"],
                        [
                            "truth",
                            "control/hold",
                            *(f"robot/*/{leaf}" for leaf in ("status", "map", "merges", "links")),
                            *(f"robot/*/{leaf}" for leaf in ("scan", "odom")),  # read by --record
                        ],
                    ),
                    _rule(
                        "orchestrator-queries",
                        ["query"],
                        [*(f"robot/*/{leaf}" for leaf in ROBOT_QUERYABLES), "control/ctl"],
                    ),
                    _rule("orchestrator-control", ["declare_queryable", "reply"], ["control/ctl"]),
                    _rule("orchestrator-token", ["liveliness_token"], [f"alive/{OBSERVER_TOKEN}"]),
                    _rule("orchestrator-liveliness", alive, ["alive/*"]),
                ],
            )
        elif role == "robot":
            own = f"robot/{name}"
            member(
                name,
                [
                    _rule(
                        f"{name}-puts",
                        ["put"],
                        [*(f"{own}/{leaf}" for leaf in ROBOT_LEAVES), f"peer/{name}/**"],
                    ),
                    _rule(
                        f"{name}-subscribes",
                        ["declare_subscriber"],
                        [
                            *(f"{own}/{leaf}" for leaf in SENSOR_LEAVES),
                            "control/stop",
                            f"peer/*/to/{name}",
                            "peer/*/beacon",
                        ],
                    ),
                    _rule(
                        f"{name}-answers",
                        ["declare_queryable", "reply"],
                        [f"{own}/{leaf}" for leaf in ROBOT_QUERYABLES],
                    ),
                    _rule(f"{name}-token", ["liveliness_token"], [f"alive/{name}"]),
                    _rule(f"{name}-liveliness", alive, ["alive/*"]),
                ],
            )
        elif role == "router":
            # zenoh's ACL sees only the hop: what a router forwards comes under its name. The
            # router enforces this policy on what each member sends it (orchestrator.router),
            # so its members take what it forwards
            member(name, [_rule(f"{name}-forwards", everything, ["**"])])
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


@dataclass(frozen=True)
class Identity:
    """The files a session of fleet member ``name`` opens its links with."""

    name: str
    ca_cert: Path
    cert: Path
    key: Path
    policy: dict  # access_policy of the fleet's roster
    signing_keys: dict[str, bytes] = field(default_factory=dict)  # every robot's public key, raw
    signing_key: bytes = field(default=b"", repr=False)  # a robot's own Ed25519 private key, raw


def member_files(fleet_dir: Path, name: str) -> tuple[Path, Path]:
    """(certificate, private key) of member ``name``."""
    return fleet_dir / f"{name}.pem", fleet_dir / f"{name}.key"


def signing_key_file(fleet_dir: Path, name: str) -> Path:
    """Robot ``name``'s Ed25519 private key (PEM, PKCS8), that signs its merges."""
    return fleet_dir / f"{name}.ed25519"


def tls_settings(identity: Identity) -> dict[str, object]:
    """The zenoh config entries (path -> value) of mTLS links with ``identity``'s files: the
    same certificate when listening and connecting, the peer's checked against the fleet CA."""
    tls = "transport/link/tls"
    return {
        f"{tls}/root_ca_certificate": str(identity.ca_cert),
        f"{tls}/listen_certificate": str(identity.cert),
        f"{tls}/listen_private_key": str(identity.key),
        f"{tls}/connect_certificate": str(identity.cert),
        f"{tls}/connect_private_key": str(identity.key),
        f"{tls}/enable_mtls": True,
        "access_control": identity.policy,
    }


# ----------------------------------------------------------------------------- files


def load_roster(fleet_dir: Path) -> Roster:
    path = fleet_dir / ROSTER_FILE
    if not fleet_dir.is_dir():
        raise FleetError(f"{fleet_dir}: no such fleet directory (make one with `clusterslam keys init`)")
    try:
        table = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise FleetError(f"{path}: no roster (make the fleet with `clusterslam keys init`)") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise FleetError(f"{path}: not a TOML roster: {e}") from None
    return roster_of(table, str(path))


def _certificate(path: Path) -> x509.Certificate:
    from cryptography import x509

    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except FileNotFoundError:
        raise FleetError(f"{path}: no such certificate") from None
    except (OSError, ValueError) as e:
        raise FleetError(f"{path}: not a PEM certificate: {e}") from None


def check_member_files(fleet_dir: Path, name: str, now: datetime.datetime) -> Identity:
    """Member ``name``'s identity in ``fleet_dir``, its files checked: a roster naming it,
    the CA's certificate, its certificate (signed by that CA, named ``name``, valid at
    ``now``) and its private key (the certificate's). FleetError naming the file otherwise."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives.asymmetric import ec

    roster = load_roster(fleet_dir)
    if name not in roster.members:
        raise FleetError(f"{fleet_dir / ROSTER_FILE}: {name!r} is not a member of the fleet")
    ca_path = fleet_dir / CA_CERT_FILE
    cert_path, key_path = member_files(fleet_dir, name)
    ca, cert = _certificate(ca_path), _certificate(cert_path)
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise FleetError(f"{cert_path}: not issued by the fleet CA {ca_path}") from None
    names = [a.value for a in cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)]
    if names != [name]:
        raise FleetError(f"{cert_path}: its common name is {names}, expected [{name!r}]")
    if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
        start, end = cert.not_valid_before_utc, cert.not_valid_after_utc
        raise FleetError(f"{cert_path}: valid from {start:%Y-%m-%d %H:%M} to {end:%Y-%m-%d %H:%M} (UTC) only")
    key = _private_key(key_path, "private key")
    if not isinstance(key, ec.EllipticCurvePrivateKey) or key.public_key() != cert.public_key():
        raise FleetError(f"{key_path}: not the private key of {cert_path}")
    identity = Identity(name, ca_path, cert_path, key_path, access_policy(roster), roster.signing_keys)
    if roster.members[name] != "robot":
        return identity
    unsigned = [r for r in roster.robots if r not in roster.signing_keys]
    if unsigned:
        raise FleetError(
            f"{fleet_dir / ROSTER_FILE}: no signing key of {', '.join(unsigned)} (remake the fleet with "
            "`clusterslam keys init`)"
        )
    return replace(
        identity, signing_key=_signing_key(signing_key_file(fleet_dir, name), roster.signing_keys[name])
    )


def _private_key(path: Path, what: str):
    from cryptography.hazmat.primitives import serialization

    try:
        return serialization.load_pem_private_key(path.read_bytes(), password=None)
    except FileNotFoundError:
        raise FleetError(f"{path}: no such {what}") from None
    except (OSError, ValueError, TypeError) as e:
        raise FleetError(f"{path}: not an unencrypted PEM private key: {e}") from None


def _signing_key(path: Path, public_key: bytes) -> bytes:
    """The raw Ed25519 private key in ``path``, whose public half must be ``public_key``."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519

    key = _private_key(path, "signing key")
    raw = serialization.Encoding.Raw
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise FleetError(f"{path}: not an Ed25519 private key")
    if key.public_key().public_bytes(raw, serialization.PublicFormat.Raw) != public_key:
        raise FleetError(f"{path}: not the private key of the roster's signing key")
    return key.private_bytes(raw, serialization.PrivateFormat.Raw, serialization.NoEncryption())


def identity_of(run: RunParams, name: str) -> Identity | None:
    """Member ``name``'s checked identity in a secure run's fleet, None in a plain run."""
    if not run.secure:
        return None
    if not run.fleet:
        raise FleetError("run.secure needs the fleet directory (--fleet DIR)")
    return check_member_files(Path(run.fleet), name, datetime.datetime.now(datetime.timezone.utc))
