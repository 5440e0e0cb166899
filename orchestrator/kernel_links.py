"""Real link faults between robots: the nftables table of a ``--netns`` run.

Every ordered pair of robot addresses (src, dst) has a chain the input hook jumps to for
packets from src to dst; the chain counts every packet (counter ``seen_<pair>``) and holds
the pair's fault: nothing, a random drop of P % (``numgen random mod 100 < P``, the kernel
drops silently) or a drop of everything (a partition), counted in ``dropped_<pair>``. A
fault is set by rewriting the pair's chain in one ``nft -f`` transaction, so its counters
go on. One function per fault (``cut``, ``set_loss``, ``heal``), each on both directions of
a robot pair. The rule text is built by pure functions; ``KernelLinks`` runs ``nft``.
"""

from __future__ import annotations

import json
import subprocess

TABLE = "clusterslam"
FAMILY = "inet"
NFT_TIMEOUT_S = 10.0  # wall s one nft call may take


def pair_tag(src: str, dst: str) -> str:
    """The name part of pair (src, dst) in chains and counters: ``127_0_0_11_to_127_0_0_12``."""
    return f"{src}_to_{dst}".replace(".", "_")


def table_script(pairs) -> str:
    """An nft script that (re)creates the table: its input hook, and for every (src, dst) in
    ``pairs`` what ``added_pairs_script`` adds."""
    lines = [
        f"table {FAMILY} {TABLE}",
        f"delete table {FAMILY} {TABLE}",
        f"table {FAMILY} {TABLE} {{",
        "  chain input {",
        "    type filter hook input priority 0; policy accept;",
        "  }",
        "}",
    ]
    return "\n".join(lines) + "\n" + added_pairs_script(pairs)


def added_pairs_script(pairs) -> str:
    """An nft script that adds pairs (src, dst) to the table: each one's counters, its empty
    chain and the input hook's jump to it (at the start, and for a robot spawned since)."""
    lines = []
    for src, dst in pairs:
        tag = pair_tag(src, dst)
        lines += [
            f"add counter {FAMILY} {TABLE} seen_{tag}",
            f"add counter {FAMILY} {TABLE} dropped_{tag}",
            f"add chain {FAMILY} {TABLE} pair_{tag}",
            f"add rule {FAMILY} {TABLE} input ip saddr {src} ip daddr {dst} jump pair_{tag}",
        ]
    return "\n".join(lines) + "\n"


def fault_script(src: str, dst: str, loss_percent: int) -> str:
    """An nft script that sets pair (src, dst)'s fault: ``loss_percent`` 0 passes everything,
    100 drops everything (a partition), in between drops at random."""
    if not (isinstance(loss_percent, int) and 0 <= loss_percent <= 100):
        raise ValueError(f"loss must be an integer percent in [0, 100], got {loss_percent!r}")
    tag = pair_tag(src, dst)
    chain = f"{FAMILY} {TABLE} pair_{tag}"
    lines = [f"flush chain {chain}", f'add rule {chain} counter name "seen_{tag}"']
    if loss_percent == 100:
        lines.append(f'add rule {chain} counter name "dropped_{tag}" drop')
    elif loss_percent > 0:
        lines.append(
            f'add rule {chain} numgen random mod 100 < {loss_percent} counter name "dropped_{tag}" drop'
        )
    return "\n".join(lines) + "\n"


def counter_packets(listing: dict) -> dict[str, int]:
    """{counter name: packets} of this table in ``nft -j list counters`` output."""
    return {
        item["counter"]["name"]: int(item["counter"]["packets"])
        for item in listing.get("nftables", ())
        if "counter" in item and item["counter"].get("table") == TABLE
    }


def established_links(ss_output: str) -> list[tuple[str, str, str]]:
    """(protocol, local address:port, peer address:port) of each connected socket in ``ss
    -tunH`` output (UDP sockets that connected show as ESTAB too)."""
    links = []
    for line in ss_output.splitlines():
        parts = line.split()
        if len(parts) >= 6 and parts[1] == "ESTAB":
            links.append((parts[0], parts[4], parts[5]))
    return links


def missing_robot_links(links, addresses: dict[str, str], proto: str, port: int) -> list[str]:
    """The robot links (``a-b``, a before b in ``addresses``: a connects to b) that no
    connected socket in ``links`` (``established_links``) carries from a's address to b's."""
    have = {(p, local.rpartition(":")[0], peer) for p, local, peer in links}
    robots = list(addresses)
    return [
        f"{a}-{b}"
        for i, a in enumerate(robots)
        for b in robots[i + 1 :]
        if (proto, addresses[a], f"{addresses[b]}:{port}") not in have
    ]


