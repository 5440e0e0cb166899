"""What kernel loss does to one zenoh link: TCP against UDP (docs/running.md, "--netns").

Run as root inside a private network namespace, never elsewhere (it sets up ``lo`` and an
nftables table there), e.g.::

    unshare -n python3 docs/measure/zenoh_link_loss.py --link udp --loss 30

Two sessions on 127.0.0.11 and 127.0.0.12 (the link bound to its source with ``#bind``, gossip,
multicast scouting and shared memory off); the kernel drops ``--loss`` % of the packets each
way (input hook), from before the subscriber is declared (``--loss-from declare``) or once the
publisher matches it (``--loss-from match``). The publisher puts ``--count`` messages of
``--size`` bytes at ``--rate`` Hz; prints what arrived, the latency, whether the link lived.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import threading
import time

import zenoh

A, B, PORT = "127.0.0.11", "127.0.0.12", 7447
MATCH_WAIT_S = 20.0  # wall s the publisher waits to match the subscriber
DRAIN_S = 3.0  # wall s left for the last messages to arrive


def _sh(cmd: list[str]) -> str:
    return subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=10).stdout


def _config(listen: list[str], connect: list[str], lease_ms: int) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("transport/link/tx/lease", str(lease_ms))
    c.insert_json5("transport/shared_memory/enabled", "false")
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    return c


def _start_loss(percent: int) -> None:
    for src, dst in ((A, B), (B, A)):
        rule = f"ip saddr {src} ip daddr {dst} numgen random mod 100 < {percent} counter drop"
        _sh(["nft", f"add rule inet zlink input {rule}"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--link", choices=("tcp", "udp"), default="udp")
    p.add_argument("--loss", type=int, default=30, help="percent of the packets dropped, each way")
    p.add_argument("--loss-from", choices=("declare", "match"), default="match")
    p.add_argument("--count", type=int, default=1000)
    p.add_argument("--size", type=int, default=1000, help="bytes per message")
    p.add_argument("--rate", type=float, default=50.0, help="messages per second")
    p.add_argument("--lease-ms", type=int, default=10_000)
    p.add_argument("--best-effort", action="store_true", help="publish best effort (default reliable)")
    args = p.parse_args()
    _sh(["ip", "link", "set", "lo", "up"])
    _sh(["nft", "add table inet zlink"])
    _sh(["nft", "add chain inet zlink input { type filter hook input priority 0; }"])
    sub_side = zenoh.open(_config([f"{args.link}/{A}:{PORT}"], [], args.lease_ms))
    pub_side = zenoh.open(_config([], [f"{args.link}/{A}:{PORT}#bind={B}:0"], args.lease_ms))
    got, lock = [], threading.Lock()

    def on_sample(sample):
        with lock:
            got.append((int.from_bytes(sample.payload.to_bytes()[:4], "big"), time.monotonic()))

    if args.loss_from == "declare":
        _start_loss(args.loss)
    sub = sub_side.declare_subscriber("m/x", on_sample)
    reliability = zenoh.Reliability.BEST_EFFORT if args.best_effort else zenoh.Reliability.RELIABLE
    pub = pub_side.declare_publisher(
        "m/x", congestion_control=zenoh.CongestionControl.BLOCK, reliability=reliability
    )
    t0 = time.monotonic()
    while not pub.matching_status.matching and time.monotonic() - t0 < MATCH_WAIT_S:
        time.sleep(0.01)
    matched = pub.matching_status.matching
    if args.loss_from == "match":
        _start_loss(args.loss)
    sent, pad, start = {}, b"x" * max(0, args.size - 4), time.monotonic()
    for i in range(args.count):
        sent[i] = time.monotonic()
        pub.put(i.to_bytes(4, "big") + pad)
        time.sleep(max(0.0, start + (i + 1) / args.rate - time.monotonic()))
    time.sleep(DRAIN_S)
    with lock:
        arrived = list(got)
    latency_ms = sorted(1e3 * (t - sent[i]) for i, t in arrived)
    print(
        f"{args.link}, loss {args.loss} % from {args.loss_from}, lease {args.lease_ms} ms, "
        f"{'best effort' if args.best_effort else 'reliable'}: matched {matched}; "
        f"received {len({i for i, _ in arrived})} of {args.count}"
    )
    if latency_ms:
        n = len(latency_ms)
        print(
            f"latency ms: p50 {latency_ms[n // 2]:.2f}, p90 {latency_ms[int(0.9 * n)]:.2f}, "
            f"max {latency_ms[-1]:.1f}"
        )
    print(f"link alive at the end: {len(list(sub_side.info.peers_zid())) == 1}")
    sub.undeclare()
    pub.undeclare()
    pub_side.close()
    sub_side.close()


if __name__ == "__main__":
    main()
