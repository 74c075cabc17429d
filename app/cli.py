"""The ``hipexo`` command line: one entry point for clinicians' and researchers' tools.

Each sub-command imports its machinery lazily so ``hipexo --help`` is instant, and
every expected failure (bad flag value, missing file, invalid config) ends as one
line on stderr naming what is wrong and what is accepted, exit status 2 - never a
traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeAlias

from controller.adaptation.replay import METHODS
from controller.core.config import ConfigError
from controller.core.tables import (
    DEVICE_NAMES,
    EVALUATION_HEEL_STRIKE_NAMES,
    HEEL_STRIKE_NAMES,
    HeelStrikeSource,
)
from controller.core.tasks import TASK_NAMES

#: What ``add_subparsers`` returns: each ``_add_<command>`` adds its command to it.
_Subcommands: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"


class UsageError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def _nonneg_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def _nonneg_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def _positive_int(text: str) -> int:
    value = _nonneg_int(text)
    if value == 0:
        raise argparse.ArgumentTypeError("must be at least 1")
    return value


def _cmd_simulate(args: argparse.Namespace) -> int:
    from controller.sim import gait

    try:
        segment = gait.Segment(
            task=args.task,
            speed_mps=args.speed,
            duration_s=args.duration,
            incline_deg=args.incline if args.incline is not None else _default_incline(args.task),
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    subject = gait.make_subject(args.population, args.seed)
    rec = gait.simulate(subject, [segment], seed=args.seed)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rec.write_csv(out)
    strikes = rec.heel_strike.sum(axis=0)
    print(
        f"wrote {out}: {len(rec)} samples at {rec.rate_hz:.0f} Hz, "
        f"heel strikes left {strikes[0]}, right {strikes[1]}"
    )
    return 0


def _default_incline(task: str) -> float:
    return 0.0 if task == "LG" else 5.0


def _cmd_train_baseline(args: argparse.Namespace) -> int:
    from controller.core.config import load_config
    from controller.research.training import TrainingPlan, train_baseline

    cfg = load_config(args.config)
    plan = TrainingPlan.paper() if not args.quick else TrainingPlan.quick()
    metrics = train_baseline(
        cfg, plan=plan, seed=args.seed, out_dir=Path(args.out), progress=not args.quiet
    )
    for key, value in metrics.items():
        print(f"{key}: {value}")
    return 0


def _cmd_fit_ridge_alpha(args: argparse.Namespace) -> int:
    import json

    from controller.core.config import ConfigError, load_config
    from controller.research.protocol import load_protocol
    from controller.research.training import fit_ridge_alpha

    cfg = load_config(args.config)
    try:
        protocol = load_protocol(args.protocol, cfg.resolve(cfg.paths.protocols_dir))
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    res = fit_ridge_alpha(cfg, cfg.resolve(cfg.paths.models_dir), protocol, args.subjects)
    for cell, row in res["by_cell"].items():
        print(f"{cell}: score {row['score']:.4f} N·m")
    print(f"ridge_history = {res['ridge_history']!r}, ridge_alpha = {res['ridge_alpha']!r}")
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
        print(f"wrote {args.out}")
    return 0


def _executor(args: argparse.Namespace) -> Any:
    """The executor that ``--executor``, ``--ray-address`` and ``--workers`` ask for."""
    from app.executors import make_executor

    name = args.executor or ("ray" if args.ray_address else "local")
    try:
        return make_executor(name, args.ray_address, args.workers)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from app import research
    from controller.core.config import load_config
    from controller.research.evaluation import ExecutorError

    cfg = load_config(args.config)
    out = Path(args.out)
    try:
        methods = research.parse_methods(args.methods)
        if args.data:
            if args.executor or args.ray_address or args.workers:
                raise UsageError("--executor, --ray-address and --workers apply to --protocol")
            res = research.evaluate_recording(cfg, Path(args.data), methods, out)
            for name, m in res["methods"].items():
                print(
                    f"{name}: phase RMSE first 10 s {m['first_window_phase_rmse_pct']:.2f} %, "
                    f"last 10 s {m['last_window_phase_rmse_pct']:.2f} %, {m['updates']} updates"
                )
            print(f"wrote {out / 'results.json'}")
            return 0
        command = "hipexo " + " ".join(sys.argv[1:]) if sys.argv[1:] else "hipexo evaluate"
        with _executor(args) as executor:
            res = research.evaluate_protocol(
                cfg,
                args.protocol,
                args.subjects,
                args.seed,
                methods,
                out,
                args.quiet,
                command,
                args.heel_strikes,
                executor,
            )
    except (research.ResearchError, ExecutorError) as exc:
        raise UsageError(str(exc)) from None
    for name, m in res["methods"].items():
        lat = m["update_latency_ms"]
        print(
            f"{name}: torque RMSE {m['torque_rmse_nm']:.3f} N·m, phase RMSE "
            f"{m['phase_rmse_pct']:.2f} %, "
            f"first task {m['personalization_phase_rmse_pct'][0]:.1f} %, "
            f"update p99 {lat['p99']} ms"
        )
    if res["improvement_pct"]:
        imp = res["improvement_pct"]
        print(
            f"manifold_replay vs no_replay: torque -{imp['torque_rmse']:.1f} %, "
            f"phase -{imp['phase_rmse']:.1f} % (paper: -40 %, -60 %)"
        )
    print(
        f"{res['simulated_s'] / 3600:.2f} h simulated in {res['wall_s']:.1f} s; "
        f"wrote {out / 'results.json'}, {out / 'report.md'} and {len(res['figures'])} figures"
    )
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from app import research
    from controller.core.config import load_config
    from controller.research.evaluation import ExecutorError

    cfg = load_config(args.config)
    if args.grid:
        return _grid_sweep(args, cfg)
    try:
        methods = research.parse_methods(args.methods)
        with _executor(args) as executor:
            res = research.sweep(
                cfg,
                args.protocol,
                args.subjects or 3,
                args.seed or 0,
                Path(args.out),
                args.quiet,
                executor,
                methods,
                args.heel_strikes,
                research.SWEEP_STUDIES if args.study == "all" else (args.study,),
            )
    except (research.ResearchError, ExecutorError) as exc:
        raise UsageError(str(exc)) from None
    for row in res["settings"]:
        print(
            f"{row['setting']:>10}: testing phase RMSE {row['testing_phase_rmse_pct']:.2f} %, "
            f"personalization {row['personalization_phase_rmse_pct']:.2f} %, "
            f"latency p50 {row['update_latency_ms']['p50']} ms"
        )
    print(f"wrote {Path(args.out) / 'sweep.json'} and sweep.png")
    return 0


def _grid_sweep(args: argparse.Namespace, cfg: Any) -> int:
    import time

    from app import research, sweep
    from controller.research.evaluation import ExecutorError

    if args.subjects is not None or args.seed is not None:
        raise UsageError("with --grid, set subjects and seeds in the grid file, not as flags")
    t0 = time.perf_counter()
    try:
        grid = sweep.load_grid(Path(args.grid))
        with _executor(args) as executor:
            res = sweep.run_grid(cfg, grid, Path(args.out), args.protocol, args.quiet, executor)
    except (research.ResearchError, ExecutorError) as exc:
        raise UsageError(str(exc)) from None
    print(
        f"{len(res['rows'])} rows ({res['computed']} computed, {res['kept']} kept) in "
        f"{time.perf_counter() - t0:.1f} s; wrote {res['csv']} and {res['figure']}"
    )
    return 0


def _cmd_trial(args: argparse.Namespace) -> int:
    import dataclasses
    import json

    from controller.core.config import load_config
    from controller.core.spec import TrialSpec, TrialSpecError
    from controller.runtime.trial import HeadlessTrial, run_trial

    cfg = load_config(args.config)
    if args.device is not None and args.device != cfg.device:
        cfg = dataclasses.replace(cfg, device=args.device)
    incline = args.incline if args.incline is not None else _default_incline(args.task)
    if args.events is not None:
        cfg = _with_events(cfg, args.events, args.task)
    if cfg.device == "sim":
        from controller.sim import gait

        try:
            gait.Segment(args.task, args.speed, args.duration, incline_deg=incline)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    out = Path(args.out)
    if out.suffix != ".mcap":
        raise UsageError(f"--out must name a .mcap file, got {out}")
    try:
        spec = TrialSpec(
            task=args.task,
            speed_mps=args.speed,
            incline_deg=incline,
            adapt=not args.no_adapt,
            replay=not args.no_replay,
            # Left out: the configured [heel_strikes] source.
            heel_strikes=args.heel_strikes,
            assist=not args.transparent,
            assist_gating=None if args.assist_gating is None else args.assist_gating == "on",
            note=args.note,
        )
    except TrialSpecError as exc:
        raise UsageError(f"--{exc.field.replace('_', '-')}: {exc.sentence}") from None
    req = HeadlessTrial(
        spec,
        duration_s=args.duration,
        population=args.population,
        subject_seed=args.subject_seed,
        seed=args.subject_seed,
        subject_code=f"SIM-{args.population[:4].upper()}-{args.subject_seed}",
    )
    summary = run_trial(cfg, req, out)
    brief = {
        k: summary.get(k)
        for k in (
            "state",
            "start",
            "loop",
            "adaptation",
            "max_abs_torque_nm",
            "torque_limit_nm",
            "phase_vs_truth",
            "assist",
            "fault",
            "interrupted",
        )
    }
    brief["loop"] = {
        k: summary["loop"][k] for k in ("ticks", "missed_deadlines", "period_jitter_p99_ms")
    }
    print(json.dumps(brief))
    return 0 if summary["fault"] is None else 1


def _events_of(path: str, task: str) -> tuple[Any, ...]:
    """``--events FILE``: the ``[[events]]`` of a TOML file, each speed inside the task's
    simulated range."""
    from controller.core.events import EventError, load_events
    from controller.sim.gait import SPEED_LIMITS_MPS

    try:
        events = load_events(path)
    except EventError as exc:
        raise UsageError(f"--events: {exc}") from None
    lo, hi = SPEED_LIMITS_MPS[task]
    for e in events:
        if e.kind == "speed" and not lo <= e.speed_mps <= hi:
            raise UsageError(
                f"--events: speed {e.speed_mps:g} m/s at {e.at_s:g} s is outside {task}'s "
                f"{lo:g}-{hi:g} m/s"
            )
    return events


def _with_events(cfg: Any, path: str, task: str) -> Any:
    """The config with the simulated patient's events from ``--events FILE``."""
    import dataclasses

    from controller.core.config import SimConfig, SimEventConfig

    if cfg.device != "sim":
        raise UsageError(
            "--events acts on the simulated patient (device sim); a real patient does what "
            "they do: the assistance follows them ([assist])"
        )
    events = _events_of(path, task)
    sim = SimConfig(events=tuple(SimEventConfig(e.at_s, e.kind, e.speed_mps) for e in events))
    return dataclasses.replace(cfg, sim=sim)


