"""The hostile process of ``clusterslam bench hostile``: started by the bench (a subprocess),
stopped by its pid (SIGTERM, then SIGKILL).

It opens two sessions to the run's hub: a stranger that trusts the fleet's CA but holds no
certificate, which subscribes to everything of the run and puts stops and asks a query (it
must get nothing delivered, and deliver nothing); and a member holding the certificate of
``--name``, a robot of the fleet's roster that runs no agent, which hears the robots'
beacons for the tick and epoch to stamp its frames with, asks the robots' queries, and puts
the campaign (``hostile_messages``) at an even pace from the first tick it hears up to
``--until-tick``, on its own keys and on keys its access control forbids. Then it writes
what it did to ``--out`` (JSON) and waits to be stopped.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import zenoh

from agent.core.meeting.signing import FleetKeys
from orchestrator.bench.hostile_messages import SEQ_BOMB, Campaign, shots
from protocol import codec
from protocol.fleet import CA_CERT_FILE, check_member_files
from protocol.keys import Keys
from protocol.lifetime import StopSignal, dump_stacks_on_request
from protocol.messages import RadioFrame, Stop
from protocol.net import make_config, open_session
from protocol.run import SessionParams
from protocol.schema import ProtocolError

STRANGER_PUTS = 100  # stops the stranger puts
QUERY_TIMEOUT_S = 1.0  # wall s one forbidden query waits for replies
BEACON_WAIT_S = 60.0  # wall s to hear a first beacon
IDLE_LIMIT_S = 3600.0  # wall s the campaign may take, and the process then waits to be stopped
BEACON_TICKS = 10  # ticks between a robot's beacons, about (1 s of sim time)
PACE_S = 0.005  # wall s between looks at the tick while ahead of the campaign's pace
LOOK_S = 0.05  # wall s between looks at the beacons heard, or at the stop signal while idle


class Heard:
    """The latest (epoch, tick) of the robots' beacons (a callback fills it), and the tick
    now as the pace since the one before says (at most a beacon period after the latest)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.epoch, self.tick, self.beacons = 0, 0, 0
        self.at_s, self.ticks_per_s = time.monotonic(), 0.0

    def on_beacon(self, sample) -> None:
        try:
            frame = codec.decode(sample.payload.to_bytes(), RadioFrame)
        except ProtocolError:
            return
        now = time.monotonic()
        with self.lock:
            if frame.epoch == self.epoch and frame.tick > self.tick:
                self.ticks_per_s = (frame.tick - self.tick) / max(1e-3, now - self.at_s)
            if frame.epoch != self.epoch or frame.tick > self.tick:
                self.epoch, self.tick, self.at_s = frame.epoch, frame.tick, now
            self.beacons += 1

    def now(self) -> tuple[int, int, float]:
        """(epoch, the latest tick heard, the tick now by the pace)."""
        with self.lock:
            since = min(BEACON_TICKS, self.ticks_per_s * (time.monotonic() - self.at_s))
            return self.epoch, self.tick, self.tick + since


class Stranger:
    """A session without a certificate: counts what reaches it."""

    def __init__(self, fleet: Path, endpoint: str, keys: Keys):
        config = make_config(listen=[], connect=[endpoint])
        config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(fleet / CA_CERT_FILE)))
        self.session = zenoh.open(config)
        self.received = 0
        self._sub = self.session.declare_subscriber(
            f"{keys.prefix}/**", self._on_sample, allowed_origin=zenoh.Locality.REMOTE
        )  # its own puts aside
        self.keys = keys

    def _on_sample(self, sample) -> None:
        self.received += 1

    def attack(self, robots) -> int:
        stop = codec.encode(Stop("hostile stranger", now=True))
        for _ in range(STRANGER_PUTS):
            self.session.put(self.keys.stop, stop)
        replies = sum(
            1 for r in self.session.get(self.keys.trajectory(robots[0]), timeout=QUERY_TIMEOUT_S) if r.ok
        )
        return replies

    def peers(self) -> int:
        return len(list(self.session.info.peers_zid()))

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def _forbidden_queries(session, keys: Keys, robots) -> int:
    """Replies to the robots' map and trajectory queries (they answer the orchestrator only)."""
    replies = 0
    for robot in robots:
        for key in (keys.trajectory(robot), keys.map(robot)):
            replies += sum(1 for r in session.get(key, timeout=QUERY_TIMEOUT_S) if r.ok is not None)
    return replies


