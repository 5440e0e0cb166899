"""The agent's merge-job worker: jobs run off the loop's thread, in order, results are
handed over once finished, and a job that raises is raised by the loop."""

import threading
import time

import pytest

from agent.shell.node import JobWorker

WAIT_S = 5.0


def _take_all(worker: JobWorker, count: int) -> list:
    done, deadline = [], time.monotonic() + WAIT_S
    while len(done) < count and time.monotonic() < deadline:
        done += worker.take()
        time.sleep(0.005)
    return done


def test_jobs_run_on_another_thread_in_order_and_are_handed_over_once():
    threads = []

    def run(job):
        threads.append(threading.get_ident())
        return job * 10

    worker = JobWorker(run, close_wait_s=2.0)
    try:
        worker.submit([1, 2])
        worker.submit([3])
        assert _take_all(worker, 3) == [(1, 10), (2, 20), (3, 30)]
        assert worker.take() == []
        assert set(threads) == {threads[0]} and threads[0] != threading.get_ident()
    finally:
        worker.close()


def test_take_does_not_wait_for_a_running_job():
    release = threading.Event()
    worker = JobWorker(lambda job: release.wait(WAIT_S) and job, close_wait_s=2.0)
    try:
        worker.submit(["slow"])
        assert worker.take() == []
        release.set()
        assert _take_all(worker, 1) == [("slow", "slow")]
    finally:
        worker.close()


def test_a_job_that_raises_is_raised_by_take_and_later_jobs_still_run():
    def run(job):
        if job == "bad":
            raise RuntimeError("search failed")
        return job

    worker = JobWorker(run, close_wait_s=2.0)
    try:
        worker.submit(["bad", "good"])
        deadline = time.monotonic() + WAIT_S
        with pytest.raises(RuntimeError, match="search failed"):
            while time.monotonic() < deadline:
                worker.take()
                time.sleep(0.005)
        assert _take_all(worker, 1) == [("good", "good")]
    finally:
        worker.close()
