"""The pieces of one server per data dir and bus, its descriptors, its local E-STOP and its
log under a flood (issue 27); the real server is in tests/app/test_service.py."""

from __future__ import annotations

import logging
import os
import re
import resource
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.instance import (
    CONTROL_SOCKET,
    ControlSocket,
    InUse,
    NoServer,
    bus_lock_path,
    hold_bus,
    hold_data_dir,
    send_estop,
)
from app.serving import RepeatFilter
from controller.core.config import CanConfig
from controller.core.locks import ExclusiveLock, LockHeld, lock_for_writing, writer_pid

HOLD = """
import sys, time
from pathlib import Path
from app.instance import hold_data_dir
lock = hold_data_dir(Path(sys.argv[1]), "a test holder", "x")
print("held", flush=True)
time.sleep(60)
"""


def test_the_data_dir_lock_names_its_holder_and_frees_when_it_dies(tmp_path: Path) -> None:
    data = tmp_path / "data"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(data)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(InUse) as err:
            hold_data_dir(data, "hipexo serve", "this server does not start")
        msg = str(err.value)
        assert f"in use by a test holder (pid {holder.pid})" in msg
        assert "this server does not start" in msg and "--data-dir" in msg
    finally:
        holder.kill()  # SIGKILL: the kernel lets go of the lock, nothing stale is left
        holder.wait(10)
    with hold_data_dir(data, "the next server", "x") as lock:
        assert lock.held
        assert (data / "hipexo.lock").read_text() == f"{os.getpid()} the next server\n"


def test_a_lock_taken_twice_in_one_process_is_refused_too(tmp_path: Path) -> None:
    path = tmp_path / "x.lock"
    with ExclusiveLock(path, "first"):
        with pytest.raises(LockHeld) as err:
            ExclusiveLock(path, "second")
        assert err.value.pid == os.getpid() and err.value.holder == "first"
    ExclusiveLock(path, "third").release()


def test_the_bus_lock_is_per_interface_channel_and_socketcand_address(tmp_path: Path) -> None:
    a = CanConfig("socketcand", "can0", options={"host": "127.0.0.1", "port": 29536})
    b = CanConfig("socketcand", "can0", options={"host": "127.0.0.1", "port": 29537})
    assert bus_lock_path(CanConfig("virtual", "x"), tmp_path) is None  # in-process only
    assert (
        bus_lock_path(a, tmp_path) == tmp_path / "hipexo-can-socketcand-can0-127.0.0.1-29536.lock"
    )
    held = hold_bus(a, "server A", tmp_path)
    try:
        with pytest.raises(InUse) as err:
            hold_bus(a, "server B", tmp_path)
        assert f"driven by server A (pid {os.getpid()})" in str(err.value)
        other = hold_bus(b, "server C", tmp_path)  # another device: its own lock
        assert other is not None
        other.release()
    finally:
        assert held is not None
        held.release()
    # A lock folder that cannot be written falls back to the temporary folder.
    assert bus_lock_path(a, tmp_path / "missing").parent != tmp_path / "missing"


def test_a_file_being_written_names_its_writer_to_other_processes(tmp_path: Path) -> None:
    part = tmp_path / "t.mcap.part"
    code = (
        "import sys, time\nfrom controller.core.locks import lock_for_writing\n"
        "f = open(sys.argv[1], 'xb'); print(lock_for_writing(f.fileno()), flush=True)\n"
        "time.sleep(60)\n"
    )
    writer = subprocess.Popen([sys.executable, "-c", code, str(part)], stdout=subprocess.PIPE)
    try:
        assert writer.stdout is not None and writer.stdout.readline().strip() == b"True"
        assert writer_pid(part) == writer.pid
    finally:
        writer.kill()
        writer.wait(10)
    assert writer_pid(part) is None  # the writer is gone: free to recover
    with part.open("r+b") as f:
        assert lock_for_writing(f.fileno())
        assert writer_pid(part) is None  # our own lock is no other process's


def test_the_descriptor_limit_is_raised_to_the_hard_limit() -> None:
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard <= 256:
        pytest.skip(f"hard descriptor limit {hard}: nothing to raise to")
    code = (
        "import resource\nfrom app.instance import raise_descriptor_limit\n"
        "print(raise_descriptor_limit()); print(resource.getrlimit(resource.RLIMIT_NOFILE)[0])"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_NOFILE, (256, hard)),
    ).stdout.splitlines()
    assert out[0].startswith("descriptor limit raised from 256 to ")
    assert int(out[1]) == (hard if hard != resource.RLIM_INFINITY else 1 << 20)


@pytest.mark.parametrize("deep", [False, True], ids=["short", "over-the-AF_UNIX-limit"])
def test_the_control_socket_latches_at_once_and_is_the_owners_only(
    tmp_path: Path, deep: bool
) -> None:
    if deep:  # a socket address holds 107 bytes; a data dir may be deeper than that
        tmp_path = tmp_path / ("d" * 120)
        tmp_path.mkdir()
    pressed: list[str] = []

    def estop(who: str) -> int | None:
        pressed.append(who)
        return 7

    control = ControlSocket(tmp_path, estop)
    try:
        assert (tmp_path / CONTROL_SOCKET).stat().st_mode & 0o777 == 0o600
        reply, took_ms = send_estop(tmp_path)
        assert reply == {"ok": True, "latched": True, "trial": 7}
        assert pressed == [f"pid {os.getpid()}"]
        assert took_ms < 2000  # measured: a few ms; generous on a loaded machine
    finally:
        control.close()
    assert not (tmp_path / CONTROL_SOCKET).exists()
    with pytest.raises(NoServer, match="no hipexo server runs on"):
        send_estop(tmp_path, timeout_s=0.5)


def test_hipexo_estop_without_a_server_says_so(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "app.cli", "estop", "--data-dir", str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2
    assert "no hipexo server runs on" in r.stderr and "the E-STOP was not pressed" in r.stderr
    assert "Traceback" not in r.stderr


def _emfile(fd: int) -> logging.LogRecord:
    try:
        raise OSError(24, "Too many open files")
    except OSError:
        info = sys.exc_info()
    return logging.LogRecord(
        "asyncio", logging.ERROR, __file__, 1, f"accept failed fd={fd}", None, info
    )


def test_the_same_error_is_logged_once_per_interval_with_a_count() -> None:
    """Before: 169,973 lines of ``OSError: [Errno 24]`` in 40 s."""
    rate = RepeatFilter(interval_s=0.2)
    passed = [r for r in (_emfile(fd) for fd in range(10_000)) if rate.filter(r)]
    assert 1 <= len(passed) <= 11  # one, then one per interval while the burst lasts
    time.sleep(0.25)
    last = _emfile(10_000)
    assert rate.filter(last)
    passed.append(last)
    counts = [int(m[1]) for r in passed if (m := re.search(r"\((\d+) more like this", r.msg))]
    assert sum(counts) + len(passed) == 10_001  # every one left out is counted
    # Another error is not held back by the first one; info lines are never held back.
    other = logging.LogRecord("hipexo", logging.ERROR, __file__, 1, "another", None, None)
    info = logging.LogRecord("asyncio", logging.INFO, __file__, 1, "accept failed", None, None)
    assert rate.filter(other) and all(rate.filter(info) for _ in range(3))
