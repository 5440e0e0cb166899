"""The --netns address plan and endpoints, and the nftables rule text (pure: no nft runs)."""

import pytest

from orchestrator.kernel_links import (
    added_pairs_script,
    counter_packets,
    established_links,
    fault_script,
    missing_robot_links,
    pair_tag,
    table_script,
    world_loss_changes,
)
from orchestrator.netns import (
    agent_endpoints,
    hub_endpoints,
    listening,
    robot_addresses,
    router_listen,
    world_endpoints,
)
from protocol.net import check_endpoint
from protocol.params import ParamsError
from protocol.run import KernelParams, RunParams, SessionParams

IDS = ["r1", "r2", "r3"]


def test_the_address_plan_gives_each_robot_its_own_loopback_address():
    assert robot_addresses(IDS) == {"r1": "127.0.0.11", "r2": "127.0.0.12", "r3": "127.0.0.13"}
    many = robot_addresses([f"r{i}" for i in range(1, 257)])
    assert many["r245"] == "127.0.0.255" and many["r246"] == "127.0.1.0" and many["r256"] == "127.0.1.10"
    assert len(set(many.values())) == 256


def test_every_link_is_configured_bound_to_its_process_and_loopback():
    kernel = KernelParams()
    assert hub_endpoints(kernel) == (["tcp/127.0.0.1:7447"], [])
    assert world_endpoints(kernel) == (["tcp/127.0.0.2:7447"], ["tcp/127.0.0.1:7447#bind=127.0.0.2:0"])
    listen, connect = agent_endpoints(kernel, IDS, "r2", 3)
    assert listen == ["udp/127.0.0.12:7447"]
    assert connect == [
        "tcp/127.0.0.1:7447#bind=127.0.0.12:0",
        "tcp/127.0.0.2:7447#bind=127.0.0.12:0",
        "udp/127.0.0.13:7447#bind=127.0.0.12:0",  # only the robots after it: one link a pair
    ]
    assert agent_endpoints(kernel, IDS, "r3", 3)[1][2:] == []
    tcp_links = agent_endpoints(KernelParams(robot_link="tcp"), IDS, "r1", 3)
    assert tcp_links[0] == ["tcp/127.0.0.11:7447"] and tcp_links[1][2].startswith("tcp/127.0.0.12")
    for ep in [*listen, *connect]:
        check_endpoint(ep)


def test_a_spawned_robot_connects_to_every_robot_before_it_and_none_to_it():
    kernel, ids = KernelParams(), ["r1", "r2", "r3", "r4", "r5"]  # r4 and r5 spawned: 3 at the start
    assert agent_endpoints(kernel, ids, "r1", 3)[1][2:] == [
        "udp/127.0.0.12:7447#bind=127.0.0.11:0",
        "udp/127.0.0.13:7447#bind=127.0.0.11:0",  # not to r4, r5: not there when r1 starts
    ]
    listen, connect = agent_endpoints(kernel, ids, "r5", 3)
    assert listen == ["udp/127.0.0.15:7447"]
    assert connect[2:] == [f"udp/127.0.0.1{i}:7447#bind=127.0.0.15:0" for i in range(1, 5)]
    pairs = {(a, b) for a in ids for b in ids if a < b}
    links = {  # every pair has exactly one link, opened by one of its two ends
        tuple(sorted((a, b)))
        for a in ids
        for b in ids
        if f"udp/{robot_addresses(ids)[b]}:7447#bind={robot_addresses(ids)[a]}:0"
        in agent_endpoints(kernel, ids, a, 3)[1]
    }
    assert links == pairs and sum(len(agent_endpoints(kernel, ids, a, 3)[1]) - 2 for a in ids) == len(pairs)


def test_a_spawned_robots_pairs_are_added_to_the_table_in_place():
    script = added_pairs_script([("127.0.0.14", "127.0.0.11")])
    tag = pair_tag("127.0.0.14", "127.0.0.11")
    assert script.splitlines() == [
        f"add counter inet clusterslam seen_{tag}",
        f"add counter inet clusterslam dropped_{tag}",
        f"add chain inet clusterslam pair_{tag}",
        f"add rule inet clusterslam input ip saddr 127.0.0.14 ip daddr 127.0.0.11 jump pair_{tag}",
    ]
    assert "delete" not in script  # the others' counters go on


def test_a_secure_plan_links_every_process_only_to_its_router_from_its_own_address():
    kernel = KernelParams()
    router = "tls/127.0.0.3:7447"
    assert router_listen(kernel) == [router]
    assert hub_endpoints(kernel, routed=True) == ([], [f"{router}#bind=127.0.0.1:0"])
    assert world_endpoints(kernel, routed=True) == ([], [f"{router}#bind=127.0.0.2:0"])
    assert agent_endpoints(kernel, IDS, "r2", 3, routed=True) == ([], [f"{router}#bind=127.0.0.12:0"])
    run = RunParams(netns=True, secure=True)
    assert run.session() == SessionParams(
        gossip=False, lease_ms=10_000, shared_memory=False, open_timeout_ms=1_000, mode="client"
    )
    with pytest.raises(ParamsError, match="links only through its router"):
        RunParams(netns=True, secure=True, radio="kernel")


