"""An empty token is no token: blank tokens refuse to start, the token file is written
atomically (a full disk leaves no empty file behind), owner-only; the start line names
the configured device."""

from __future__ import annotations

import os
import resource
import signal
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from app.server import device_description
from app.settings import Settings, TokenError, load_or_create_token
from controller.core.config import REPO_ROOT, load_config


def _serve(data_dir: Path, env_token: str | None) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "HIPEXO_TOKEN"}
    if env_token is not None:
        env["HIPEXO_TOKEN"] = env_token
    return subprocess.run(
        [sys.executable, "-m", "app.cli", "serve", "--data-dir", str(data_dir)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO_ROOT,
    )


@pytest.mark.parametrize("blank", ["", " ", "\t\n"])
def test_blank_hipexo_token_refuses_to_start(tmp_path: Path, blank: str) -> None:
    done = _serve(tmp_path / "data", blank)
    assert done.returncode == 2, done.stderr
    assert "HIPEXO_TOKEN is set but blank" in done.stderr
    assert "Traceback" not in done.stderr and "API:" not in done.stdout


@pytest.mark.parametrize("weak", ["a", "0123456" * 5])  # short; long but 7 distinct
def test_a_weak_hipexo_token_refuses_to_start_with_a_sentence(tmp_path: Path, weak: str) -> None:
    done = _serve(tmp_path / "data", weak)
    assert done.returncode == 2, done.stderr
    assert "the token in HIPEXO_TOKEN is too weak" in done.stderr
    assert "at least 32 characters" in done.stderr
    assert "Traceback" not in done.stderr and "API:" not in done.stdout


def test_a_weak_token_file_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HIPEXO_TOKEN", raising=False)
    (tmp_path / "hipexo.token").write_text("hunter2\n")
    with pytest.raises(TokenError, match="hipexo.token is too weak"):
        load_or_create_token(tmp_path)


def test_empty_token_file_refuses_to_start(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    (data / "hipexo.token").write_text("  \n")
    done = _serve(data, None)
    assert done.returncode == 2, done.stderr
    assert f"the token file {data / 'hipexo.token'} is empty" in done.stderr
    assert "Traceback" not in done.stderr
    with pytest.raises(TokenError):
        Settings(data_dir=data, database_url="sqlite://", token=" ", config=load_config())


def _create_under_fsize_limit(data: Path, limit: int) -> subprocess.CompletedProcess[str]:
    """load_or_create_token in a process that can write at most ``limit`` bytes per file
    (a full disk, as far as the token file sees it)."""

    def limit_writes() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write fails (EFBIG) instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    env = {k: v for k, v in os.environ.items() if k != "HIPEXO_TOKEN"}
    code = (
        "import sys; from pathlib import Path; from app.settings import load_or_create_token\n"
        "try:\n    print(load_or_create_token(Path(sys.argv[1])))\n"
        "except Exception as e:\n    print(type(e).__name__, e, file=sys.stderr); sys.exit(2)\n"
    )
    return subprocess.run(
        [sys.executable, "-c", code, str(data)],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO_ROOT,
        preexec_fn=limit_writes,
    )


def test_token_file_is_atomic_and_owner_only(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    failed = _create_under_fsize_limit(data, 10)  # a token is 43 characters
    assert failed.returncode == 2
    assert "TokenError cannot write the access token file" in failed.stderr
    assert list(data.iterdir()) == []  # no empty token file, no temporary file
    made = _create_under_fsize_limit(data, 1 << 20)
    assert made.returncode == 0, made.stderr
    token = made.stdout.strip()
    path = data / "hipexo.token"
    assert len(token) >= 40 and path.read_text() == token + "\n"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert [p.name for p in data.iterdir()] == ["hipexo.token"]
    assert _create_under_fsize_limit(data, 1 << 20).stdout.strip() == token  # read back


def test_env_token_wins_and_is_stripped(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HIPEXO_TOKEN", "  from-env-token-0123456789-abcdefgh  ")
    assert load_or_create_token(tmp_path) == "from-env-token-0123456789-abcdefgh"
    assert not (tmp_path / "hipexo.token").exists()


def test_start_line_names_the_configured_device() -> None:
    lab = device_description(
        Settings(
            data_dir=REPO_ROOT,
            database_url="sqlite://",
            token="t",
            config=load_config(str(REPO_ROOT / "configs" / "lab.toml")),
        )
    )
    assert lab == "CAN exoskeleton: socketcand channel can0 (host 127.0.0.1, port 29536)"
    assert "simulated" not in lab
    sim = device_description(
        Settings(data_dir=REPO_ROOT, database_url="sqlite://", token="t", config=load_config())
    )
    assert sim == "simulated exoskeleton"
