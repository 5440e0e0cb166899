"""What signed merges cost: CPU per edge to sign and to verify (both ends' signatures), CPU
to take a ClusterSync of ``SigningCostParams.edges`` new signed edges (decode, build, verify),
against the same unsigned, and the wire size of such a message.

Run: ``python3 -m orchestrator.bench.signing`` (prints one line per figure).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from agent.core.meeting.cluster import ClusterState, MergeEdge, MergeEvidence
from agent.core.meeting.signing import (
    FleetKeys,
    edge_fault,
    end_signature,
    public_key_of,
    signed_part,
    with_signature,
)
from agent.core.meeting.wire import state_from_wire, state_to_wire
from protocol import codec
from protocol.messages import RadioFrame
from protocol.params import Params, positive
from protocol.peer import ClusterSync


@dataclass(frozen=True)
class SigningCostParams(Params):
    edges: int = positive(256)  # edges per ClusterSync (the default sync_edges_per_message)
    repeats: int = positive(5)  # timed rounds; the best is reported


def _fleet_keys(robots=("r1", "r2", "r3")) -> dict[str, FleetKeys]:
    raw = serialization.Encoding.Raw, serialization.PrivateFormat.Raw, serialization.NoEncryption()
    private = {r: Ed25519PrivateKey.generate().private_bytes(*raw) for r in robots}
    public = {r: public_key_of(k) for r, k in private.items()}
    return {r: FleetKeys(r, k, public) for r, k in private.items()}


def _edges(n: int, first_stamp: float) -> list[MergeEdge]:
    evidence = MergeEvidence(0.99, 40.0, 900, "clustered")
    return [
        MergeEdge(
            "r1", "r2", (0.01 * i, -0.02 * i, math.sin(i)), evidence, first_stamp + i, {"r1", "r2"}, (3, 4)
        )
        for i in range(n)
    ]


def _best_s(work, inputs) -> float:
    """The least CPU time (s) of ``work`` on any of ``inputs``."""
    best = math.inf
    for item in inputs:
        start = time.process_time()
        work(item)
        best = min(best, time.process_time() - start)
    return best


def main(params: SigningCostParams = SigningCostParams()) -> None:
    keys, n = _fleet_keys(), params.edges

    def signed(e):
        e = with_signature(e, "r1", end_signature(keys["r1"], e))
        return with_signature(e, "r2", end_signature(keys["r2"], e))

    # every round on edges of its own: a receiver caches the edges it has seen
    rounds = [_edges(n, 1e4 * k) for k in range(params.repeats)]
    sign_s = _best_s(lambda edges: [end_signature(keys["r1"], e) for e in edges], rounds)
    verify_s = _best_s(
        lambda edges: [edge_fault(e, keys["r3"]) for e in edges], [list(map(signed, r)) for r in rounds]
    )
    print(f"sign one end:                 {1e6 * sign_s / n:7.1f} us per edge")
    print(f"verify both ends:             {1e6 * verify_s / n:7.1f} us per edge")
    for name, sign_them in (("unsigned", False), ("signed", True)):
        payloads = [
            codec.encode(
                ClusterSync("r1", "r3", 9.0, *state_to_wire(ClusterState(map(signed, r) if sign_them else r)))
            )
            for r in rounds
        ]

        def take(payload, sign_them=sign_them):
            sync = codec.decode(payload, ClusterSync)
            received, _ = state_from_wire(sync.edges, sync.versions, sync.vetoes)
            if sign_them:
                signed_part(received, ClusterState(), keys["r3"], "r1")

        frame = codec.encode(RadioFrame("r1", 1, 0, payloads[0]))
        print(
            f"ClusterSync of {n} {name + ' edges:':17s} {1e3 * _best_s(take, payloads):7.2f} ms CPU to take, "
            f"{len(payloads[0])} bytes ({len(payloads[0]) / n:.0f} per edge), frame {len(frame)} bytes"
        )


if __name__ == "__main__":
    main()