def _cmd_bench_storage(cfg: Any, out: Path) -> int:
    """``hipexo bench --only storage``: that section alone, written into bench.json
    beside the others already there (bench_storage.md holds its table)."""
    import json

    from app.bench_storage import bench_storage, storage_table

    out.mkdir(parents=True, exist_ok=True)
    path = out / "bench.json"
    try:
        result = json.loads(path.read_text()) if path.exists() else {}
    except ValueError:
        raise UsageError(f"{path} is not JSON: move it away or choose another --out") from None
    result["storage"] = bench_storage(cfg)
    path.write_text(json.dumps(result, indent=2) + "\n")
    md = storage_table(result["storage"])
    (out / "bench_storage.md").write_text(md)
    print(md, end="")
    print(f"wrote {path} (storage)")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from app.bench import run_bench
    from controller.core.config import load_config

    cfg = load_config(args.config)
    out = Path(args.out)
    if args.only == "storage":
        return _cmd_bench_storage(cfg, out)
    result = run_bench(
        cfg,
        out,
        loop_s=args.loop_s,
        eval_subjects=args.eval_subjects,
        load=args.load,
        serve_s=args.serve_s,
        serve_parallel=args.serve_parallel,
    )
    print((out / "bench.md").read_text(), end="")
    print(f"wrote {out / 'bench.json'} ({len(result)} sections)")
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    from app.instance import hold_data_dir
    from app.settings import Settings

    # The data dir's lock before anything of it is read: a second server touches nothing.
    data_lock = hold_data_dir(
        _data_dir(args), f"hipexo serve (API port {args.api_port})", "this server does not start"
    )
    # Then the settings: a bad token, config or data dir is refused within a second,
    # before the server's modules (FastAPI, viser, the runtime) have loaded.
    settings = Settings.build(
        data_dir=Path(args.data_dir) if args.data_dir else None,
        config_path=args.config,
        api_port=args.api_port,
        dashboard_port=args.dashboard_port,
        new_database=args.new_database,
    )
    from app.db.health import DatabaseRefused
    from app.server import serve

    try:
        serve(settings, data_lock)
    except DatabaseRefused as exc:
        raise UsageError(str(exc)) from None
    return 0


