"""Every knob of an agent process, in one tree (the ``agent`` section of a params file): the
robot's SLAM and exploration, the meeting protocol, the radio gate, and the process's own
timing. The run it belongs to (seed, pacing, snapshot interval) is ``protocol.run``'s."""

from __future__ import annotations

from dataclasses import dataclass

from agent.core.meeting.params import MeetingParams
from agent.core.meeting.radio_gate import RadioParams
from agent.core.robot import RobotParams
from agent.shell.death_plant import DeathPlantParams
from protocol.params import Params, at_least, nested, positive


@dataclass(frozen=True)
class NodeParams(Params):
    """The agent process's own (``agent.shell.node``), in wall seconds."""

    peer_detector: bool = True  # this robot has a peer detector: a tick waits for its detections
    peer_wait_s: float = positive(0.5)  # longest wait for a tick's peer detections once its scan is here
    # the same in lockstep, where the world waits for us anyway: long enough for any load, so a
    # seed gives the same run; bounded, and said when it expires
    lockstep_wait_s: float = positive(60.0)
    kept_ticks: int = at_least(32, 1)  # peer detections and link rows kept, for the most recent ticks
    # a world's tick is taken only this many ticks after the last one at most (a new world,
    # with a new epoch, starts again): 2.8 h at 10 Hz
    seq_window_ticks: int = at_least(100_000, 1)
    foreign_frames_kept: int = at_least(4096, 0)  # radio frames kept of a world not heard yet
    # peer detections, link rows and radio frames are kept for a tick at most this many after
    # the last one taken (60 s at 10 Hz: as far as a world or a peer runs ahead of a slow agent)
    future_ticks: int = at_least(600, 1)
    # bytes of peer detections, link rows and radio frames waiting for the loop, at most:
    # four payloads of the largest size the codec decodes, ~500 ticks of a busy radio
    inbox_bytes: int = at_least(64 * 1024 * 1024, 1)
    job_close_wait_s: float = positive(2.0)  # at exit, how long a merge job still running is waited for
    # a map this large is published every snapshot interval; a larger one proportionally less
    # often (a snapshot costs ~25 ns per cell)
    snapshot_cells: int = at_least(4_000_000, 1)
    # stop once the world has been gone this long while no orchestrator is present (a run's
    # orchestrator decides itself; inf: wait for a world forever)
    world_lost_exit_s: float = positive(4.0)
    death_plant: DeathPlantParams = nested(DeathPlantParams)  # chaos testing: a planted self-kill


@dataclass(frozen=True)
class AgentParams(Params):
    robot: RobotParams = nested(RobotParams)
    meeting: MeetingParams = nested(MeetingParams)
    radio: RadioParams = nested(RadioParams)
    node: NodeParams = nested(NodeParams)
