"""``hipexo sweep --grid FILE.toml --out DIR``: a grid of config values x seeds x methods.

The grid file names the cohort and the methods at its top level and the config keys to
vary under ``[grid]`` (any key of ``configs/hipexo.toml``, dotted)::

    subjects = 2                       # simulated subjects per seed
    seeds = [0, 1]                     # cohort seeds (as evaluate --seed)
    methods = ["no_replay", "manifold_replay"]
    protocol = "paper"                 # optional; else --protocol
    heel_strikes = "force-plate"       # optional: force-plate | kinematic
    [grid]
    "adaptation.replay_k" = [1, 4]
    "adaptation.learning_rate" = [5e-5, 2e-4]

Every cell (one value per grid key) runs on the same subjects; the subjects are
simulated and their frozen features computed once for all cells and methods (the
executor shares them). ``DIR/results.csv`` gets one row per cell x seed x method as
soon as its last subject finishes: the cell's values, seed, method, the testing torque
and phase RMSE averaged as ``evaluate`` does, and ``cell_id``, a hash of everything the
row depends on (the full config, the protocol, subjects, heel-strike source). A rerun
with the same grid and ``--out`` keeps every row whose ``cell_id``, seed and method are
already there and computes only the rest, so an interrupted sweep resumes where it
stopped. ``DIR/summary.png`` plots both RMSEs per cell and method (mean and range over
seeds).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import itertools
import json
import tomllib
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.research import ResearchError, run_cells
from controller.adaptation.adapter import METHODS
from controller.core.config import Config, ConfigError, config_from_dict
from controller.core.tables import HeelStrikeSource
from controller.research.evaluation import (
    Baseline,
    Executor,
    MethodTask,
    Study,
    SubjectOutcome,
    assemble_outcome,
    subject_seeds,
    summarise,
)
from controller.research.protocol import Protocol, load_protocol

TOP_KEYS = ("subjects", "seeds", "methods", "protocol", "heel_strikes", "grid")
#: The heel-strike sources a grid may sweep (of controller.core.tables.HeelStrikeSource).
HEEL_STRIKES = (HeelStrikeSource.FORCE_PLATE.value, HeelStrikeSource.KINEMATIC.value)
RESULT_COLUMNS = (
    "seed",
    "method",
    "subjects",
    "protocol",
    "heel_strikes",
    "torque_rmse_nm",
    "phase_rmse_pct",
    "personalization_phase_rmse_pct",
    "updates",
    "cell_id",
)
MAX_SUBJECTS = 1000  # subject seeds are seed * 1000 + i: more would overlap the next seed


@dataclass(frozen=True)
class Grid:
    subjects: int
    seeds: tuple[int, ...]
    methods: tuple[str, ...]
    keys: tuple[str, ...]
    values: tuple[tuple[Any, ...], ...]  # per key
    protocol: str | None = None
    heel_strikes: str = HeelStrikeSource.FORCE_PLATE.value

    def cells(self) -> list[dict[str, Any]]:
        """Every combination of the grid values, the first key varying slowest."""
        return [
            dict(zip(self.keys, combo, strict=True)) for combo in itertools.product(*self.values)
        ]

    @property
    def columns(self) -> tuple[str, ...]:
        return (*self.keys, *RESULT_COLUMNS)


def _int_list(value: Any, what: str) -> tuple[int, ...]:
    if not isinstance(value, list) or not value:
        raise ResearchError(f"{what} must be a non-empty list of integers, got {value!r}")
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ResearchError(f"{what} must hold non-negative integers, got {v!r}")
    if len(set(value)) != len(value):
        raise ResearchError(f"{what} lists a value twice: {value!r}")
    return tuple(value)


def parse_grid(data: dict[str, Any], where: str = "grid file") -> Grid:
    """Check a grid file's contents; every error names the key and what is accepted."""
    unknown = sorted(set(data) - set(TOP_KEYS))
    if unknown:
        raise ResearchError(
            f"{where}: unknown top-level key(s) {', '.join(unknown)}; "
            f"accepted: {', '.join(TOP_KEYS)}"
        )
    for key in ("subjects", "seeds", "methods", "grid"):
        if key not in data:
            raise ResearchError(f"{where}: '{key}' is missing (top level: {', '.join(TOP_KEYS)})")
    subjects = data["subjects"]
    if (
        isinstance(subjects, bool)
        or not isinstance(subjects, int)
        or not 1 <= subjects <= MAX_SUBJECTS
    ):
        raise ResearchError(
            f"{where}: subjects must be an integer in 1..{MAX_SUBJECTS}, got {subjects!r}"
        )
    seeds = _int_list(data["seeds"], f"{where}: seeds")
    methods = data["methods"]
    if not isinstance(methods, list) or not methods or not all(isinstance(m, str) for m in methods):
        raise ResearchError(f"{where}: methods must be a non-empty list of method names")
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ResearchError(
            f"{where}: unknown method(s) {', '.join(bad)}; accepted: {', '.join(METHODS)}"
        )
    if len(set(methods)) != len(methods):
        raise ResearchError(f"{where}: methods lists a name twice: {methods!r}")
    protocol = data.get("protocol")
    if protocol is not None and not isinstance(protocol, str):
        raise ResearchError(f"{where}: protocol must be a name or a TOML path, got {protocol!r}")
    hs = data.get("heel_strikes", HeelStrikeSource.FORCE_PLATE.value)
    if hs not in HEEL_STRIKES:
        raise ResearchError(
            f"{where}: heel_strikes must be one of {', '.join(HEEL_STRIKES)}, got {hs!r}"
        )
    grid = data["grid"]
    if not isinstance(grid, dict) or not grid:
        raise ResearchError(f"{where}: [grid] must be a table of 'section.key' = [values, ...]")
    keys, values = [], []
    for key, vals in grid.items():
        if key in RESULT_COLUMNS:
            raise ResearchError(f"{where}: grid key {key!r} clashes with a results column")
        if not isinstance(vals, list) or not vals:
            raise ResearchError(f"{where}: grid key {key!r} needs a non-empty list of values")
        if len({json.dumps(v) for v in vals}) != len(vals):
            raise ResearchError(f"{where}: grid key {key!r} lists a value twice: {vals!r}")
        keys.append(key)
        values.append(tuple(vals))
    return Grid(subjects, seeds, tuple(methods), tuple(keys), tuple(values), protocol, hs)