def _data_dir(args: argparse.Namespace) -> Path:
    """The data dir as ``serve`` resolves it (``--data-dir``, else the repository root)."""
    from controller.core.config import REPO_ROOT

    return (Path(args.data_dir) if args.data_dir else REPO_ROOT).resolve()


def _cmd_estop(args: argparse.Namespace) -> int:
    from app.instance import NoServer, send_estop

    data_dir = _data_dir(args)
    try:
        reply, took_ms = send_estop(data_dir, timeout_s=args.timeout)
    except NoServer as exc:
        raise UsageError(f"{exc}; the E-STOP was not pressed") from None
    if not reply.get("ok"):
        raise UsageError(f"the server refused: {reply.get('error')}")
    trial = reply.get("trial")
    what = f"trial {trial} aborted" if trial is not None else "no trial was running"
    print(f"E-STOP latched ({what}) in {took_ms:.1f} ms; clear it on the page or the API")
    return 0


def _cmd_soak(args: argparse.Namespace) -> int:
    import json

    from app.soak import soak
    from controller.core.config import load_config

    cfg = load_config(args.config)
    res = soak(cfg, args.minutes, Path(args.out), trial_s=args.trial_s, quiet=args.quiet)
    brief = {k: v for k, v in res.items() if k != "per_trial"}
    print(json.dumps(brief))
    return 0 if res["lost_messages"] == 0 and not res["faults"] else 1


