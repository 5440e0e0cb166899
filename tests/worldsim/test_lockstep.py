"""Whom a lockstep world waits for: a silent agent is excused after the tick limit and waited
for again once it answers."""

from worldsim.lockstep import LockstepSet, lockstep_decision

LIMIT_S = 20.0


def test_the_tick_waits_for_every_alive_agent_until_the_limit():
    answered = {"r1": 5, "r2": 4}
    done, ls, excused = lockstep_decision(LockstepSet(), answered, 5, LIMIT_S - 0.1, LIMIT_S)
    assert not done and excused == [] and dict(ls.excused) == {}
    done, ls, _ = lockstep_decision(LockstepSet(), {"r1": 5, "r2": 5}, 5, 0.0, LIMIT_S)
    assert done


def test_no_agent_alive_waits_however_long():
    done, _, excused = lockstep_decision(LockstepSet(), {}, 5, 10 * LIMIT_S, LIMIT_S)
    assert not done and excused == []


def test_a_silent_agent_is_excused_at_the_limit_and_not_waited_for_after():
    answered = {"r1": 5, "r2": 4, "r3": 3}
    done, ls, excused = lockstep_decision(LockstepSet(), answered, 5, LIMIT_S, LIMIT_S)
    assert done and excused == ["r2", "r3"]
    assert dict(ls.excused) == {"r2": 4, "r3": 3}
    # the next tick: r1 answers it, the excused ones are not waited for
    done, ls, excused = lockstep_decision(ls, {"r1": 6, "r2": 4, "r3": 3}, 6, 0.0, LIMIT_S)
    assert done and excused == []
    # every alive agent excused: the world goes on by itself
    done, _, _ = lockstep_decision(ls, {"r2": 4, "r3": 3}, 7, 0.0, LIMIT_S)
    assert done


def test_an_excused_agent_that_answers_a_later_tick_is_waited_for_again():
    ls = LockstepSet().excuse(["r2"], {"r2": 4})
    same, back = ls.readmit({"r1": 9, "r2": 4}, alive={"r1", "r2"})
    assert back == [] and dict(same.excused) == {"r2": 4}
    ls, back = ls.readmit({"r1": 9, "r2": 8}, alive={"r1", "r2"})
    assert back == ["r2"] and dict(ls.excused) == {}
    assert ls.waiting({"r1": 9, "r2": 8}, 9) == ["r2"]


def test_an_excused_agent_that_goes_away_is_forgotten():
    ls = LockstepSet().excuse(["r2"], {"r2": 4})
    ls, back = ls.readmit({"r1": 9}, alive={"r1"})
    assert back == [] and dict(ls.excused) == {}
