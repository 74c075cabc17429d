"""Where ``evaluate`` and ``sweep`` run their work: a local process pool or a Ray cluster.

Both implement ``controller.research.evaluation.Executor``: given a study (protocol, baseline,
heel-strike source), a list of configs and method tasks (config index, subject, method),
each prepares every subject once (simulated trials and frozen features, the expensive,
method-independent part) and runs each task on it, yielding results as they finish.

- ``LocalExecutor``: one job per subject in a ``spawn`` process pool; a job prepares its
  subject and runs all of that subject's tasks, so nothing large crosses processes.
- ``RayExecutor``: the baseline and each subject's preparation go into Ray's object
  store once (``ray.put`` / one preparation task per subject) and every (subject,
  method, config) task reads them from there, zero-copy for the numpy arrays, on any
  node of the cluster. Workers need hipexo installed (the same version) but no model
  files: the baseline travels through the object store.

A task that fails is retried once; a second failure raises ``ExecutorError`` naming the
task. Ray is an optional extra (``pip install -e '.[cluster]'``) imported only here and
only when a ``RayExecutor`` starts. On this machine every Ray process binds 127.0.0.1
(``_node_ip_address``), without a dashboard and with usage statistics off.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import traceback
from collections.abc import Iterator, Sequence
from types import TracebackType
from typing import Any

from controller.core.config import Config
from controller.research.evaluation import (
    Baseline,
    ExecutorError,
    MethodResult,
    MethodTask,
    PreparedSubject,
    Study,
    _init_worker,
    _work,
    load_profiles,
    run_prepared,
)

EXECUTORS = ("local", "ray")

Job = tuple[int, tuple[MethodTask, ...]]


def _jobs(tasks: Sequence[MethodTask]) -> list[Job]:
    by_subject: dict[int, list[MethodTask]] = {}
    for t in tasks:
        by_subject.setdefault(t.subject, []).append(t)
    return [(s, tuple(ts)) for s, ts in by_subject.items()]


def _describe_job(job: Job) -> str:
    subject, tasks = job
    methods = sorted({t.method for t in tasks})
    cells = sorted({t.cell for t in tasks})
    return f"subject {subject} (methods {', '.join(methods)}; cells {cells})"


def _safe_work(job: Job) -> tuple[Job, list[MethodResult] | None, str]:
    """``_work`` in a pool worker, with its failure handed back instead of raised."""
    try:
        return job, _work(job), ""
    except Exception as exc:
        return job, None, "".join(traceback.format_exception_only(exc)).strip()


class LocalExecutor:
    """A process pool on this machine, one job per subject (``workers`` processes)."""

    def __init__(self, workers: int | None = None) -> None:
        if workers is not None and workers < 1:
            raise ValueError(f"workers must be a positive integer, got {workers}")
        self.workers = workers

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def run(
        self, study: Study, configs: Sequence[Config], tasks: Sequence[MethodTask]
    ) -> Iterator[MethodResult]:
        jobs = _jobs(tasks)
        if not jobs:
            return
        workers = min(len(jobs), self.workers or max(1, os.cpu_count() or 1))
        if workers == 1:
            _init_worker(study, configs)
            for job in jobs:
                yield from _retried(job, *_safe_work(job)[1:], retry=True)
            return
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, _init_worker, (study, list(configs))) as pool:
            failed: list[Job] = []
            for job, res, _err in pool.imap_unordered(_safe_work, jobs):
                if res is None:
                    failed.append(job)
                else:
                    yield from res
            for job, res, err in pool.imap_unordered(_safe_work, failed):
                yield from _retried(job, res, err, retry=False)


def _retried(job: Job, res: list[MethodResult] | None, err: str, retry: bool) -> list[MethodResult]:
    """The job's results; a failed first try is run once more (here) when ``retry``."""
    if res is None and retry:
        _job, res, err = _safe_work(job)
    if res is None:
        raise ExecutorError(f"{_describe_job(job)} failed twice: {err}")
    return res