def _cmd_recover(args: argparse.Namespace) -> int:
    from controller.recording.recorder import RecordingInUse, recover

    src = Path(args.file)
    if not src.is_file():
        raise UsageError(f"recording not found: {src}")
    try:
        report = recover(src, Path(args.out) if args.out else None)
    except RecordingInUse as exc:
        raise UsageError(str(exc)) from None
    except ValueError as exc:
        raise UsageError(f"{src} is not an MCAP recording ({exc})") from None
    print(report.describe())
    return 0


def _data_dir_and_url(args: argparse.Namespace) -> tuple[Path, str]:
    """The data dir and database URL exactly as ``serve`` would use them (nothing made)."""
    from controller.core.config import load_config

    load_config(args.config)  # the same file serve reads; a broken one is named here too
    data_dir = _data_dir(args)
    url = os.environ.get("HIPEXO_DATABASE_URL") or f"sqlite:///{data_dir / 'hipexo.db'}"
    return data_dir, url


def _cmd_report(args: argparse.Namespace) -> int:
    """The visit report of ``--session``, read beside a running server (read-only)."""
    from app.clinic.recordings import RecordingStore
    from app.clinic.visits import Visits
    from app.db import crud
    from app.db.engine import make_engine, make_session_factory
    from app.settings import profiles_reference
    from controller.core.config import load_config

    data_dir, url = _data_dir_and_url(args)
    if not os.environ.get("HIPEXO_DATABASE_URL") and not (data_dir / "hipexo.db").is_file():
        raise UsageError(f"no database in {data_dir}: give the --data-dir that hipexo serve uses")
    cfg = load_config(args.config)
    engine = make_engine(url, read_only=True)
    try:
        visits = Visits(
            make_session_factory(engine),
            RecordingStore(data_dir / "recordings"),
            lambda: None,
            data_dir / "exports",
            profiles_reference(cfg),
            rate_hz=cfg.control.rate_hz,
            config=cfg,
        )
        try:
            made = visits.visit_report(args.session)
        except crud.NotFound as exc:
            raise UsageError(
                f"session {args.session} does not exist in {url} ({exc.message})"
            ) from None
    finally:
        engine.dispose()
    out = Path(args.out)
    out.write_bytes(made.pdf)
    print(f"wrote {out}: the visit report of session {args.session} ({made.filename})")
    if args.html:
        Path(args.html).write_text(made.html, encoding="utf-8")
        print(f"wrote {args.html}: the same as HTML")
    return 0


def _cmd_backup(args: argparse.Namespace) -> int:
    from app.db.backup import BackupError, backup

    data_dir, url = _data_dir_and_url(args)
    try:
        report = backup(data_dir=data_dir, database_url=url, out=Path(args.out))
    except BackupError as exc:
        raise UsageError(str(exc)) from None
    print(f"wrote {report.path}: {report.files} files, {report.bytes / 1e6:.1f} MB, checksummed")
    return 0


def _cmd_restore(args: argparse.Namespace) -> int:
    from app.db.backup import BackupError, restore

    data_dir, url = _data_dir_and_url(args)
    try:
        with _holding(data_dir, "hipexo restore", "nothing was restored"):
            report = restore(archive=Path(args.file), data_dir=data_dir, database_url=url)
    except BackupError as exc:
        raise UsageError(str(exc)) from None
    print(
        f"restored {report.files} files ({report.bytes / 1e6:.1f} MB, every checksum "
        f"verified, the database checked) into {report.path}; start it with: hipexo serve "
        f"--data-dir {report.path}"
    )
    return 0


def _holding(data_dir: Path, what: str, refused: str) -> contextlib.AbstractContextManager[Any]:
    """The data dir's lock while a command writes into it (a running server holds it:
    refused, naming its pid); nothing to hold where the data dir is not a folder yet."""
    from app.instance import hold_data_dir

    if data_dir.exists() and not data_dir.is_dir():
        return contextlib.nullcontext()
    return hold_data_dir(data_dir, what, refused)


