"""Append-only log: versions stay as they were, rows come back in order across chunks."""

from __future__ import annotations

import numpy as np
import pytest

from agent.core.slam.appendlog import CHUNK_ROWS, AppendLog


def test_rows_come_back_in_order_across_chunks_and_old_versions_do_not_change():
    log = AppendLog(2)
    versions = []
    for k in range(2 * CHUNK_ROWS + 7):
        versions.append(log)
        log = log.appended([k, -k])
    assert len(log) == 2 * CHUNK_ROWS + 7
    np.testing.assert_array_equal(log.array(), np.column_stack([np.arange(len(log)), -np.arange(len(log))]))
    for k in (0, 1, CHUNK_ROWS, CHUNK_ROWS + 1, 2 * CHUNK_ROWS + 6):
        assert len(versions[k]) == k
        np.testing.assert_array_equal(versions[k].array()[:, 0], np.arange(k))
    # A branch from an old version leaves the other branch alone.
    branch = versions[CHUNK_ROWS + 1].appended([99, 99])
    assert branch.array()[-1, 0] == 99 and log.array()[CHUNK_ROWS + 1, 0] == CHUNK_ROWS + 1


def test_an_empty_log_and_a_bad_row():
    assert AppendLog(3).array().shape == (0, 3)
    with pytest.raises(ValueError, match="3 values"):
        AppendLog(3).appended([1.0, 2.0])
