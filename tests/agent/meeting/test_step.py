"""A step's working copy: it changes its drafts, never the state it came from, and freezes
back into the state's own types."""

from __future__ import annotations

import pytest

from agent.core.meeting.contacts import Contacts
from agent.core.meeting.coordinator import MeetingParams, MeetingState, meeting_init
from agent.core.meeting.step import Draft, MergeEvent, Step


def test_a_step_changes_its_drafts_and_never_the_state_it_came_from():
    state = meeting_init("r1", MeetingParams(), 0)
    state = MeetingState(**{**vars(state), "contacts": Contacts(heard_at={"r2": 1.0})})
    step = Step(state, 2.0, None, MeetingParams())
    assert isinstance(step.contacts, Draft) and step.contacts.heard_at == {"r2": 1.0}
    step.contacts.heard_at["r3"] = 2.0
    step.exchanges.data_exchanges += 1
    step.bad_messages += 1
    step.event("exchange", "r3", reason="data exchange 1")
    assert state.contacts.heard_at == {"r2": 1.0}  # the input is untouched
    assert state.data_exchanges == 0 and state.bad_messages == 0
    after = step.frozen()
    assert type(after) is MeetingState and type(after.contacts) is Contacts
    assert after.contacts.heard_at == {"r2": 1.0, "r3": 2.0}
    assert after.data_exchanges == 1 and after.bad_messages == 1
    assert after.cluster is state.cluster and after.negotiator is state.negotiator
    assert step.events == [
        MergeEvent(kind="exchange", peer="r3", T_a_b=None, omega=0.0, reason="data exchange 1", stamp=2.0)
    ]


def test_an_untouched_step_freezes_to_an_equal_state_and_events_are_checked():
    state = meeting_init("r1", MeetingParams(), 7)
    again = Step(state, 0.0, None, MeetingParams()).frozen()
    for name in ("me", "cluster", "outbound", "inbound", "negotiator", "bad_messages"):
        assert getattr(again, name) == getattr(state, name)
    for name in ("contacts", "exchanges", "sharing", "jobs"):
        assert vars(getattr(again, name)) == vars(getattr(state, name))
        assert getattr(again, name) is not getattr(state, name)
    with pytest.raises(ValueError, match="MergeEvent.kind"):
        MergeEvent(kind="hello", peer="r2", T_a_b=None, omega=0.0, reason="", stamp=0.0)