def _cmd_db(args: argparse.Namespace) -> int:
    from app.db.migrate import current, upgrade
    from app.settings import Settings

    with _holding(_data_dir(args), "hipexo db upgrade", "the database was not changed"):
        settings = Settings.build(data_dir=Path(args.data_dir) if args.data_dir else None)
        upgrade(settings.database_url)
    print(f"database at revision {current(settings.database_url)}: {settings.database_url}")
    return 0


def _turns(text: str) -> tuple[int, int]:
    try:
        left, right = (int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected two whole numbers L,R (e.g. 1,0), got {text!r}"
        ) from None
    return left, right


def _cmd_sim_device(args: argparse.Namespace) -> int:
    import signal
    import threading

    from controller.core.config import load_config
    from controller.sim.device import DeviceSpec, serve_forever

    cfg = load_config(args.config)
    try:
        spec = DeviceSpec(
            population=args.population,
            subject_seed=args.subject_seed,
            task=args.task,
            speed_mps=args.speed,
            duration_s=60.0,
            seed=args.subject_seed,
            incline_deg=args.incline if args.incline is not None else _default_incline(args.task),
            port=args.port,
            channel=cfg.can.channel,
            left_motor_id=cfg.motors.left_id,
            right_motor_id=cfg.motors.right_id,
            left_heel_strike_id=cfg.heel_strikes.left_id,
            right_heel_strike_id=cfg.heel_strikes.right_id,
            left_footswitch_id=cfg.heel_strikes.footswitch_left_id,
            right_footswitch_id=cfg.heel_strikes.footswitch_right_id,
            motor_limits=cfg.motors.limits(),
            power_up_turns=args.power_up_turns,
            power_cycle_turns=args.power_cycle_turns,
            walk_between_trials=args.walk_between_trials,
            send_truth=False,  # a lab's bus carries no simulator truth
            events=() if args.events is None else _events_of(args.events, args.task),
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    shutdown = threading.Event()
    power_cycle = threading.Event()

    def stop(_signum: int, _frame: object) -> None:
        shutdown.set()

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    # SIGUSR1: power-cycle the motors (a hardware E-STOP pressed and released).
    signal.signal(signal.SIGUSR1, lambda _signum, _frame: power_cycle.set())

    class _Ready:
        def put(self, item: dict[str, object], /) -> None:
            print(
                f"sim-device: serving the simulated exoskeleton ({args.population}, subject "
                f"seed {args.subject_seed}, {args.task} {args.speed} m/s) on socketcand "
                f"{item['host']}:{item['port']} channel {item['channel']}, motor ids "
                f"{item['left_motor_id']}/{item['right_motor_id']}; Ctrl-C stops",
                flush=True,
            )

    try:
        summary = serve_forever(spec, shutdown, ready=_Ready(), power_cycle=power_cycle)
    except OSError as exc:
        raise UsageError(f"cannot serve on 127.0.0.1:{args.port}: {exc}") from None
    print(
        f"sim-device: stopped after {summary['ticks']} ticks, "
        f"{summary['walking_bouts']} walking bout(s)",
        flush=True,
    )
    return 0


def _cmd_hw_check(args: argparse.Namespace) -> int:
    from controller.core.config import load_config
    from controller.hardware.bringup import BringUpError, Check, hw_check, open_bus

    cfg = load_config(args.config)
    try:
        bus = open_bus(cfg.can)
    except BringUpError as exc:
        print(Check("bus", False, str(exc)).line(), flush=True)
        return 1
    try:
        checks = hw_check(cfg, bus)
    finally:
        bus.shutdown()
    for check in checks:
        print(check.line(), flush=True)
    failed = sum(not c.ok for c in checks)
    print(f"hw check: {len(checks) - failed} of {len(checks)} checks passed", flush=True)
    return 0 if failed == 0 else 1


def _executor_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--executor",
        choices=("local", "ray"),
        default=None,
        help="local: a process pool here (default); ray: Ray tasks (pip install -e '.[cluster]')",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        metavar="HOST:PORT",
        help="join this Ray cluster (implies --executor ray); without it Ray starts here",
    )
    p.add_argument(
        "--workers",
        type=_positive_int,
        default=None,
        metavar="N",
        help="processes of the local pool, or CPUs of a local Ray (default: all cores)",
    )


def _add_simulate(sub: _Subcommands) -> None:
    p = sub.add_parser("simulate", help="write a simulated 100 Hz gait recording as CSV")
    p.add_argument("--population", choices=("able-bodied", "hemiplegic"), required=True)
    p.add_argument("--task", choices=TASK_NAMES, required=True)
    p.add_argument("--speed", type=_positive_float, required=True, metavar="M_S")
    p.add_argument(
        "--incline",
        type=float,
        default=None,
        metavar="DEG",
        help="ramp incline magnitude in degrees (RA/RD, default 5; LG takes 0)",
    )
    p.add_argument("--duration", type=_positive_float, required=True, metavar="S")
    p.add_argument("--seed", type=_nonneg_int, default=0, metavar="N")
    p.add_argument("--out", required=True, metavar="FILE.csv")
    p.set_defaults(handler=_cmd_simulate)


