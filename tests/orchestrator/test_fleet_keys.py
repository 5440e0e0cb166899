"""``clusterslam keys init``: the fleet CA, each member's certificate and key, the roster and
the policy; and the checks a process makes of its files before it opens a session."""

import datetime
import ipaddress
import json
import shutil
import stat
from dataclasses import replace

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization

from agent.core.meeting.signing import FleetKeys
from orchestrator.fleet_keys import KeysParams, certificate_hosts, init_fleet
from protocol.fleet import FleetError, access_policy, check_member_files, load_roster


def _now():
    """The time of the check (not of the module's import: a suite runs for minutes, and a
    certificate made after the import is not valid before it is made)."""
    return datetime.datetime.now(datetime.timezone.utc)


MEMBERS = ["r1", "r2", "r3", "world", "orchestrator", "router"]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet") / "f"
    init_fleet(d, ["r1", "r2", "r3"])
    return d


def test_each_certificate_is_issued_by_the_fleet_ca_and_named_after_its_member(fleet):
    ca = x509.load_pem_x509_certificate((fleet / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name in MEMBERS:
        cert = x509.load_pem_x509_certificate((fleet / f"{name}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)  # raises if not
        assert [a.value for a in cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)] == [name]
        sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert ipaddress.ip_address("127.0.0.1") in sans.get_values_for_type(x509.IPAddress)
        assert "localhost" in sans.get_values_for_type(x509.DNSName)
        key = serialization.load_pem_private_key((fleet / f"{name}.key").read_bytes(), password=None)
        assert key.public_key() == cert.public_key()
        assert stat.S_IMODE((fleet / f"{name}.key").stat().st_mode) == 0o600
        assert check_member_files(fleet, name, _now()).cert == fleet / f"{name}.pem"


def test_the_router_s_certificate_also_names_its_netns_address_and_a_site_s_hosts(fleet, tmp_path):
    """A client checks that the listener's certificate names the host it connects to."""
    assert "127.0.0.3" in certificate_hosts(fleet / "router.pem")
    assert "127.0.0.3" not in certificate_hosts(fleet / "r1.pem")
    site = tmp_path / "site"
    init_fleet(site, ["r1"], replace(KeysParams(), router_hosts=("127.0.0.3", "router.site", "192.0.2.7")))
    assert {"127.0.0.3", "router.site", "192.0.2.7", "localhost"} <= set(
        certificate_hosts(site / "router.pem")
    )


def test_each_robot_signs_with_its_own_key_and_every_robot_knows_every_public_key(fleet):
    roster = load_roster(fleet)
    assert sorted(roster.signing_keys) == roster.robots
    for robot in roster.robots:
        identity = check_member_files(fleet, robot, _now())
        assert identity.signing_keys == roster.signing_keys
        keys = FleetKeys(robot, identity.signing_key, identity.signing_keys)  # checks the pair
        assert len(set(dict(keys.public_keys).values())) == 3
        assert stat.S_IMODE((fleet / f"{robot}.ed25519").stat().st_mode) == 0o600
    world = check_member_files(fleet, "world", _now())
    assert world.signing_key == b"" and world.signing_keys == roster.signing_keys


def test_the_roster_and_the_policy_file_are_the_fleet_s(fleet):
    roster = load_roster(fleet)
    assert roster.robots == ["r1", "r2", "r3"]
    assert roster.members["router"] == "router"
    assert json.loads((fleet / "access_control.json").read_text()) == access_policy(roster)


def test_a_fleet_is_made_only_in_a_new_or_empty_directory_with_distinct_robot_names(fleet, tmp_path):
    with pytest.raises(FleetError, match="not an empty directory"):
        init_fleet(fleet, ["r1"])
    with pytest.raises(FleetError, match="distinct"):
        init_fleet(tmp_path / "a", ["r1", "world"])
    with pytest.raises(FleetError, match="distinct"):
        init_fleet(tmp_path / "b", ["r1", "r1"])


def test_files_that_do_not_make_the_member_s_identity_are_refused_naming_the_file(fleet, tmp_path):
    other = tmp_path / "other"
    init_fleet(other, ["r1"])
    cases = [
        (lambda d: shutil.copy(other / "r1.pem", d / "r1.pem"), "r1.pem: not issued by the fleet CA"),
        (lambda d: shutil.copy(d / "r2.key", d / "r1.key"), "r1.key: not the private key of"),
        (lambda d: (d / "r1.key").write_text("garbage"), "r1.key: not an unencrypted PEM private key"),
        (lambda d: (d / "r1.pem").write_text("garbage"), "r1.pem: not a PEM certificate"),
        (lambda d: (d / "ca.pem").unlink(), "ca.pem: no such certificate"),
        (lambda d: (d / "r1.ed25519").unlink(), "r1.ed25519: no such signing key"),
        (
            lambda d: shutil.copy(d / "r2.ed25519", d / "r1.ed25519"),
            "r1.ed25519: not the private key of the roster",
        ),
        (lambda d: shutil.copy(d / "r1.key", d / "r1.ed25519"), "r1.ed25519: not an Ed25519 private key"),
        (
            lambda d: (d / "fleet.toml").write_text(
                (d / "fleet.toml").read_text().split("[signing_keys]")[0]
            ),
            "fleet.toml: no signing key of r1, r2, r3",
        ),
        (lambda d: (d / "fleet.toml").write_text("members = ["), "fleet.toml: not a TOML roster"),
        (
            lambda d: (d / "fleet.toml").write_text(
                '[members]\nworld = "world"\norchestrator = "orchestrator"\n'
            ),
            "'r1' is not a member",
        ),
    ]
    for spoil, needle in cases:
        d = tmp_path / "copy"
        shutil.copytree(fleet, d)
        spoil(d)
        with pytest.raises(FleetError, match="^" + str(d)) as e:
            check_member_files(d, "r1", _now())
        assert needle in str(e.value)
        shutil.rmtree(d)
    shutil.copytree(fleet, tmp_path / "renamed")
    for suffix in ("pem", "key"):  # r2's files as r1's: the name is wrong
        shutil.copy(tmp_path / "renamed" / f"r2.{suffix}", tmp_path / "renamed" / f"r1.{suffix}")
    with pytest.raises(FleetError, match="common name is"):
        check_member_files(tmp_path / "renamed", "r1", _now())
    with pytest.raises(FleetError, match="valid from"):
        check_member_files(fleet, "r1", _now() + datetime.timedelta(days=400))
    with pytest.raises(FleetError, match="no such fleet directory"):
        check_member_files(tmp_path / "nowhere", "r1", _now())