# --- Ray ----------------------------------------------------------------------------------
#: Ray resolves a node address of 127.0.0.1 to the machine's network address (and its
#: servers then listen on every interface) unless multi-node support is off, which is
#: what this variable does on Linux too. A Ray started here for this machine alone wants
#: exactly that: every process on the loopback; so does a driver joining a cluster on
#: 127.0.0.1 (else it looks for the cluster at the network address). Ray reads it when
#: it is imported.
LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}


def _is_loopback(address: str) -> bool:
    host = address.removeprefix("ray://").rsplit(":", 1)[0].strip("[]")
    return host in ("127.0.0.1", "localhost", "::1")


def _ray(local: bool = False) -> Any:
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    if local:
        for key, value in LOOPBACK_ENV.items():
            os.environ.setdefault(key, value)
    try:
        import ray
    except ImportError:
        raise ExecutorError(
            "--executor ray needs Ray, the 'cluster' extra: pip install -e '.[cluster]'"
        ) from None
    return ray


_REMOTE: dict[str, Any] = {}


def _prepare_task(study: Study, baseline: Baseline, subject: int) -> PreparedSubject:
    import torch

    torch.set_num_threads(1)
    return study.prepare(baseline, subject)


def _run_task(
    study: Study,
    cfg: Config,
    baseline: Baseline,
    profiles: Any,
    prepared: PreparedSubject,
    task: MethodTask,
) -> MethodResult:
    import torch

    torch.set_num_threads(1)
    runs = run_prepared(
        cfg, study.protocol, baseline, profiles, prepared, task.method, study.delay_ticks
    )
    return MethodResult(
        task, runs, prepared.latents, prepared.simulated_s, prepared.heel_strike_timing
    )


def _remote(ray: Any) -> tuple[Any, Any]:
    """The two Ray remote functions, made on first use (nothing at import time)."""
    if not _REMOTE:
        opts = {"num_cpus": 1, "max_retries": 1, "retry_exceptions": True}
        _REMOTE["prepare"] = ray.remote(**opts)(_prepare_task)
        _REMOTE["run"] = ray.remote(**opts)(_run_task)
    return _REMOTE["prepare"], _REMOTE["run"]