def _add_train_baseline(sub: _Subcommands) -> None:
    p = sub.add_parser(
        "train-baseline", help="train the able-bodied TCN models and the gait-manifold PCA"
    )
    p.add_argument("--seed", type=_nonneg_int, default=0, metavar="N")
    p.add_argument("--out", default="configs/models", metavar="DIR")
    p.add_argument("--config", default=None, metavar="FILE.toml")
    p.add_argument("--quick", action="store_true", help="a small population, for smoke tests")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=_cmd_train_baseline)


def _add_fit_ridge_alpha(sub: _Subcommands) -> None:
    p = sub.add_parser(
        "fit-ridge-alpha",
        help="set manifold_ridge's proximal weight on held-out able-bodied subjects",
    )
    p.add_argument("--protocol", default="paper", metavar="{paper|FILE.toml}")
    p.add_argument("--subjects", type=_positive_int, default=3, metavar="N")
    p.add_argument("--out", default=None, metavar="FILE.json")
    p.add_argument("--config", default=None, metavar="FILE.toml")
    p.set_defaults(handler=_cmd_fit_ridge_alpha)


def _add_evaluate(sub: _Subcommands) -> None:
    p = sub.add_parser(
        "evaluate", help="run the paper's protocol (or adapt over a recording) and report"
    )
    p.add_argument("--protocol", default="paper", metavar="{paper|FILE.toml}")
    p.add_argument("--subjects", type=_positive_int, default=9, metavar="N")
    p.add_argument("--seed", type=_nonneg_int, default=0, metavar="S")
    p.add_argument(
        "--methods",
        default="no_replay,manifold_replay",
        metavar="a,b,...",
        help=", ".join(METHODS),
    )
    p.add_argument("--data", default=None, metavar="FILE.csv", help="a recording to adapt over")
    p.add_argument(
        "--heel-strikes",
        choices=EVALUATION_HEEL_STRIKE_NAMES,
        default=HeelStrikeSource.FORCE_PLATE.value,
        help="where heel strikes (triggers and labels) come from: the treadmill's force "
        "plate, a heel switch per foot, the hip encoders alone, or the hip encoders "
        "with a per-patient offset from a first-visit footswitch walk",
    )
    p.add_argument("--out", default="out/eval", metavar="DIR")
    p.add_argument("--config", default=None, metavar="FILE.toml")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _executor_flags(p)
    p.set_defaults(handler=_cmd_evaluate)


def _add_sweep(sub: _Subcommands) -> None:
    p = sub.add_parser(
        "sweep",
        help="the paper's parameter study (update frequency, K, learning rate), or a grid",
    )
    p.add_argument("--protocol", default="paper", metavar="{paper|FILE.toml}")
    p.add_argument(
        "--grid",
        default=None,
        metavar="FILE.toml",
        help="config keys x values, subjects, seeds, methods: DIR/results.csv, resumable",
    )
    p.add_argument("--subjects", type=_positive_int, default=None, metavar="N", help="default 3")
    p.add_argument("--seed", type=_nonneg_int, default=None, metavar="S", help="default 0")
    p.add_argument(
        "--methods",
        default="manifold_replay",
        metavar="a,b,...",
        help="methods run at every setting (e.g. no_replay_matched,manifold_replay)",
    )
    p.add_argument(
        "--heel-strikes",
        choices=EVALUATION_HEEL_STRIKE_NAMES,
        default=HeelStrikeSource.FORCE_PLATE.value,
    )
    p.add_argument(
        "--study",
        choices=("all", "frequency", "K", "lr"),
        default="all",
        help="run one study only: update frequency, replay number K or learning rate",
    )
    p.add_argument("--out", default="out/sweep", metavar="DIR")
    p.add_argument("--config", default=None, metavar="FILE.toml")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _executor_flags(p)
    p.set_defaults(handler=_cmd_sweep)


