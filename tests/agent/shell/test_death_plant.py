"""The planted death of chaos testing: which sent message arms it, and in which start."""

import hashlib

import pytest

from agent.shell.death_plant import DeathPlantParams, plant_for, plant_says, plant_sent
from protocol.lifetime import new_incarnation
from protocol.params import ParamsError
from protocol.peer import Chunk, Evidence, MergeVerdict

DIGEST = hashlib.sha256(b"bundle").digest()
FIRST, SECOND = new_incarnation(1, 7), new_incarnation(2, 7)


def _chunk(transfer_id, index, count, kind="exchange"):
    return Chunk("r2", "r1", transfer_id, kind, index, count, count * 10, DIGEST, 0, b"x" * 10)


def _verdict():
    return MergeVerdict(
        "r2", "r1", 9, True, "ok", Evidence(0.99, 0.4, 10, "clustered"), 1.0, "0123456789abcdef"
    )


def _feed(plant, msgs):
    armed_at = None
    for k, msg in enumerate(msgs):
        plant = plant_sent(plant, msg)
        if plant.armed and armed_at is None:
            armed_at = k
    return plant, armed_at


def test_a_transfer_plant_arms_after_its_chunks_of_the_first_big_enough_bundle():
    plant = plant_for(DeathPlantParams(robot="r2", at="transfer", after_chunks=2), "r2", FIRST)
    msgs = [
        _chunk(1, 0, 4, kind="probe"),  # a scan probe is no map bundle
        _chunk(2, 0, 2),  # a bundle of no more chunks than after_chunks: sent whole
        _chunk(2, 1, 2),
        _chunk(3, 0, 4),
        _chunk(2, 1, 2),  # another transfer's chunk does not count
        _chunk(3, 1, 4),
        _chunk(3, 2, 4),
    ]
    plant, armed_at = _feed(plant, msgs)
    assert armed_at == 5 and plant.transfer_id == 3 and plant.chunks_sent == 2
    assert "2 chunks sent of the 4 of a map bundle to r1" in plant_says(plant)


def test_a_negotiation_plant_arms_on_the_first_verdict():
    plant = plant_for(DeathPlantParams(robot="r2", at="negotiation"), "r2", FIRST)
    plant, armed_at = _feed(plant, [_chunk(3, 0, 4), _chunk(3, 1, 4), _chunk(3, 2, 4), _verdict()])
    assert armed_at == 3 and "a verdict to r1" in plant_says(plant)


@pytest.mark.parametrize(
    ("params", "robot", "incarnation"),
    [
        (DeathPlantParams(), "r2", FIRST),  # nobody is planted by default
        (DeathPlantParams(robot="r2", at="negotiation"), "r3", FIRST),  # another robot
        (DeathPlantParams(robot="r2", at="negotiation"), "r2", SECOND),  # a later start lives
    ],
)
def test_a_plant_for_another_robot_or_a_later_start_never_arms(params, robot, incarnation):
    plant, armed_at = _feed(
        plant_for(params, robot, incarnation), [_verdict(), *(_chunk(3, k, 4) for k in range(4))]
    )
    assert armed_at is None and not plant.active


def test_a_plant_names_its_moment():
    with pytest.raises(ParamsError, match="at"):
        DeathPlantParams(robot="r2", at="lunch")
    with pytest.raises(ParamsError, match="after_chunks"):
        DeathPlantParams(robot="r2", after_chunks=0)
