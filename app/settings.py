"""Server settings: where data lives, which ports, the access token. No globals.

``Settings.from_args`` builds them from ``hipexo serve`` flags and the environment;
``create_app(settings)`` takes them explicitly, so each test gets its own data dir.
By default (``make run``) the data dir is the repository root: trial recordings in
``recordings/``, the database ``hipexo.db`` and the token ``hipexo.token`` beside it
(all git-ignored); ``--data-dir`` moves all of them together.

Clinical data is owner-only: a data dir created here is 0700, the recordings folder is
0700, and the database, token, recordings and exports are 0600 (``umask`` 0077 is set for
the server process, so files SQLite, the recorder or an export creates are too). A data
dir that already exists (the repository root by default) keeps its mode: only what
hipexo writes into it is restricted.
"""

from __future__ import annotations

import errno
import os
import secrets
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.core.config import REPO_ROOT, Config, ConfigError, load_config


@dataclass(frozen=True)
class Settings:
    data_dir: Path
    database_url: str
    token: str
    config: Config
    host: str = "127.0.0.1"
    api_port: int = 8000
    dashboard_port: int = 8080
    #: Largest JSON body the API accepts (bytes).
    max_body_bytes: int = 64 * 1024
    #: Start on a new, empty database although recordings of a lost one exist
    #: (``hipexo serve --new-database``; see :mod:`app.db.health`).
    new_database: bool = False

    def __post_init__(self) -> None:
        if not self.token.strip():
            raise TokenError("the access token is empty, and an empty token would let anyone in")

    @property
    def recordings_dir(self) -> Path:
        return self.data_dir / "recordings"

    @property
    def exports_dir(self) -> Path:
        """Visit exports (zip files), owner-only like the recordings."""
        return self.data_dir / "exports"

    @classmethod
    def build(
        cls,
        data_dir: Path | None = None,
        config_path: str | None = None,
        database_url: str | None = None,
        api_port: int = 8000,
        dashboard_port: int = 8080,
        host: str = "127.0.0.1",
        new_database: bool = False,
    ) -> Settings:
        data_dir = (data_dir or REPO_ROOT).resolve()
        prepare_data_dir(data_dir)
        url = database_url or os.environ.get("HIPEXO_DATABASE_URL")
        url = url or f"sqlite:///{data_dir / 'hipexo.db'}"
        secure_sqlite_file(url)
        return cls(
            data_dir=data_dir,
            database_url=url,
            token=load_or_create_token(data_dir),
            config=load_config(config_path),
            host=host,
            api_port=api_port,
            dashboard_port=dashboard_port,
            new_database=new_database,
        )


def torque_reference(settings: Settings) -> Callable[[str, float, NDArray[np.float64]], Any]:
    """The controller's assistance profiles as a reference torque (for tracking errors)."""
    return profiles_reference(settings.config)


def profiles_reference(cfg: Config) -> Callable[[str, float, NDArray[np.float64]], Any]:
    """:func:`torque_reference` of a configuration (``hipexo report`` has no Settings)."""
    from controller.control.torque import TorqueProfiles

    profiles = TorqueProfiles.load(
        cfg.resolve(cfg.paths.torque_profiles_dir), cfg.control.torque_limit_nm
    )
    return profiles.torque_nm


#: Modes of clinical data: folders and files only their owner can read.
DIR_MODE = 0o700
FILE_MODE = 0o600


def owner_only_umask() -> None:
    """Make every file and folder this process creates from now on owner-only."""
    os.umask(0o077)


def prepare_data_dir(data_dir: Path) -> None:
    """Create the data dir (0700 when new) and its recordings folder (always 0700)."""
    owner_only_umask()
    if not data_dir.exists():
        data_dir.mkdir(parents=True, mode=DIR_MODE)
        data_dir.chmod(DIR_MODE)  # mkdir's mode is masked by the umask of the caller
    recordings = data_dir / "recordings"
    recordings.mkdir(exist_ok=True, mode=DIR_MODE)
    recordings.chmod(DIR_MODE)
    for path in recordings.iterdir():
        if path.is_file():  # recordings written by an older, world-readable version
            path.chmod(FILE_MODE)