def _add_trial(sub: _Subcommands) -> None:
    p = sub.add_parser(
        "trial", help="run one trial in real time (simulated exoskeleton, or the CAN device)"
    )
    p.add_argument(
        "--device",
        choices=DEVICE_NAMES,
        default=None,
        help="override the config's device (default: the config's, 'sim')",
    )
    p.add_argument(
        "--population",
        choices=("able-bodied", "hemiplegic"),
        default="hemiplegic",
        help="the simulated patient (device sim only)",
    )
    p.add_argument("--subject-seed", type=_nonneg_int, default=0, metavar="N")
    p.add_argument("--task", choices=TASK_NAMES, required=True)
    p.add_argument("--speed", type=_positive_float, required=True, metavar="M_S")
    p.add_argument("--incline", type=float, default=None, metavar="DEG")
    p.add_argument("--duration", type=_positive_float, required=True, metavar="S")
    p.add_argument("--no-adapt", action="store_true", help="run the baseline model unchanged")
    p.add_argument("--no-replay", action="store_true", help="adapt without replay")
    p.add_argument(
        "--heel-strikes",
        choices=HEEL_STRIKE_NAMES,
        default=None,
        help="where heel strikes come from (kinematic: the hip encoders alone; default: the "
        "config's [heel_strikes] source)",
    )
    p.add_argument(
        "--transparent",
        action="store_true",
        help="estimate and adapt, command no torque (check the estimate before assisting)",
    )
    p.add_argument("--note", default="", help="a free-text note kept in the recording")
    p.add_argument(
        "--events",
        default=None,
        metavar="FILE.toml",
        help="what the simulated patient does, [[events]] with at_s, kind (stop, walk, trip, "
        "speed) and speed_mps (device sim only)",
    )
    p.add_argument(
        "--assist-gating",
        choices=("on", "off"),
        default=None,
        help="assistance follows the patient: none while standing, less while unsure "
        "(default: the config's [assist] enabled)",
    )
    p.add_argument("--out", required=True, metavar="FILE.mcap")
    p.add_argument("--config", default=None, metavar="FILE.toml")
    p.set_defaults(handler=_cmd_trial)


def _add_bench(sub: _Subcommands) -> None:
    p = sub.add_parser("bench", help="measure inference, updates, the loop and evaluation speed")
    p.add_argument("--out", default="out/bench", metavar="DIR")
    p.add_argument(
        "--loop-s",
        type=_positive_float,
        default=60.0,
        metavar="S",
        help="length of the real-time loop run (default 60)",
    )
    p.add_argument("--eval-subjects", type=_positive_int, default=4, metavar="N")
    p.add_argument(
        "--load",
        type=_nonneg_int,
        default=2,
        metavar="N",
        help="run the loop again beside N CPU hogs of its own (default 2; 0: not)",
    )
    p.add_argument(
        "--serve-s",
        type=_nonneg_float,
        default=60.0,
        metavar="S",
        help="a trial of S s through hipexo serve under status requests (default 60; 0: not)",
    )
    p.add_argument("--serve-parallel", type=_positive_int, default=200, metavar="N")
    p.add_argument(
        "--only",
        choices=("storage",),
        default=None,
        help="measure one section alone and update it in bench.json",
    )
    p.add_argument("--config", default=None, metavar="FILE.toml")
    p.set_defaults(handler=_cmd_bench)


def _add_serve(sub: _Subcommands) -> None:
    p = sub.add_parser("serve", help="the clinic server (API; simulated exoskeleton)")
    p.add_argument("--config", default=None, metavar="FILE")
    p.add_argument(
        "--data-dir",
        default=None,
        metavar="DIR",
        help="database, recordings and token (default: the repository root)",
    )
    p.add_argument("--api-port", type=_positive_int, default=8000, metavar="N")
    p.add_argument("--dashboard-port", type=_positive_int, default=8080, metavar="N")
    p.add_argument(
        "--new-database",
        action="store_true",
        help="start on a new, empty database although the recordings folder holds "
        "recordings of a lost one (they are moved aside, untouched)",
    )
    p.set_defaults(handler=_cmd_serve)


def _add_backup(sub: _Subcommands) -> None:
    p = sub.add_parser(
        "backup", help="archive the database (online, while serve runs) and the recordings"
    )
    p.add_argument("--out", required=True, metavar="FILE.tar")
    p.add_argument("--data-dir", default=None, metavar="DIR", help="as for serve")
    p.add_argument("--config", default=None, metavar="FILE", help="as for serve")
    p.set_defaults(handler=_cmd_backup)


def _add_report(sub: _Subcommands) -> None:
    p = sub.add_parser("report", help="a visit's report as PDF (read-only; works while serve runs)")
    p.add_argument("--session", type=_positive_int, required=True, metavar="N")
    p.add_argument("--out", required=True, metavar="FILE.pdf")
    p.add_argument("--html", default=None, metavar="FILE.html", help="also write it as HTML")
    p.add_argument("--data-dir", default=None, metavar="DIR", help="as for serve")
    p.add_argument("--config", default=None, metavar="FILE", help="as for serve")
    p.set_defaults(handler=_cmd_report)


def _add_restore(sub: _Subcommands) -> None:
    p = sub.add_parser("restore", help="restore a backup archive into an empty data dir")
    p.add_argument("file", metavar="FILE.tar")
    p.add_argument("--data-dir", default=None, metavar="DIR", help="empty or new; as for serve")
    p.add_argument("--config", default=None, metavar="FILE", help="as for serve")
    p.set_defaults(handler=_cmd_restore)