class RayExecutor:
    """Tasks on a Ray cluster: ``address`` joins one, ``None`` starts one on this machine.

    ``subjects_in_flight`` bounds how many subjects' preparations are in the object store
    at once (default: twice the cluster's CPUs); the next subject starts as one finishes.

    Use as a context manager. Ray starts (or is joined) at the first ``run`` with tasks; a
    Ray this executor started is shut down on exit, one it joined is disconnected from, and
    one already running in this process before is left as it was.
    """

    def __init__(
        self,
        address: str | None = None,
        num_cpus: int | None = None,
        subjects_in_flight: int | None = None,
    ) -> None:
        if subjects_in_flight is not None and subjects_in_flight < 1:
            raise ValueError(f"subjects_in_flight must be >= 1, got {subjects_in_flight}")
        self.subjects_in_flight = subjects_in_flight
        if num_cpus is not None and num_cpus < 1:
            raise ValueError(f"num_cpus must be a positive integer, got {num_cpus}")
        if address is not None and num_cpus is not None:
            raise ValueError("num_cpus applies to a local Ray only, not with an address")
        self.address, self.num_cpus = address, num_cpus
        self._owned = False

    def __enter__(self) -> RayExecutor:
        return self

    def _connect(self) -> Any:
        """Start or join Ray on first use, so a run with nothing to do starts nothing."""
        ray = _ray(local=self.address is None or _is_loopback(self.address))
        if ray.is_initialized():
            joined = ray.get_runtime_context().gcs_address
            if self.address is not None and joined != self.address:
                raise ExecutorError(
                    f"this process is already connected to Ray at {joined}, not {self.address}"
                )
            return ray
        common: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": False}
        try:
            if self.address is None:
                ray.init(
                    address="local",  # a new one, never a cluster found in /tmp/ray
                    num_cpus=self.num_cpus or max(1, os.cpu_count() or 1),
                    include_dashboard=False,
                    _node_ip_address="127.0.0.1",
                    **common,
                )
            else:
                ray.init(address=self.address, **common)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = self.address or "a local Ray"
            raise ExecutorError(f"could not start or join Ray at {where}: {exc}") from None
        self._owned = True
        return ray

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._owned:
            _ray().shutdown()
            self._owned = False

    def cpus(self) -> int:
        """CPUs the cluster offers (what bounds its parallel tasks)."""
        return int(self._connect().cluster_resources().get("CPU", 0))

    def run(
        self, study: Study, configs: Sequence[Config], tasks: Sequence[MethodTask]
    ) -> Iterator[MethodResult]:
        if not tasks:
            return
        ray = self._connect()
        prepare, run = _remote(ray)
        baseline_ref = ray.put(Baseline.load(study.models_dir, study.contra_fusion))
        study_ref = ray.put(study)
        cfg_refs = [ray.put(c) for c in configs]
        profile_refs: dict[tuple[str, float], Any] = {}
        cell_profiles = []
        for c in configs:
            key = (c.resolve(c.paths.torque_profiles_dir).as_posix(), c.control.torque_limit_nm)
            if key not in profile_refs:
                profile_refs[key] = ray.put(load_profiles(c))
            cell_profiles.append(profile_refs[key])
        by_subject: dict[int, list[MethodTask]] = {}
        for t in tasks:
            by_subject.setdefault(t.subject, []).append(t)
        queue = list(by_subject)
        # Subjects in flight at once: enough to keep every CPU busy, few enough that the
        # object store holds only their preparations (each freed when its tasks are done).
        window = self.subjects_in_flight or max(2, 2 * int(ray.cluster_resources().get("CPU", 1)))
        prep_refs: dict[int, Any] = {}
        left: dict[int, int] = {}
        pending: dict[Any, MethodTask] = {}

        def submit(subject: int) -> None:
            prep_refs[subject] = prep = prepare.remote(study_ref, baseline_ref, subject)
            left[subject] = len(by_subject[subject])
            for t in by_subject[subject]:
                args = (study_ref, cfg_refs[t.cell], baseline_ref, cell_profiles[t.cell])
                pending[run.remote(*args, prep, t)] = t

        for subject in queue[:window]:
            submit(subject)
        queue = queue[window:]
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    task = pending.pop(ref)
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        msg = self._failure(ray, prep_refs[task.subject], task, exc)
                        raise ExecutorError(msg) from None
                    left[task.subject] -= 1
                    if not left[task.subject]:
                        del prep_refs[task.subject]  # frees it in the object store
                        if queue:
                            submit(queue.pop(0))
                    yield result
        finally:
            for ref in pending:
                ray.cancel(ref)

    @staticmethod
    def _failure(ray: Any, prep_ref: Any, task: MethodTask, exc: Exception) -> str:
        try:
            ray.get(prep_ref)
        except ray.exceptions.RayError:
            return f"preparing subject {task.subject} failed twice: {_cause(exc)}"
        return f"task {task.describe()} failed twice: {_cause(exc)}"


def _cause(exc: Exception) -> str:
    cause = getattr(exc, "cause", None)
    return f"{type(cause).__name__}: {cause}" if cause is not None else str(exc)


def make_executor(
    name: str, address: str | None = None, workers: int | None = None
) -> LocalExecutor | RayExecutor:
    """``--executor`` / ``--ray-address`` / ``--workers`` to an executor (a context manager)."""
    if name not in EXECUTORS:
        raise ValueError(f"unknown executor {name!r}; accepted: {', '.join(EXECUTORS)}")
    if name == "local":
        if address is not None:
            raise ValueError("--ray-address needs --executor ray (or no --executor)")
        return LocalExecutor(workers)
    if address is not None and workers is not None:
        raise ValueError("--workers sizes a local Ray only; a cluster at --ray-address has its own")
    return RayExecutor(address, workers)