def test_a_listener_is_found_in_ss_output():
    out = "LISTEN 0      1024   127.0.0.3:7447 *:*\nLISTEN 0 1024 127.0.0.1:7447 *:*\n"
    assert listening(out, "127.0.0.3", 7447) and not listening(out, "127.0.0.3", 7448)
    assert not listening(out, "127.0.0.2", 7447)


def test_a_netns_run_turns_gossip_and_shared_memory_off():
    assert RunParams().session() == SessionParams()
    assert RunParams(netns=True).session() == SessionParams(
        gossip=False, lease_ms=10_000, shared_memory=False, open_timeout_ms=1_000
    )
    with pytest.raises(ValueError, match="radio kernel needs netns"):
        RunParams(radio="kernel")


def test_the_table_jumps_every_ordered_pair_to_its_own_counted_chain():
    script = table_script([("127.0.0.11", "127.0.0.12"), ("127.0.0.12", "127.0.0.11")])
    tag = pair_tag("127.0.0.11", "127.0.0.12")
    assert tag == "127_0_0_11_to_127_0_0_12"
    assert f"add counter inet clusterslam seen_{tag}" in script
    assert f"add counter inet clusterslam dropped_{tag}" in script
    assert "type filter hook input priority 0; policy accept;" in script
    assert f"ip saddr 127.0.0.11 ip daddr 127.0.0.12 jump pair_{tag}" in script
    assert "ip saddr 127.0.0.12 ip daddr 127.0.0.11 jump pair_127_0_0_12_to_127_0_0_11" in script
    assert script.startswith("table inet clusterslam\ndelete table inet clusterslam\n")  # made anew


def test_a_fault_is_the_pair_chain_rewritten():
    chain = "inet clusterslam pair_127_0_0_11_to_127_0_0_12"
    seen = f'add rule {chain} counter name "seen_127_0_0_11_to_127_0_0_12"'
    dropped = 'counter name "dropped_127_0_0_11_to_127_0_0_12" drop'
    assert fault_script("127.0.0.11", "127.0.0.12", 0) == f"flush chain {chain}\n{seen}\n"
    assert fault_script("127.0.0.11", "127.0.0.12", 30).splitlines() == [
        f"flush chain {chain}",
        seen,
        f"add rule {chain} numgen random mod 100 < 30 {dropped}",
    ]
    assert fault_script("127.0.0.11", "127.0.0.12", 100).splitlines()[2] == f"add rule {chain} {dropped}"
    for bad in (-1, 101, 2.5):
        with pytest.raises(ValueError, match="integer percent"):
            fault_script("127.0.0.11", "127.0.0.12", bad)


def test_counters_and_sockets_are_read_from_nft_and_ss_output():
    listing = {
        "nftables": [
            {"metainfo": {"json_schema_version": 1}},
            {
                "counter": {
                    "family": "inet",
                    "name": "seen_x",
                    "table": "clusterslam",
                    "packets": 7,
                    "bytes": 9,
                }
            },
            {"counter": {"family": "inet", "name": "seen_x", "table": "other", "packets": 1, "bytes": 1}},
        ]
    }
    assert counter_packets(listing) == {"seen_x": 7}
    ss = (
        "udp   ESTAB 0      0         127.0.0.11:38949   127.0.0.12:7447\n"
        "tcp   ESTAB 0      0         127.0.0.12:47877   127.0.0.1:7447\n"
        "udp   UNCONN 0     0         127.0.0.12:7447    *:*\n"
    )
    links = established_links(ss)
    assert links == [
        ("udp", "127.0.0.11:38949", "127.0.0.12:7447"),
        ("tcp", "127.0.0.12:47877", "127.0.0.1:7447"),
    ]
    addresses = robot_addresses(IDS)
    assert missing_robot_links(links, addresses, "udp", 7447) == ["r1-r3", "r2-r3"]
    assert missing_robot_links(links, addresses, "tcp", 7447) == ["r1-r2", "r1-r3", "r2-r3"]


def test_the_kernel_follows_the_world_in_steps_and_always_to_0_and_100():
    now = {("r1", "r2"): 0, ("r1", "r3"): 30, ("r2", "r3"): 50}
    rows = {("r2", "r1"): 0.02, ("r1", "r2"): 0.02, ("r3", "r1"): 1.0, ("r2", "r3"): 0.53}
    # r1-r2 at 2 %: below a 5 % step; r1-r3 out of range: 100 at once; r2-r3 53 %: below the step
    assert world_loss_changes(rows, 0, now, 5) == {("r1", "r3"): 100}
    assert world_loss_changes(rows, 0, now, 1) == {("r1", "r2"): 2, ("r1", "r3"): 100, ("r2", "r3"): 53}
    # on top of a base loss of 30 %: 1 - 0.98 * 0.7 = 31.4 %
    assert world_loss_changes(rows, 30, {("r1", "r2"): 0}, 5) == {("r1", "r2"): 31}
    assert world_loss_changes({("r1", "r2"): 0.0}, 0, {("r1", "r2"): 3}, 5) == {("r1", "r2"): 0}
    assert world_loss_changes({}, 0, now, 5) == {}  # no row yet: nothing moves
