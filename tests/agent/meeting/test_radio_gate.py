"""Radio gate: link-row lookup, staleness, seeded per-packet loss, passthrough."""

from __future__ import annotations

import numpy as np
import pytest

from agent.core.meeting.radio_gate import RadioGate, RadioParams
from protocol.messages import LinkEntry, LinkRow

GATE = RadioGate(RadioParams(max_row_age_s=1.0))


def row(stamp: float, **loss_by_peer: float) -> LinkRow:
    links = tuple(LinkEntry(peer=p, distance_m=3.0, walls=0, loss=v) for p, v in loss_by_peer.items())
    return LinkRow(robot="r1", seq=int(stamp * 10), stamp=stamp, links=links)


def drop_fraction(gate: RadioGate, link_row, peer: str, now: float, seed: int, n: int) -> float:
    rng = np.random.default_rng(seed)
    return 1.0 - np.mean([gate.admits(link_row, peer, now, rng) for _ in range(n)])


def test_loss_probability_is_the_drop_rate():
    n = 20000
    fraction = drop_fraction(GATE, row(5.0, r2=0.3), "r2", 5.0, seed=7, n=n)
    sigma = np.sqrt(0.3 * 0.7 / n)
    assert abs(fraction - 0.3) < 4 * sigma


def test_decisions_are_deterministic_for_a_seed():
    link_row = row(5.0, r2=0.5, r3=0.2)

    def decisions(seed):
        rng = np.random.default_rng(seed)
        return [GATE.admits(link_row, peer, 5.0, rng) for peer in ("r2", "r3") * 200]

    assert decisions(3) == decisions(3)
    assert decisions(3) != decisions(4)


def test_out_of_range_and_clear_links():
    link_row = row(5.0, r2=1.0, r3=0.0)
    assert drop_fraction(GATE, link_row, "r2", 5.0, seed=1, n=2000) == 1.0
    assert drop_fraction(GATE, link_row, "r3", 5.0, seed=1, n=2000) == 0.0


def test_unlisted_peer_and_missing_row_are_dropped():
    rng = np.random.default_rng(0)
    assert not GATE.admits(row(5.0, r2=0.0), "r9", 5.0, rng)
    assert not GATE.admits(None, "r2", 5.0, rng)
    assert GATE.link_entry(row(5.0, r2=0.0), "r9", 5.0) is None


def test_stale_rows_count_as_no_link():
    link_row = row(10.0, r2=0.0)
    rng = np.random.default_rng(0)
    assert GATE.admits(link_row, "r2", 10.9, rng)
    assert GATE.admits(link_row, "r2", 11.0, rng)  # exactly max age: still fresh
    assert not GATE.admits(link_row, "r2", 11.01, rng)
    assert GATE.admits(link_row, "r2", 9.5, rng)  # a row newer than the clock is fresh
    assert not RadioGate(RadioParams(max_row_age_s=0.0)).admits(link_row, "r2", 10.1, rng)


def test_passthrough_hears_everything_and_draws_nothing():
    gate = RadioGate(RadioParams(passthrough=True))
    rng = np.random.default_rng(5)
    before = rng.bit_generator.state
    assert gate.admits(None, "r2", 0.0, rng)
    assert gate.admits(row(0.0, r2=1.0), "r2", 100.0, rng)
    assert gate.hears(None, rng)
    assert rng.bit_generator.state == before


@pytest.mark.parametrize("age", [-0.1, float("nan"), float("inf")])
def test_bad_params_are_rejected(age):
    with pytest.raises(ValueError, match="max_row_age_s"):
        RadioParams(max_row_age_s=age)
