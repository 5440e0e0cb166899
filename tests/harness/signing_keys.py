"""Ed25519 keys of a made-up fleet for the tests: each robot's private key derives from its
name, so every test and run gets the same keys."""

from __future__ import annotations

import hashlib

from agent.core.meeting.signing import FleetKeys, public_key_of

ROBOTS = ("r1", "r2", "r3")


def private_key(robot: str) -> bytes:
    return hashlib.blake2b(f"test key of {robot}".encode(), digest_size=32).digest()


def fleet_keys(robots=ROBOTS) -> dict[str, FleetKeys]:
    """robot -> its FleetKeys (its private key, every robot's public key)."""
    public = {r: public_key_of(private_key(r)) for r in robots}
    return {r: FleetKeys(r, private_key(r), public) for r in robots}