def world_loss_changes(
    link_loss: dict, base_percent: int, current: dict, step_percent: int
) -> dict[tuple[str, str], int]:
    """{(a, b): percent} for the robot pairs of ``current`` ({(a, b): percent now}, a before b)
    whose rule should follow the world: the world's loss of the pair (the larger of its two
    rows' in ``link_loss``, {(receiver, sender): loss}) on top of ``base_percent``, when it is
    ``step_percent`` or more away from the rule's, or reaches 0 or 100."""
    changes = {}
    for (a, b), now in current.items():
        losses = [link_loss[k] for k in ((a, b), (b, a)) if k in link_loss]
        if not losses:
            continue  # no row yet: the pair stays where it is
        target = round(100.0 * (1.0 - (1.0 - max(losses)) * (1.0 - base_percent / 100.0)))
        if target != now and (abs(target - now) >= step_percent or target in (0, 100)):
            changes[(a, b)] = target
    return changes


class KernelLinks:
    """The table of a run whose robots have ``addresses`` ({robot: address}); every pair
    starts at ``base_loss_percent`` and ``heal`` returns it there."""

    def __init__(self, addresses: dict[str, str], base_loss_percent: int):
        self.addresses, self.base_loss_percent = dict(addresses), base_loss_percent
        robots = list(self.addresses)
        self.pairs = [(a, b) for a in robots for b in robots if a != b]  # ordered robot pairs
        self.loss_percent: dict[tuple[str, str], int] = {}

    def create(self) -> None:
        """The table, every pair without loss."""
        script = table_script([self._addresses(a, b) for a, b in self.pairs])
        _nft(script + "".join(fault_script(*self._addresses(a, b), 0) for a, b in self.pairs))
        self.loss_percent = dict.fromkeys(self.pairs, 0)

    def add_robot(self, robot: str, address: str, percent: int) -> None:
        """Robot ``robot`` (spawned) at ``address``: its pairs with every robot, at ``percent`` %."""
        self.addresses[robot] = address
        added = [(a, b) for o in self.addresses if o != robot for a, b in ((robot, o), (o, robot))]
        script = added_pairs_script([self._addresses(a, b) for a, b in added])
        _nft(script + "".join(fault_script(*self._addresses(a, b), percent) for a, b in added))
        self.pairs += added
        self.loss_percent.update(dict.fromkeys(added, percent))

    def set_loss_everywhere(self, percent: int) -> None:
        """Every pair at ``percent`` %, its counters from zero again."""
        script = "".join(fault_script(*self._addresses(a, b), percent) for a, b in self.pairs)
        _nft(script + f"reset counters table {FAMILY} {TABLE}\n")
        self.loss_percent = dict.fromkeys(self.pairs, percent)

    def set_loss(self, a: str, b: str, percent: int) -> None:
        """The kernel drops ``percent`` % of the packets between robots a and b, each way."""
        self.set_losses({(a, b): percent})

    def set_losses(self, losses: dict[tuple[str, str], int]) -> None:
        """``set_loss`` of every pair of ``losses`` ({(a, b): percent}), in one transaction."""
        _nft(
            "".join(
                fault_script(*self._addresses(s, d), percent)
                for (a, b), percent in losses.items()
                for s, d in ((a, b), (b, a))
            )
        )
        for (a, b), percent in losses.items():
            self.loss_percent[(a, b)] = self.loss_percent[(b, a)] = percent

    def pair_losses(self) -> dict[tuple[str, str], int]:
        """{(a, b): percent} of every robot pair, a before b."""
        robots = list(self.addresses)
        return {(a, b): self.loss_percent[(a, b)] for i, a in enumerate(robots) for b in robots[i + 1 :]}

    def cut(self, a: str, b: str) -> None:
        """No packet between robots a and b (a partition of the pair)."""
        self.set_loss(a, b, 100)

    def heal(self, a: str, b: str) -> None:
        """Robots a and b back at the run's loss."""
        self.set_loss(a, b, self.base_loss_percent)

    def counters(self) -> dict[tuple[str, str], dict[str, int]]:
        """{(sender, receiver): {"seen_packets", "dropped_packets"}} since the table was made
        or ``set_loss_everywhere``."""
        out = subprocess.run(
            ["nft", "-j", "list", "counters", "table", FAMILY, TABLE],
            check=True,
            capture_output=True,
            text=True,
            timeout=NFT_TIMEOUT_S,
        ).stdout
        packets = counter_packets(json.loads(out))
        result = {}
        for a, b in self.pairs:
            tag = pair_tag(*self._addresses(a, b))
            result[(a, b)] = {
                "seen_packets": packets[f"seen_{tag}"],
                "dropped_packets": packets[f"dropped_{tag}"],
            }
        return result

    def _addresses(self, a: str, b: str) -> tuple[str, str]:
        return self.addresses[a], self.addresses[b]


def _nft(script: str) -> None:
    done = subprocess.run(
        ["nft", "-f", "-"], input=script, capture_output=True, text=True, timeout=NFT_TIMEOUT_S
    )
    if done.returncode != 0:
        raise RuntimeError(f"nft failed: {done.stderr.strip()}")


def socket_links() -> list[tuple[str, str, str]]:
    """The connected TCP and UDP sockets of this network namespace (``ss -tunH``)."""
    out = subprocess.run(["ss", "-tunH"], check=True, capture_output=True, text=True, timeout=NFT_TIMEOUT_S)
    return established_links(out.stdout)