def secure_sqlite_file(url: str) -> None:
    """Create a SQLite database file (and its WAL companions, if any) owner-only."""
    if not url.startswith("sqlite:///") or url.endswith(":memory:"):
        return
    path = Path(url.removeprefix("sqlite:///"))
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT, FILE_MODE))
    for p in (path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")):
        if p.exists():
            p.chmod(FILE_MODE)


class TokenError(ConfigError):
    """The access token cannot be used (blank) or cannot be stored; the message says why.

    A :class:`ConfigError`, so every command that builds :class:`Settings` prints it as
    one sentence and exits 2, never with a traceback."""


#: Where the token lives when ``HIPEXO_TOKEN`` is not set.
TOKEN_FILE = "hipexo.token"
#: The shortest token a server starts with: 32 characters of a URL-safe alphabet are
#: 192 bits, of hexadecimal 128 (``HIPEXO_TOKEN=a`` would be guessed at once).
MIN_TOKEN_CHARS = 32
#: Fewer distinct characters than this is no random token (``aaaa...``).
MIN_TOKEN_DISTINCT = 8
_MAKE_TOKEN = "python3 -c 'import secrets; print(secrets.token_urlsafe(32))'"


def _strong(token: str, where: str) -> str:
    """``token`` if it is long and varied enough to guess only by luck (at least 128
    bits); else :class:`TokenError` naming ``where`` it came from and how to make one."""
    if len(token) < MIN_TOKEN_CHARS or len(set(token)) < MIN_TOKEN_DISTINCT:
        raise TokenError(
            f"the token {where} is too weak ({len(token)} characters, {len(set(token))} "
            f"distinct): a token needs at least {MIN_TOKEN_CHARS} characters and "
            f"{MIN_TOKEN_DISTINCT} distinct ones (128 bits or more), e.g. {_MAKE_TOKEN}"
        )
    return token


def load_or_create_token(data_dir: Path) -> str:
    """``HIPEXO_TOKEN`` if set; else the token file, created owner-only at first start.

    An empty or blank token is no token: it is refused (:class:`TokenError`), never read
    as "no authentication". The file is written atomically (a temporary file, fsynced,
    then linked into place and the folder fsynced), so a start that fails half-way (a
    full disk) leaves either no token file or a whole one, never an empty one.
    """
    env = os.environ.get("HIPEXO_TOKEN")
    if env is not None:
        if not env.strip():
            raise TokenError(
                "HIPEXO_TOKEN is set but blank, and an empty token would let anyone in: "
                "set it to a long random value (python3 -c 'import secrets; "
                "print(secrets.token_urlsafe(32))') or unset it to use the token file "
                f"{data_dir / TOKEN_FILE}"
            )
        return _strong(env.strip(), "in HIPEXO_TOKEN")
    path = data_dir / TOKEN_FILE
    if path.exists():
        path.chmod(FILE_MODE)
        token = path.read_text().strip()
        if not token:
            raise TokenError(
                f"the token file {path} is empty (a first start that could not finish "
                "writing it?), and an empty token would let anyone in: delete the file to "
                "have a new token created at the next start, or write a token into it"
            )
        return _strong(token, f"in {path}")
    return _create_token_file(path)


def _link_into_place(tmp: Path, path: Path) -> None:
    """Put a finished file in place atomically, keeping one that appeared meanwhile (a
    second server starting at the same moment); rename where links are not supported."""
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK):
            raise
        os.rename(tmp, path)


def _create_token_file(path: Path) -> str:
    token = secrets.token_urlsafe(32)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, FILE_MODE)
        try:
            data = (token + "\n").encode()
            if os.write(fd, data) != len(data):
                raise OSError(f"short write to {tmp}")
            os.fsync(fd)
        finally:
            os.close(fd)
        _link_into_place(tmp, path)
    except FileExistsError:
        return load_or_create_token(path.parent)
    except OSError as exc:
        raise TokenError(
            f"cannot write the access token file {path} ({exc.strerror or exc}); "
            "free space or fix the folder's permissions and start again"
        ) from None
    finally:
        tmp.unlink(missing_ok=True)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return token
