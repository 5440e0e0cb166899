"""A fleet in a private network namespace (``clusterslam run --netns``): the address plan,
every process's zenoh endpoints, and entering the namespace.

The plan, fixed (the namespace is the run's own, so fixed ports are safe): the orchestrator's
hub listens on ``tcp/127.0.0.1:PORT``, the world on ``tcp/127.0.0.2:PORT``, robot rN on
``127.0.0.10 + N`` (r1 127.0.0.11, r2 127.0.0.12, ..., r246 127.0.1.0), over the run's robot
link protocol. Gossip is off, so every link is configured here and bound (``#bind=``) to its
process's own address: the world connects to the hub, each robot to the hub, the world and
every robot after it (r1 to r2..rN, r2 to r3..rN, ...). A robot spawned into the running
world takes the next address and connects to every robot before it (they listen already).
Peers do not relay for each other, so robot-to-robot traffic goes only over the pair's own
link, which the kernel's rules see in both directions (``orchestrator.kernel_links``).

A secure run's plan (``--secure --netns``) is routed instead: a router (``orchestrator.router``)
listens on ``tls/127.0.0.3:PORT``, and the hub, the world and every robot link to it as mTLS
clients, each from its own address; nothing else listens, so every message crosses the router,
which enforces the fleet's policy. Its certificate names 127.0.0.3 (``fleet_keys``): zenoh checks
that the certificate of the listener it connects to names the locator's host (the clients'
certificates are checked against the CA only).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import ipaddress
import os
import shutil
import subprocess

from protocol.run import KernelParams

HUB_ADDRESS = "127.0.0.1"  # the orchestrator's hub (its observer session)
WORLD_ADDRESS = "127.0.0.2"
ROUTER_ADDRESS = "127.0.0.3"  # a secure run's router
ROBOT_ADDRESS_BASE = ipaddress.ip_address("127.0.0.10")  # robot rN at this + N
CLONE_NEWNET = 0x40000000  # linux/sched.h


def robot_address(robot_ids: list[str], robot: str) -> str:
    """Robot ``robot``'s address: the plan numbers the run's robots in order, from 1."""
    return str(ROBOT_ADDRESS_BASE + robot_ids.index(robot) + 1)


def robot_addresses(robot_ids: list[str]) -> dict[str, str]:
    return {rid: robot_address(robot_ids, rid) for rid in robot_ids}


def _endpoint(proto: str, address: str, port: int, bind: str | None = None) -> str:
    return f"{proto}/{address}:{port}" + (f"#bind={bind}:0" if bind else "")


def hub_endpoints(kernel: KernelParams, routed: bool = False) -> tuple[list[str], list[str]]:
    """(listen, connect) of the orchestrator's hub (``routed``: a secure run's plan)."""
    return via_router(kernel, HUB_ADDRESS) if routed else ([_endpoint("tcp", HUB_ADDRESS, kernel.port)], [])


def world_endpoints(kernel: KernelParams, routed: bool = False) -> tuple[list[str], list[str]]:
    """(listen, connect) of the world."""
    if routed:
        return via_router(kernel, WORLD_ADDRESS)
    return [_endpoint("tcp", WORLD_ADDRESS, kernel.port)], [
        _endpoint("tcp", HUB_ADDRESS, kernel.port, WORLD_ADDRESS)
    ]


def robot_peers_to_connect(robot_ids: list[str], robot: str, started: int) -> list[str]:
    """The robots ``robot`` connects to: of the run's ``started`` first robots (those of its
    start), the ones after it; a robot spawned later (at or past ``started``), every one
    before it."""
    i = robot_ids.index(robot)
    return robot_ids[i + 1 : started] if i < started else robot_ids[:i]


def agent_endpoints(
    kernel: KernelParams, robot_ids: list[str], robot: str, started: int, routed: bool = False
) -> tuple[list[str], list[str]]:
    """(listen, connect) of robot ``robot``'s agent (``robot_peers_to_connect``): it listens
    for the robots that connect to it and connects to the hub, the world and the others,
    every link from its own address (``routed``: only to the router)."""
    own = robot_address(robot_ids, robot)
    if routed:
        return via_router(kernel, own)
    connect = [
        _endpoint("tcp", HUB_ADDRESS, kernel.port, own),
        _endpoint("tcp", WORLD_ADDRESS, kernel.port, own),
        *(
            _endpoint(kernel.robot_link, robot_address(robot_ids, r), kernel.port, own)
            for r in robot_peers_to_connect(robot_ids, robot, started)
        ),
    ]
    return [_endpoint(kernel.robot_link, own, kernel.port)], connect


def router_listen(kernel: KernelParams) -> list[str]:
    """Where a secure run's router listens."""
    return [_endpoint("tls", ROUTER_ADDRESS, kernel.port)]


def via_router(kernel: KernelParams, own: str) -> tuple[list[str], list[str]]:
    """(listen, connect) of a client of a secure run's router, linking from address ``own``."""
    return [], [_endpoint("tls", ROUTER_ADDRESS, kernel.port, own)]


def listening(ss_output: str, address: str, port: int) -> bool:
    """Whether ``ss -tlnH`` output shows a TCP listener on ``address:port``."""
    return any(
        len(parts) >= 4 and parts[3] == f"{address}:{port}"
        for parts in (line.split() for line in ss_output.splitlines())
    )


def listeners() -> str:
    """``ss -tlnH``: the TCP listeners of this network namespace."""
    return subprocess.run(["ss", "-tlnH"], check=True, capture_output=True, text=True, timeout=10).stdout


class NamespaceError(RuntimeError):
    """The run cannot make or set up its namespace (one line)."""


def enter_private_namespace() -> None:
    """Move this thread (the main one, before any socket is opened) into a new network
    namespace with its loopback up; the processes it starts afterwards are in it too. Needs
    root (CAP_SYS_ADMIN), ``ip`` and ``nft``: NamespaceError otherwise."""
    missing = [tool for tool in ("ip", "nft", "ss") if shutil.which(tool) is None]
    if missing:
        raise NamespaceError(f"--netns needs {', '.join(missing)} (apt-get install iproute2 nftables)")
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.unshare(CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise NamespaceError(f"--netns: unshare(CLONE_NEWNET): {os.strerror(err)} (it needs root)")
    done = subprocess.run(["ip", "link", "set", "lo", "up"], capture_output=True, text=True, timeout=10)
    if done.returncode != 0:
        raise NamespaceError(f"--netns: ip link set lo up: {done.stderr.strip()}")


def namespace_of(pid: int | str = "self") -> str:
    """The network namespace of process ``pid`` (e.g. ``net:[4026532281]``)."""
    return os.readlink(f"/proc/{pid}/ns/net")