def run(args, stopping: StopSignal) -> dict:
    keys, robots = Keys(args.run), tuple(args.robots.split(","))
    now = datetime.datetime.now(datetime.timezone.utc)
    identity = check_member_files(args.fleet, args.name, now)
    signing = FleetKeys(args.name, identity.signing_key, identity.signing_keys)
    campaign = Campaign(args.run, args.name, robots, args.seed, signing)
    stranger = Stranger(args.fleet, args.connect, keys)
    session = open_session(
        listen=["tls/127.0.0.1:0"],
        connect=[args.connect],
        params=SessionParams(shared_memory=False),
        identity=identity,
    )
    heard = Heard()
    beacons = [
        session.declare_subscriber(keys.beacon(r), heard.on_beacon, allowed_origin=zenoh.Locality.REMOTE)
        for r in robots
    ]  # the robots' beacons, never its own
    sent, forbidden, per_attack, started = 0, 0, Counter(), time.monotonic()
    index = {}  # tick -> frames sent in it
    deadline = time.monotonic() + BEACON_WAIT_S
    while heard.beacons == 0 and time.monotonic() < deadline and stopping.name is None:
        time.sleep(LOOK_S)
    report = {"beacons_heard_first": heard.beacons > 0}
    replies = {}  # the stranger's and the member's queries, asked beside the campaign
    asking = threading.Thread(
        target=lambda: replies.update(
            stranger=stranger.attack(robots), member=_forbidden_queries(session, keys, robots)
        )
    )
    asking.start()
    t0, first_tick = time.monotonic(), heard.now()[1]
    ticks, deadline = max(1.0, args.until_tick - first_tick), t0 + IDLE_LIMIT_S

    def over() -> bool:
        return stopping.name is not None or time.monotonic() > deadline

    for shot in shots(campaign, args.messages):
        # the campaign spreads evenly from the first tick heard up to --until-tick
        while not over():
            epoch, tick, tick_now = heard.now()
            if sent < args.messages * (tick_now - first_tick) / ticks:
                break
            time.sleep(PACE_S)
        if over():
            break
        payload = shot.payload
        if shot.tick_ahead is not None:
            at = min(tick + shot.tick_ahead, SEQ_BOMB)
            k = index[at] = index.get(at, -1) + 1
            payload = codec.encode(RadioFrame(args.name, at, min(k, 1_000_000), payload, epoch))
            if len(index) > 1024:
                index.clear()
        session.put(shot.key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        sent += 1
        forbidden += shot.forbidden
        per_attack[shot.attack] += 1
    asking.join()
    report.update(
        messages_sent=sent,
        forbidden_sent=forbidden,
        per_attack=dict(sorted(per_attack.items())),
        attack_wall_s=time.monotonic() - t0,
        forbidden_query_replies=replies.get("member"),
        stranger_query_replies=replies.get("stranger"),
        stranger_puts=STRANGER_PUTS,
        beacons_heard=heard.beacons,
        wall_s=time.monotonic() - started,
    )
    args.out.write_text(json.dumps(report, indent=1))
    idle_until = time.monotonic() + IDLE_LIMIT_S  # the stranger listens until the bench stops this process
    while stopping.name is None and time.monotonic() < idle_until:
        time.sleep(LOOK_S)
    report.update(stranger_received=stranger.received, stranger_peers=stranger.peers())
    args.out.write_text(json.dumps(report, indent=1))
    for sub in beacons:
        sub.undeclare()
    session.close()
    stranger.close()
    return report


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m orchestrator.bench.hostile_attacker", description=__doc__)
    p.add_argument("--fleet", type=Path, required=True, help="the fleet directory")
    p.add_argument("--name", required=True, help="the roster robot whose certificate it holds")
    p.add_argument("--run", required=True, help="the run id")
    p.add_argument("--connect", required=True, help="the run's hub endpoint (tls/...)")
    p.add_argument("--robots", required=True, help="the run's robots, comma-separated")
    p.add_argument("--messages", type=int, required=True, help="puts of the campaign")
    p.add_argument("--seed", type=int, required=True, help="the campaign's seed")
    p.add_argument("--until-tick", type=float, required=True, help="the tick the campaign ends by")
    p.add_argument("--out", type=Path, required=True, help="where the JSON of what it did goes")
    args = p.parse_args(argv)
    dump_stacks_on_request()
    run(args, StopSignal().install())
    return 0


if __name__ == "__main__":
    sys.exit(main())
