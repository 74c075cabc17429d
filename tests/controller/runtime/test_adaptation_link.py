"""The adaptation link: jobs and head updates straight between the controller and the
adaptation process, over the controller's own socket - a replaced or dying adaptation
process never blocks the loop's side, and an earlier trial's update is never applied."""

from __future__ import annotations

import contextlib
import os
import queue
import struct
import tempfile
import time
from multiprocessing.connection import Client
from pathlib import Path

import numpy as np
import pytest

from controller.core.messages import AdaptationJob, HeadUpdate, UpdateStages
from controller.runtime.adaptation_link import AdaptationLink, ControllerLink

KEY = b"test-link"


def _job(trial_id: int = 1) -> AdaptationJob:
    return AdaptationJob(0, 10, time.monotonic(), np.zeros((5, 2)), (0, 2, 4), trial_id=trial_id)


def _update(trial_id: int = 1) -> HeadUpdate:
    stages = UpdateStages(0.1, time.monotonic(), time.monotonic(), 0.1, 0.1, 0.1, time.monotonic())
    return HeadUpdate(
        0, np.ones((2, 3)), np.zeros(2), 10, time.monotonic(), True, 1.0, 0, None,
        (0.0, 0.0, 0.0), (), 0.0, stages=stages, trial_id=trial_id,
    )  # fmt: skip


def _wait(cond: object, timeout_s: float = 20.0) -> None:
    end = time.monotonic() + timeout_s
    while not cond():  # type: ignore[operator]
        assert time.monotonic() < end, "condition not met in time"
        time.sleep(0.01)


def _get(link: AdaptationLink, timeout_s: float = 20.0) -> object:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            return link.get(timeout=0.1)
        except queue.Empty:
            continue
    raise AssertionError("no job came")


@pytest.fixture
def address() -> str:
    with tempfile.TemporaryDirectory(prefix="hipexo-test-link-") as d:
        yield str(Path(d) / "c.sock")


def _connect(ctl: ControllerLink, address: str) -> AdaptationLink:
    """An adaptation end, connected: its first get connects, the controller then knows it."""
    ad = AdaptationLink(address, authkey=KEY)
    with pytest.raises(queue.Empty):
        ad.get(timeout=0.05)
    _wait(lambda: ctl.connected)
    return ad


def test_jobs_and_updates_go_straight_through_with_their_stamps(address: str) -> None:
    ctl = ControllerLink(address, authkey=KEY)
    try:
        ad = _connect(ctl, address)
        ctl.jobs.put_nowait(_job())
        got = _get(ad)
        assert isinstance(got, AdaptationJob) and np.isfinite(got.t_link_s)
        assert got.t_link_s >= got.t_trigger_s
        ad.put(_update())
        res = ctl.results.get(timeout=20)
        assert res.stages is not None and np.isfinite(res.stages.result_link_s)
    finally:
        ctl.close()


def test_a_replacement_connects_and_the_old_connection_is_hung_up(address: str) -> None:
    ctl = ControllerLink(address, authkey=KEY)
    try:
        old = _connect(ctl, address)
        new = AdaptationLink(address, authkey=KEY)
        with pytest.raises(queue.Empty):
            new.get(timeout=0.05)
        # The old one sees its connection end (and would connect again later).
        _wait(lambda: _ended(old))
        ctl.jobs.put_nowait(_job())
        assert isinstance(_get(new), AdaptationJob)
    finally:
        ctl.close()


def _ended(link: AdaptationLink) -> bool:
    with contextlib.suppress(queue.Empty):
        link.get(timeout=0.01)
    return link.conn is None


def test_a_sender_dying_mid_message_never_blocks_the_loops_side(address: str) -> None:
    ctl = ControllerLink(address, authkey=KEY)
    try:
        raw = Client(address, family="AF_UNIX", authkey=KEY)
        _wait(lambda: ctl.connected)
        # A frame announcing 1000 bytes, 3 of them sent, then the process is gone.
        os.write(raw.fileno(), struct.pack("!i", 1000) + b"abc")
        raw.close()
        _wait(lambda: not ctl.connected)
        assert ctl.results.empty()
        _connect(ctl, address).put(_update())  # the replacement delivers
        assert isinstance(ctl.results.get(timeout=20), HeadUpdate)
    finally:
        ctl.close()


def test_jobs_without_an_adaptation_process_are_dropped_not_queued(address: str) -> None:
    ctl = ControllerLink(address, authkey=KEY)
    try:
        for _ in range(3):
            ctl.jobs.put_nowait(_job())
        _wait(lambda: ctl.unsent == 3)
    finally:
        ctl.close()
