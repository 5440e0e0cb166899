"""Lifelines: a process followed by its liveliness token is lost only after having been seen
and then gone for the whole limit."""

import os

from protocol.lifetime import Lifeline, ParentWatch


def test_a_process_never_seen_is_not_lost():
    line = Lifeline("world", 4.0)
    assert not line.present and not line.lost(1e9)


def test_lost_once_gone_for_the_limit_and_found_again_when_back():
    line = Lifeline("world", 4.0)
    line.on_change(True, 10.0)
    assert line.present and not line.lost(100.0)
    line.on_change(False, 20.0)
    assert not line.present
    assert not line.lost(23.9)
    assert line.lost(24.0)
    line.on_change(True, 25.0)  # a restarted world
    assert not line.lost(100.0)


def test_the_parent_of_a_live_process_is_not_gone():
    watch = ParentWatch()
    assert watch.parent_pid == os.getppid() and not watch.gone()