def _add_soak(sub: _Subcommands) -> None:
    p = sub.add_parser("soak", help="back-to-back simulated trials: deadlines, memory, loss")
    p.add_argument("--minutes", type=_positive_float, required=True, metavar="M")
    p.add_argument("--trial-s", type=_positive_float, default=30.0, metavar="S")
    p.add_argument("--out", default="out/soak", metavar="DIR")
    p.add_argument("--config", default=None, metavar="FILE")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(handler=_cmd_soak)


def _add_recover(sub: _Subcommands) -> None:
    p = sub.add_parser("recover", help="turn a truncated MCAP recording into a valid one")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument(
        "--out",
        default=None,
        metavar="OUT.mcap",
        help="where to write (default: FILE without .part, or FILE in place)",
    )
    p.set_defaults(handler=_cmd_recover)


def _add_sim_device(sub: _Subcommands) -> None:
    p = sub.add_parser(
        "sim-device",
        help="serve the simulated exoskeleton on socketcand 127.0.0.1:PORT until stopped",
    )
    p.add_argument("--port", type=_positive_int, required=True, metavar="N")
    p.add_argument("--population", choices=("able-bodied", "hemiplegic"), default="hemiplegic")
    p.add_argument("--subject-seed", type=_nonneg_int, default=0, metavar="N")
    p.add_argument("--task", choices=TASK_NAMES, default="LG")
    p.add_argument("--speed", type=_positive_float, default=1.0, metavar="M_S")
    p.add_argument("--incline", type=float, default=None, metavar="DEG")
    p.add_argument(
        "--power-up-turns",
        type=_turns,
        default=(0, 0),
        metavar="L,R",
        help="rotor turns each output is off after power-up, until zeroed (e.g. 1,0)",
    )
    p.add_argument(
        "--power-cycle-turns",
        type=_turns,
        default=(1, 0),
        metavar="L,R",
        help="rotor turns each output's reading jumps by when the motors are power-cycled "
        "(send the process SIGUSR1; default 1,0)",
    )
    p.add_argument(
        "--walk-between-trials",
        action="store_true",
        help="once walking, the patient walks on between trials (a treadmill kept running)",
    )
    p.add_argument(
        "--events",
        default=None,
        metavar="FILE.toml",
        help="what the patient does in each trial, by time since the motors were enabled: "
        "[[events]] with at_s, kind (stop, walk, trip, speed) and speed_mps",
    )
    p.add_argument(
        "--config", default=None, metavar="FILE", help="motor and sensor ids, CAN channel name"
    )
    p.set_defaults(handler=_cmd_sim_device)


def _add_hw(sub: _Subcommands) -> None:
    p = sub.add_parser("hw", help="bring-up of the exoskeleton hardware")
    hw = p.add_subparsers(dest="hw_command", required=True, metavar="ACTION")
    q = hw.add_parser("check", help="open the configured CAN bus and check that each motor answers")
    q.add_argument("--config", default=None, metavar="FILE")
    q.set_defaults(handler=_cmd_hw_check)


def _add_estop(sub: _Subcommands) -> None:
    p = sub.add_parser(
        "estop",
        help="press the E-STOP of the server on a data dir through its local control "
        "socket (no network, no token: the socket is the server user's only)",
    )
    p.add_argument("--data-dir", default=None, metavar="DIR", help="as for serve")
    p.add_argument("--timeout", type=_positive_float, default=2.0, metavar="S", help="default 2")
    p.set_defaults(handler=_cmd_estop)


def _add_db(sub: _Subcommands) -> None:
    p = sub.add_parser("db", help="database maintenance")
    p.add_argument("action", choices=("upgrade",))
    p.add_argument("--data-dir", default=None, metavar="DIR")
    p.set_defaults(handler=_cmd_db)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hipexo",
        description="Online personalization of a bilateral hip exoskeleton.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_simulate(sub)
    _add_train_baseline(sub)
    _add_fit_ridge_alpha(sub)
    _add_evaluate(sub)
    _add_sweep(sub)
    _add_trial(sub)
    _add_bench(sub)
    _add_serve(sub)
    _add_estop(sub)
    _add_backup(sub)
    _add_report(sub)
    _add_restore(sub)
    _add_soak(sub)
    _add_recover(sub)
    _add_sim_device(sub)
    _add_hw(sub)
    _add_db(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    # One thread per process unless told otherwise (docs/architecture.md, "Cores").
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args))
    except (UsageError, ConfigError, FileNotFoundError) as exc:
        print(f"hipexo {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hipexo {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
