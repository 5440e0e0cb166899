"""Chaos testing: an agent that SIGKILLs itself at a moment no outside kill can pick, in the
middle of a map transfer or of a negotiation (``bench chaos`` kill-mid-transfer and
kill-mid-negotiation). The plant is armed by the message it names; nothing the agent would send
after that message leaves it, and the process dies when the next tick's scan comes in, before
it answers that tick. In lockstep the world sends that scan only once it has the answer to the
tick the message went out with, so the message has left the process and a seed gives the same
run: the same as a SIGKILL right after the message.
"""

from __future__ import annotations

from dataclasses import dataclass

from agent.core.meeting.exchange import EXCHANGE_KIND
from protocol.lifetime import INCARNATION_LOW_BITS
from protocol.params import Params, at_least, one_of
from protocol.peer import Chunk, MergeVerdict

MOMENTS = ("transfer", "negotiation")


@dataclass(frozen=True)
class DeathPlantParams(Params):
    """Robot ``robot`` dies in its first start (generation 1, as the orchestrator counts its
    starts): at "transfer", once it has sent ``after_chunks`` chunks of its first map bundle
    that has more chunks than that (the peer holds part of it); at "negotiation", once it has
    sent its first merge verdict (its peer may commit to a start that is gone)."""

    robot: str = ""  # "" (the default): nobody dies
    at: str = one_of("transfer", MOMENTS)
    after_chunks: int = at_least(2, 1)


@dataclass(frozen=True)
class DeathPlant:
    """What the plant has seen of the agent's sent messages: chunks of the bundle it counts
    (its transfer id, None until the first big enough bundle) and whether it is armed."""

    params: DeathPlantParams
    active: bool
    transfer_id: int | None = None
    chunks_sent: int = 0
    armed: bool = False
    what: str = ""  # what it saw go out, once armed


def plant_says(plant: DeathPlant) -> str:
    return f"planted death ({plant.params.at}, agent.node.death_plant) after {plant.what}: SIGKILL"


def plant_for(params: DeathPlantParams, robot: str, incarnation: int) -> DeathPlant:
    return DeathPlant(params, params.robot == robot and incarnation >> INCARNATION_LOW_BITS == 1)


def plant_sent(plant: DeathPlant, msg) -> DeathPlant:
    """The plant after the agent sent ``msg``."""
    if not plant.active or plant.armed:
        return plant
    p = plant.params
    if p.at == "negotiation":
        verdict = isinstance(msg, MergeVerdict)
        return DeathPlant(p, True, armed=verdict, what=f"a verdict to {msg.addressee}" if verdict else "")
    if not isinstance(msg, Chunk) or msg.kind != EXCHANGE_KIND:
        return plant
    if plant.transfer_id is None and msg.count > p.after_chunks:
        plant = DeathPlant(p, True, msg.transfer_id)
    if msg.transfer_id != plant.transfer_id:
        return plant
    sent = plant.chunks_sent + 1
    what = f"{sent} chunks sent of the {msg.count} of a map bundle to {msg.addressee}"
    return DeathPlant(p, True, plant.transfer_id, sent, sent >= p.after_chunks, what)