def load_grid(path: Path) -> Grid:
    if not path.exists():
        raise ResearchError(f"grid file not found: {path}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ResearchError(f"{path} is not valid TOML: {exc}") from None
    return parse_grid(data, str(path))


def _plain(value: Any) -> Any:
    """A config as TOML would hold it (tuples as lists), for ``config_from_dict``."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _config_dict(cfg: Config) -> dict[str, Any]:
    """``cfg`` as its TOML file would hold it, which ``config_from_dict`` reads back."""
    data: dict[str, Any] = _plain(dataclasses.asdict(cfg))
    can = data.get("can")
    if isinstance(can, dict) and isinstance(can.get("options"), dict):
        can.update(can.pop("options"))  # [can] holds python-can's own keys inline
    return data


def cell_config(base: Config, cell: dict[str, Any]) -> Config:
    """``base`` with the cell's dotted keys set; an unknown key or a bad value is refused."""
    data = _config_dict(base)
    for key, value in cell.items():
        *path, leaf = key.split(".")
        node = data
        for part in path:
            if not isinstance(node.get(part), dict):
                raise ResearchError(f"grid key {key!r}: no config section {part!r}")
            node = node[part]
        if leaf not in node or isinstance(node[leaf], dict):
            accepted = ", ".join(k for k, v in node.items() if not isinstance(v, dict))
            raise ResearchError(f"grid key {key!r}: no such config key; accepted here: {accepted}")
        node[leaf] = value
    try:
        return config_from_dict(data)
    except ConfigError as exc:
        raise ResearchError(f"grid cell {cell!r}: {exc}") from None


def cell_id(cfg: Config, protocol: Protocol, grid: Grid) -> str:
    """A hash of everything a row depends on apart from its seed and method."""
    blob = json.dumps(
        {
            "config": _plain(dataclasses.asdict(cfg)),
            "protocol": _plain(dataclasses.asdict(protocol)),
            "subjects": grid.subjects,
            "heel_strikes": grid.heel_strikes,
        },
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _read_rows(path: Path, columns: tuple[str, ...]) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        if tuple(reader.fieldnames or ()) != columns:
            raise ResearchError(
                f"{path} has the columns {','.join(reader.fieldnames or ())}, this grid writes "
                f"{','.join(columns)}: it was written by another grid; use another --out"
            )
        return list(reader)


def _key(row: dict[str, str]) -> tuple[str, str, str]:
    return row["cell_id"], row["seed"], row["method"]


def run_grid(
    cfg: Config,
    grid: Grid,
    out: Path,
    protocol_name: str = "paper",
    quiet: bool = False,
    executor: Executor | None = None,
) -> dict[str, Any]:
    """Run the grid's missing rows, write ``results.csv`` and ``summary.png``.

    Returns ``{"rows": [...], "computed": n, "kept": n, "csv": path, "figure": path}``.
    """
    protocol = load_protocol(grid.protocol or protocol_name, cfg.resolve(cfg.paths.protocols_dir))
    models_dir = cfg.resolve(cfg.paths.models_dir)
    Baseline.load(models_dir)  # fail early, before any worker starts
    cells = grid.cells()
    configs = [cell_config(cfg, c) for c in cells]
    ids = [cell_id(c, protocol, grid) for c in configs]
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "results.csv"
    old = _read_rows(csv_path, grid.columns)
    done = {_key(r): r for r in old}
    wanted: list[tuple[int, int, str]] = [
        (i, seed, m) for i in range(len(cells)) for seed in grid.seeds for m in grid.methods
    ]
    missing = [w for w in wanted if (ids[w[0]], str(w[1]), w[2]) not in done]
    tasks = [
        MethodTask(i, s, m) for i, seed, m in missing for s in subject_seeds(grid.subjects, seed)
    ]
    computed: dict[tuple[str, str, str], dict[str, str]] = {}
    if tasks:
        study = Study(
            protocol,
            models_dir,
            heel_strikes=grid.heel_strikes,
            contra_fusion=cfg.heel_strikes.contralateral_fusion,
            assist=cfg.assist,
        )
        got: dict[tuple[int, int, str], list[SubjectOutcome]] = defaultdict(list)
        new_file = not csv_path.exists()
        with csv_path.open("a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=grid.columns)
            if new_file:
                writer.writeheader()
                fh.flush()
            for res in run_cells(study, configs, tasks, executor, quiet, "sweep"):
                t = res.task
                row_key = (t.cell, t.subject // MAX_SUBJECTS, t.method)
                got[row_key].append(
                    assemble_outcome(
                        t.subject, res.latents, res.simulated_s, {t.method: res.runs}, [t.method]
                    )
                )
                if len(got[row_key]) == grid.subjects:
                    row = _row(
                        grid,
                        cells[t.cell],
                        ids[t.cell],
                        row_key[1],
                        t.method,
                        got.pop(row_key),
                        protocol,
                    )
                    writer.writerow(row)
                    fh.flush()  # a finished row survives an interruption
                    computed[_key(row)] = row
    rows = []
    for i, seed, m in wanted:
        key = (ids[i], str(seed), m)
        rows.append(computed.get(key) or done[key])
    in_grid = {_key(r) for r in rows}
    others = [r for r in old if _key(r) not in in_grid]
    tmp = csv_path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=grid.columns)
        writer.writeheader()
        writer.writerows(rows + others)
    tmp.replace(csv_path)
    fig = out / "summary.png"
    _fig_summary(grid, cells, ids, rows, fig)
    return {
        "rows": rows,
        "computed": len(computed),
        "kept": len(rows) - len(computed),
        "csv": csv_path,
        "figure": fig,
    }


def _row(
    grid: Grid,
    cell: dict[str, Any],
    cid: str,
    seed: int,
    method: str,
    outcomes: list[SubjectOutcome],
    protocol: Protocol,
) -> dict[str, str]:
    m = summarise(outcomes, [method], protocol)[method]
    row = {k: json.dumps(v) if not isinstance(v, str) else v for k, v in cell.items()}
    row.update(
        seed=str(seed),
        method=method,
        subjects=str(grid.subjects),
        protocol=protocol.name,
        heel_strikes=grid.heel_strikes,
        torque_rmse_nm=repr(m["torque_rmse_nm"]),
        phase_rmse_pct=repr(m["phase_rmse_pct"]),
        personalization_phase_rmse_pct=repr(
            round(float(np.mean(m["personalization_phase_rmse_pct"])), 4)
        ),
        updates=str(m["updates"]),
        cell_id=cid,
    )
    return row


def _fig_summary(
    grid: Grid, cells: list[dict[str, Any]], ids: list[str], rows: list[dict[str, str]], path: Path
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def fmt(v: Any) -> str:
        return f"{v:g}" if isinstance(v, float) else str(v)

    labels = ["\n".join(f"{k.split('.')[-1]}={fmt(v)}" for k, v in c.items()) for c in cells]
    x = np.arange(len(cells))
    fig, axes = plt.subplots(2, 1, figsize=(max(7.0, 1.8 * len(cells) + 2), 7), sharex=True)
    width = 0.8 / len(grid.methods)
    for ax, col, name in (
        (axes[0], "torque_rmse_nm", "testing torque RMSE (N·m)"),
        (axes[1], "phase_rmse_pct", "testing phase RMSE (%)"),
    ):
        for j, method in enumerate(grid.methods):
            vals = [
                [float(r[col]) for r in rows if r["cell_id"] == cid and r["method"] == method]
                for cid in ids
            ]
            mean = np.array([np.mean(v) for v in vals])
            lo = mean - np.array([np.min(v) for v in vals])
            hi = np.array([np.max(v) for v in vals]) - mean
            ax.bar(
                x + (j - (len(grid.methods) - 1) / 2) * width,
                mean,
                width,
                yerr=[lo, hi],
                capsize=3,
                label=method,
            )
        ax.set_ylabel(name)
    axes[1].set_xticks(x, labels, fontsize=8, rotation=30 if len(cells) > 8 else 0)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{grid.subjects} subjects x seeds {list(grid.seeds)}: mean and range over seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
