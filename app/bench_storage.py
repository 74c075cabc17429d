"""``hipexo bench``'s storage section: what a patient's replay buffer costs the database.

A simulated year of one patient (``visits`` visits of ``trials`` trials, the default 20 x
10) is written to a temporary SQLite file through the clinic's own code paths: the
migrations, ``crud`` for subject, visits and trials, :meth:`OutcomeStore.apply` for each
finished trial (its snapshot stored, then the visit's older ones pruned,
:func:`app.db.crud.prune_snapshots`), each visit resuming from the last one's snapshot.
The adapters are synthetic but of the real size: the real head (80 features), ``bins``
bins per side, each bin two gait cycles of ``samples_per_bin`` samples (a 1.2 s
hemiplegic stride at 100 Hz) of float32 features drawn at random - the frozen blocks'
real features compress no better (measured: 8 % with zlib on 240 x 80 real features,
as random normals), so the sizes are those of real buffers.

Reported per method (``methods``; the top level is the configured ``[adaptation]
method``): bytes a bin adds to a snapshot, one trial's snapshot (both sides), what a
visit adds to the database, the year's database file, the same year if every trial's
snapshot were kept (before pruning), and the time a resume takes (the newest snapshot
read, checked and both sides restored, as the clinic's next trial does).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from app.clinic.outcomes import Outcome, OutcomeStore
from app.clinic.recordings import RecordingStore
from app.db import crud, migrate
from app.db.engine import make_engine, make_session_factory
from controller.adaptation.adapter import Sample, SideAdapter
from controller.core.config import Config
from controller.core.spec import TrialSpec
from controller.core.tables import HeelStrikeSource
from controller.core.tasks import Task

#: The head's feature channels (the frozen TCN's last block).
CHANNELS = 80
#: Samples in a bin: two cycles of a 1.2 s stride at 100 Hz.
SAMPLES_PER_BIN = 240


def _sample(rng: np.random.Generator, i: int, n: int) -> Sample:
    phase = np.mod(np.arange(n) * (200.0 / n), 100.0)
    feats = rng.normal(0.0, 1.0, (n, CHANNELS)).astype(np.float32)
    # Latents 10 grid cells apart: each sample its own bin.
    return Sample(feats, phase, np.array([80.0 * i, 0.0, 1.2]), task=f"task {i % 6}")


def synthetic_adapters(
    cfg: Config, method: str, bins: int, samples_per_bin: int = SAMPLES_PER_BIN, seed: int = 0
) -> list[SideAdapter]:
    """Both sides' adapters of ``method`` holding ``bins`` bins each, built by updates
    (the real store path); the head starts small so every update is accepted."""
    rng = np.random.default_rng(seed)
    acfg = replace(cfg.adaptation, binning_after_updates=0)
    out = []
    for side in range(2):
        w = rng.normal(0.0, 0.01, (2, CHANNELS))
        ad = SideAdapter(acfg, w, np.zeros(2), method=method, side=side)
        for i in range(bins):
            ad.update(_sample(rng, i, samples_per_bin))
        out.append(ad)
    return out


def _db_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.parent.glob(path.name + "*"))


def _year(
    cfg: Config, method: str, bins: int, visits: int, trials: int, root: Path
) -> dict[str, Any]:
    """The year in a fresh database under ``root``: sizes and resume times."""
    db_path = root / "year.db"
    url = f"sqlite:///{db_path}"
    migrate.upgrade(url)
    engine = make_engine(url)
    sessions = make_session_factory(engine)
    outcomes = OutcomeStore(sessions, RecordingStore(root / "recordings"))
    adapters = synthetic_adapters(cfg, method, bins)
    rng = np.random.default_rng(1)
    spec = TrialSpec(Task.LG, 1.0).with_source(HeelStrikeSource.FORCE_PLATE.value)
    trial_bytes: list[int] = []
    visit_bytes: list[int] = []
    resume_ms: list[float] = []
    with sessions() as db:
        subject_id = crud.create_subject(db=db, code="BENCH01").id
        db.commit()
    for _ in range(visits):
        before = _db_bytes(db_path)
        with sessions() as db:
            latest = crud.latest_snapshot(db=db, subject_id=subject_id)
            visit = crud.create_session(
                db=db,
                subject_id=subject_id,
                restored_snapshot_id=latest.id if latest is not None else None,
            )
            db.commit()
            visit_id = visit.id
        for _ in range(trials):
            t0 = time.perf_counter()
            with sessions() as db:
                latest = crud.latest_snapshot(db=db, subject_id=subject_id)
                blobs = crud.snapshot_blobs(latest) if latest is not None else None
            if blobs is not None:
                adapters = [SideAdapter.restore(cfg.adaptation, b) for b in blobs]
                resume_ms.append((time.perf_counter() - t0) * 1e3)
            for ad in adapters:  # the trial's own update: a new head, one bin renewed
                ad.update(_sample(rng, int(rng.integers(0, bins)), SAMPLES_PER_BIN))
            snaps = (adapters[0].snapshot(), adapters[1].snapshot())
            trial_bytes.append(len(crud.pack_snapshot_blobs(snaps)))
            with sessions() as db:
                trial_id = crud.create_trial(db=db, session_id=visit_id, spec=spec).id
                db.commit()
            outcomes.apply(
                Outcome(
                    trial_id=trial_id,
                    state="completed",
                    fault=None,
                    summary={"adaptation": {"updates": 1}},
                    ended_at="",
                    recording=None,
                    snapshots=snaps,
                    bins=(len(adapters[0].bins), len(adapters[1].bins)),
                )
            )
        with sessions() as db:
            crud.close_session(db=db, session_id=visit_id)
            db.commit()
        with engine.connect() as conn:  # the WAL folded in: the file is what a backup copies
            conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
        visit_bytes.append(_db_bytes(db_path) - before)
    with sessions() as db:
        kept = len(list(crud.sessions_for_subject(db=db, subject_id=subject_id)))
    engine.dispose()
    # Per bin: what one more bin adds (a buffer's fixed part - head, optimizer state,
    # the statistics' sums - is paid once, whatever the bins).
    one = synthetic_adapters(cfg, method, 1)
    one_bytes = len(crud.pack_snapshot_blobs([a.snapshot() for a in one]))
    per_trial = float(np.mean(trial_bytes))
    per_bin = (per_trial - one_bytes) / (2 * (bins - 1)) if bins > 1 else float(one_bytes) / 2
    return {
        "bins_per_side": bins,
        "snapshot_bytes_per_bin": round(per_bin),
        "trial_snapshot_kb": round(per_trial / 1e3, 1),
        "visit_db_mb": round(float(np.mean(visit_bytes)) / 1e6, 3),
        "year_db_mb": round(_db_bytes(db_path) / 1e6, 2),
        "year_db_mb_every_trial_kept": round(per_trial * visits * trials / 1e6, 1),
        "resume_ms": round(statistics.median(resume_ms), 2) if resume_ms else None,
        "resume_ms_max": round(max(resume_ms), 2) if resume_ms else None,
        "visits": kept,
        "trials_per_visit": trials,
    }


def bench_storage(
    cfg: Config,
    bins: int = 40,
    visits: int = 20,
    trials: int = 10,
    methods: tuple[str, ...] = ("manifold_replay", "manifold_ridge"),
) -> dict[str, Any]:
    """The storage section: each method's year (module docstring); the configured
    method's figures at the top level. ``bins``: per side (~25-40 after the paper's six
    personalization tasks and a forgetting trial)."""
    wanted = tuple(dict.fromkeys((cfg.adaptation.method, *methods)))
    by_method: dict[str, Any] = {}
    for method in wanted:
        with tempfile.TemporaryDirectory(prefix="hipexo-storage-") as tmp:
            by_method[method] = _year(cfg, method, bins, visits, trials, Path(tmp))
    return {
        "method": cfg.adaptation.method,
        **by_method[cfg.adaptation.method],
        "methods": by_method,
    }


def storage_table(s: dict[str, Any]) -> str:
    """bench.md's storage table."""
    lines = [
        "",
        f"Storage: a simulated year ({s['visits']} visits x {s['trials_per_visit']} "
        f"trials), {s['bins_per_side']} bins per side, SQLite (`hipexo bench --only storage`)",
        "",
        "| method | per bin | per trial's snapshot | per visit | year (pruned) | year, every "
        "trial kept | resume p50 / max |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, m in s["methods"].items():
        lines.append(
            f"| {name} | {m['snapshot_bytes_per_bin'] / 1e3:.1f} kB | "
            f"{m['trial_snapshot_kb']:.0f} kB | {m['visit_db_mb']:.2f} MB | "
            f"{m['year_db_mb']:.1f} MB | {m['year_db_mb_every_trial_kept']:.0f} MB | "
            f"{m['resume_ms']} / {m['resume_ms_max']} ms |"
        )
    lines.append("| target | ≤ 15 kB | | | ≤ 100 MB | | |")
    return "\n".join(lines) + "\n"
