"""Typed, frozen configuration loaded from one TOML file.

Every process (controller, adaptation, server, offline tools) receives a
:class:`Config` built by :func:`load_config` and passes the relevant section
down; nothing reads settings at import time. Unknown keys and wrong types are
rejected with a message naming the key and what is accepted, so a typo in a
clinic's config never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from controller.adaptation.replay import METHODS
from controller.core.events import EventError, TrialEvent, check_sequence
from controller.core.tables import DEVICE_NAMES, HEEL_STRIKE_CONFIG_NAMES, HeelStrikeSource
from controller.core.tasks import TASK_NAMES
from controller.hardware.motor_models import MOTOR_MODELS, MitLimits, MitRanges, MotorModel

#: Repository root when running from a checkout (configs/ lives beside the packages).
REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CONFIG_PATH = REPO_ROOT / "configs" / "hipexo.toml"


class ConfigError(ValueError):
    """A config file or value is invalid; the message says which key and why."""


@dataclass(frozen=True)
class ControlConfig:
    """The 100 Hz loop and the safety envelope (docs/architecture.md, "Safety envelope")."""

    rate_hz: float = 100.0
    #: Software torque limit per joint; the AK80-9 hardware peak is 22 N·m.
    torque_limit_nm: float = 15.0
    #: Maximum change of the torque command per second.
    slew_limit_nm_per_s: float = 400.0
    #: The loop sleeps to this long before each deadline and spins the rest (0: sleep).
    deadline_spin_s: float = 0.0005
    #: Scheduling of the loop, the canary and the simulated exoskeleton (controller/
    #: realtime.py): "fifo" (SCHED_FIFO where the kernel grants it) or "other" (normal).
    rt_policy: str = "fifo"
    #: SCHED_FIFO priority: above everything at normal priority, below the kernel's own
    #: real-time threads (migration/watchdog at 99); 1..98.
    rt_priority: int = 80
    #: The core the loop is pinned to where more than one exists (-1: the last core).
    rt_cpu: int = -1
    #: Lock the loop's memory (mlockall current and future pages).
    rt_lock_memory: bool = True
    #: Where real-time is refused: the lowest nice value tried (up to 0).
    rt_fallback_nice: int = -10
    #: A loop that has not slept for longer than this is ended with zero torque.
    runaway_limit_s: float = 2.0
    #: The motors' CAN watchdog (AK80-9 "CAN timeout", 50 ms as shipped): after a gap in
    #: commands this long the motor has zeroed its torque, so the loop's command restarts
    #: from zero and fades in as at a trial's start (never a step to the old command).
    motor_watchdog_s: float = 0.05
    #: A gap in commands longer than this (a stalled controller or host) ends the trial
    #: ``faulted`` with ``controller_stall``; a controller process that has not answered
    #: the runtime's heartbeat for this long is killed (``controller_hung``).
    stall_fault_s: float = 0.25
    #: The runtime (the server, ``hipexo trial``) beats the controller process every
    #: 50 ms; silent longer than this (a stopped or hung server: no Stop, no E-STOP from
    #: its API or page) the controller fades the torque to zero and ends the trial
    #: ``faulted`` with ``supervisor_lost``.
    supervisor_timeout_s: float = 0.5


@dataclass(frozen=True)
class EstimatorConfig:
    """Causal dilated TCN (see controller/estimator/tcn.py for why these values)."""

    window_s: float = 1.0
    kernel_size: int = 5
    channels: int = 80
    dilations: tuple[int, ...] = (1, 2, 4, 8, 10)
    #: Input normalisation: angle_norm = (deg - input_offset_deg) / input_scale_deg.
    input_offset_deg: float = 15.0
    input_scale_deg: float = 20.0


@dataclass(frozen=True)
class AdaptationConfig:
    """Algorithm 1 of the paper; defaults are the paper's values unless noted."""

    method: str = "manifold_replay"
    learning_rate: float = 5e-5
    trigger_every_heel_strikes: int = 3
    cycles_per_update: int = 2
    #: Binning starts once this many adaptations have been made ("after four").
    binning_after_updates: int = 4
    rmse_low_pct: float = 2.5
    rmse_high_pct: float = 20.0
    replay_k: int = 4
    #: Grid interval on the two principal components (PCA units, degrees).
    grid_pc: float = 8.0
    #: Grid interval on cycle duration.
    grid_duration_s: float = 0.1
    #: Passes over the training set per update, in minibatches of batch_size.
    epochs_per_update: int = 1
    batch_size: int = 16
    #: Capacity of the reservoir buffer used by ``random_replay``.
    reservoir_capacity: int = 64
    #: Stability-plasticity gate (controller/adaptation/adapter.py): skip an update while the
    #: current cycles and their bin are served (RMSE below gate_floor_pct).
    gate: bool = False
    #: The gate's floor (%): the paper's rmse_low_pct, below which a bin is not replayed.
    gate_floor_pct: float = 2.5
    #: manifold_ridge's proximal weight: λ = ridge_alpha × mean diag(X̃ᵀX̃) of the
    #: solve's data. Both set by the able-bodied rule, never on patients:
    #: ``hipexo fit-ridge-alpha --out configs/models/ridge_alpha.json``
    #: (controller/research/training.py fit_ridge_alpha).
    ridge_alpha: float = 0.01
    #: manifold_ridge: a bin's statistics hold "all" the cycles that fell in it (its
    #: average, at one update's weight) or only its "newest" two.
    ridge_history: str = "all"
    seed: int = 0
    #: A head update older than this when it reaches the loop (from the moment its job
    #: left the loop) is dropped and counted: after an adaptation stall the backlog is
    #: weights for gait that has passed.
    max_update_age_s: float = 2.0


@dataclass(frozen=True)
class AssistConfig:
    """``[assist]``: assistance that follows the patient (controller/control/assist.py):
    none while they stand, less while the estimate is unsure, back after confident
    strides. Thresholds were set on the development seed of ``paper-events`` (seed 0)
    and checked on held-out seeds (README, "Patients who stop")."""

    #: Gate the torque by walking state and confidence (False: assist whatever the patient does).
    enabled: bool = True
    #: Both hips still - each one's range below still_range_deg over this window and,
    #: on a zeroed visit, its mean within still_posture_deg of the standing zero: standing.
    still_window_s: float = 0.25
    still_range_deg: float = 5.0
    still_posture_deg: float = 6.0
    #: Without zeroing the posture is unknown: the range alone, over a longer window.
    still_window_unzeroed_s: float = 0.4
    still_range_unzeroed_deg: float = 4.0
    #: No heel strike for this many recent strides: not walking.
    step_gap_factor: float = 1.6
    #: A gap between heel strikes longer than this is no stride (a pause).
    max_stride_s: float = 4.0
    #: Confident strides before assistance returns (after a stop or an unsure stride).
    confident_strides: int = 2
    #: A stride whose estimate, less its mean offset from the stride's own backward labels,
    #: spreads by more than this (SD, % of the cycle; steady walking: 1-3 %) is not confident.
    stride_spread_pct: float = 10.0
    #: Unsure: the estimate disagrees with the stride clock by this much (% of the cycle) ...
    disagree_pct: float = 25.0
    #: ... or the hip is this far from every angle the patient's recent strides had within a
    #: few percent of the estimated phase.
    residual_deg: float = 6.0
    #: Assistance while unsure, as a fraction of the profile.
    reduced_scale: float = 0.25
    #: Fading out (when the patient stops) and back in, s.
    fade_out_s: float = 0.15
    fade_in_s: float = 0.5


@dataclass(frozen=True)
class SimEventConfig:
    """One ``[[sim.events]]`` entry: what the simulated patient does at trial time
    ``at_s`` (controller/core/events.py)."""

    at_s: float
    kind: str
    speed_mps: float = 0.0


@dataclass(frozen=True)
class SimConfig:
    """``[sim]``: the simulated exoskeleton (``device = "sim"``)."""

    #: What the simulated patient does in every trial, by trial time (stop, walk, trip,
    #: speed; controller/core/events.py). A test or a demonstration can also make the
    #: patient stop or walk now, through the API (``POST /api/sim/patient``).
    events: tuple[SimEventConfig, ...] = ()

    def trial_events(self) -> tuple[TrialEvent, ...]:
        return check_sequence(
            [TrialEvent(e.at_s, e.kind, e.speed_mps) for e in self.events], "sim.events"
        )


#: Values of ``adaptation.ridge_history``.
RIDGE_HISTORIES = ("newest", "all")


@dataclass(frozen=True)
class PathsConfig:
    models_dir: str = "configs/models"
    torque_profiles_dir: str = "configs/torque_profiles"
    protocols_dir: str = "configs/protocols"
    recordings_dir: str = "recordings"


#: Values a ``[can]`` extra keyword may take (passed to ``can.Bus`` unchanged).
CanOption = str | int | float | bool


@dataclass(frozen=True)
class CanConfig:
    """The CAN bus of ``device = "can"``, named as python-can names its interfaces.

    ``interface``, ``channel`` and ``bitrate`` are python-can's own keywords; every other
    key of the ``[can]`` table (e.g. socketcand's ``host`` and ``port``, or
    ``receive_own_messages``) is kept in :attr:`options` and passed to ``can.Bus``
    unchanged. This is the only table that accepts keys it does not know, because
    python-can's interfaces each take their own.
    """

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000
    options: dict[str, CanOption] = field(default_factory=dict)

    def bus_kwargs(self) -> dict[str, CanOption]:
        """The keyword arguments of ``can.Bus`` for this bus."""
        return {
            "interface": self.interface,
            "channel": self.channel,
            "bitrate": self.bitrate,
            **self.options,
        }


#: MIT-mode range tables that ship with hipexo, one per motor model (by the model's
#: name); a config adds its own under ``[motors.ranges.NAME]``.
FIRMWARE_RANGES: dict[str, MitRanges] = {name: m.ranges for name, m in MOTOR_MODELS.items()}


@dataclass(frozen=True)
class MotorsConfig:
    """The two hip motors on the CAN bus (``device = "can"``; the simulator uses the ids too)."""

    left_id: int = 1
    right_id: int = 2
    #: Sign per side (left, right) from motor position/torque to hip flexion: -1.0 for a
    #: motor mounted the other way. Check it with ``direction_check`` at bring-up.
    direction: tuple[float, ...] = (1.0, 1.0)
    #: The motor model, a key of :data:`~controller.hardware.motor_models.MOTOR_MODELS`:
    #: its MIT-mode ranges and gear ratio.
    model: str = "ak80-9"
    #: Rotor turns per output turn; 0: the model's (AK80-9: 9). One rotor turn is the
    #: position ambiguity of the output after power-up (360/9 = 40 deg), hence zeroing at
    #: every donning. A value other than the model's is refused (the gear is built in).
    gear_ratio: float = 0.0
    #: Name of the MIT-mode range table: a key of ``FIRMWARE_RANGES`` or of ``ranges``;
    #: empty: the model's own table.
    firmware: str = ""
    #: How long a motor may take to answer one frame. 5 ms: a reply takes a fraction of
    #: a millisecond at 1 Mbit/s; the margin covers a user-space bridge (socketcand) and
    #: stays within half of a 10 ms tick.
    reply_timeout_s: float = 0.005
    #: Largest |hip angle| (deg) accepted at power-up with the patient standing, from the
    #: standing zero: half a rotor turn (360 / 9 / 2 = 20 deg), so an output off by a whole
    #: rotor turn (40 deg) is always caught and normal standing posture never is.
    standing_tolerance_deg: float = 20.0
    #: Firmware range tables defined in this config, by name.
    ranges: dict[str, MitRanges] = field(default_factory=dict)

    @property
    def ids(self) -> tuple[int, int]:
        return (self.left_id, self.right_id)

    def motor_model(self) -> MotorModel:
        """The table of the configured ``model``."""
        if self.model not in MOTOR_MODELS:
            raise ConfigError(
                f"motors.model {self.model!r} is no motor model hipexo knows; "
                f"accepted: {', '.join(sorted(MOTOR_MODELS))}"
            )
        return MOTOR_MODELS[self.model]

    def firmware_ranges(self) -> MitRanges:
        """The range table ``firmware`` names (config tables first, then shipped ones);
        with no ``firmware``, the model's own."""
        if not self.firmware:
            return self.motor_model().ranges
        table = {**FIRMWARE_RANGES, **self.ranges}
        if self.firmware not in table:
            raise ConfigError(
                f"motors.firmware {self.firmware!r} names no range table; "
                f"accepted: {', '.join(sorted(table))} (or add [motors.ranges.{self.firmware}])"
            )
        return table[self.firmware]

    def gear(self) -> float:
        """Rotor turns per output turn: ``gear_ratio``, or the model's when it is 0."""
        return self.gear_ratio or self.motor_model().gear_ratio

    def limits(self) -> MitLimits:
        """What the MIT-mode codec takes: the firmware's ranges with the model's gear."""
        try:
            return MitLimits.of(self.firmware_ranges(), self.gear())
        except ValueError as exc:
            name = self.firmware or self.model
            raise ConfigError(f"motors firmware {name!r}: {exc}") from exc


@dataclass(frozen=True)
class HeelStrikesConfig:
    """Heel-strike source and the CAN ids of the foot sensors (standard 11-bit ids).

    ``left_id``/``right_id`` carry a force-plate treadmill bridge's heel-strike events;
    ``footswitch_left_id``/``footswitch_right_id`` a heel switch (FSR insole) per foot,
    sending heel contact on/off (frame layouts in :mod:`controller.hardware.sensors`).
    Ids above 0x700 lose arbitration to the motor exchange, so sensor traffic never
    delays a torque command.

    ``contralateral_fusion`` (``kinematic`` only): label each heel strike by fusing the
    hip flexion maximum with the other hip's extension maximum
    (:func:`controller.control.gait_events.refine_heel_strikes`, fitted on able-bodied data).
    Off by default: on the emulated hemiplegic cohort the able-bodied timing between
    the two hips does not hold and the fused labels are worse (README, ablations).
    """

    #: A :class:`~controller.core.tables.HeelStrikeSource`, TOML-spelt (``force_plate``).
    source: str = HeelStrikeSource.FORCE_PLATE.config_name
    left_id: int = 0x701
    right_id: int = 0x702
    footswitch_left_id: int = 0x703
    footswitch_right_id: int = 0x704
    contralateral_fusion: bool = False


@dataclass(frozen=True)
class ClinicConfig:
    """Clinical limits of the clinic server: what the API and the page accept for a trial.

    Defaults are the ranges the simulated patients are validated on (the paper's treadmill
    protocol: level ground 0.2-1.4 m/s, ramps 0.4-1.0 m/s at up to 10 deg). A clinic may
    narrow them for its patients; they never widen the controller's safety envelope
    (``torque_limit_nm`` must be <= ``[control] torque_limit_nm``).
    """

    #: (min, max) treadmill speed per task, m/s: one ``<task>_speed_mps`` per task of
    #: :mod:`controller.core.tasks` (:meth:`speed_field`).
    lg_speed_mps: tuple[float, ...] = (0.2, 1.4)
    ra_speed_mps: tuple[float, ...] = (0.4, 1.0)
    rd_speed_mps: tuple[float, ...] = (0.4, 1.0)
    #: Largest ramp incline magnitude, degrees (a ramp needs an incline above 0).
    incline_limit_deg: float = 10.0
    #: Longest trial; the runtime stops a trial at this length.
    max_trial_s: float = 4 * 3600.0
    #: Torque limit per joint for clinic trials, N·m.
    torque_limit_nm: float = 15.0

    @staticmethod
    def speed_field(task: str) -> str:
        """The field (and ``[clinic]`` key) of a task's speed limits: ``lg_speed_mps``."""
        return f"{task.lower()}_speed_mps"

    def speed_limits(self, task: str) -> tuple[float, float]:
        """(min, max) speed of a task, m/s; ValueError naming the tasks for an unknown one."""
        if task not in TASK_NAMES:
            raise ValueError(f"task must be one of {', '.join(TASK_NAMES)}, got {task!r}")
        lo, hi = getattr(self, self.speed_field(task))
        return (lo, hi)


@dataclass(frozen=True)
class StorageConfig:
    """Free space the clinic server keeps for its data dir (read by ``hipexo serve``).

    A trial starts only when the recordings folder has ``min_free_mb`` plus what the
    longest trial (``[clinic] max_trial_s``) records at ``recording_kb_per_s``; the
    server also keeps a ``reserve_mb`` file there, released when a write fails, so the
    outcome of a trial cut short by a full disk can still be stored.
    """

    #: Free space left over after the longest trial, MB.
    min_free_mb: float = 64.0
    #: What a trial's recording grows by, kB/s (measured: about 15 kB/s; margin above).
    recording_kb_per_s: float = 40.0
    #: Space held back for storing an outcome when the disk fills, MB (0: none).
    reserve_mb: float = 8.0
    #: How long a SQLite write waits for another writer's lock before it fails, s (its
    #: busy timeout). A trial's Stop waits this long once; then the outcome is kept in its
    #: sidecar and stored when the lock is gone.
    database_busy_timeout_s: float = 5.0


@dataclass(frozen=True)
class Config:
    #: ``"sim"``: the simulated exoskeleton; ``"can"``: two AK80-9 on the ``[can]`` bus.
    device: str = "sim"
    can: CanConfig = field(default_factory=CanConfig)
    motors: MotorsConfig = field(default_factory=MotorsConfig)
    heel_strikes: HeelStrikesConfig = field(default_factory=HeelStrikesConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    adaptation: AdaptationConfig = field(default_factory=AdaptationConfig)
    assist: AssistConfig = field(default_factory=AssistConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    paths: PathsConfig = field(default_factory=PathsConfig)
    clinic: ClinicConfig = field(default_factory=ClinicConfig)
    storage: StorageConfig = field(default_factory=StorageConfig)

    def resolve(self, relative: str) -> Path:
        """Resolve a path from the config relative to the repository root."""
        path = Path(relative)
        return path if path.is_absolute() else REPO_ROOT / path


T = TypeVar("T")


def _coerce(value: Any, annotation: Any, key: str) -> Any:
    origin = typing.get_origin(annotation)
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ConfigError(f"[{key}] must be a table, got {type(value).__name__}")
        return _build(typing.cast(type[Any], annotation), value, key)
    if origin is dict:
        (_key_type, item_type) = typing.get_args(annotation)
        if not isinstance(value, dict):
            raise ConfigError(f"[{key}] must be a table, got {type(value).__name__}")
        return {str(k): _coerce(v, item_type, f"{key}.{k}") for k, v in value.items()}
    if origin is tuple:
        (item_type, _ellipsis) = typing.get_args(annotation)
        if not isinstance(value, list):
            raise ConfigError(f"{key} must be a list of {item_type.__name__}")
        return tuple(_coerce(v, item_type, f"{key}[]") for v in value)
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key} must be a number, got {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} must be an integer, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {value!r}")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {value!r}")
        return value
    if isinstance(annotation, types.UnionType):
        allowed = typing.get_args(annotation)
        if not isinstance(value, allowed):
            names = " or ".join(t.__name__ for t in allowed)
            raise ConfigError(f"{key} must be a {names}, got {type(value).__name__}")
        return value
    raise ConfigError(f"{key}: unsupported config type {annotation!r}")


def _build(cls: type[T], data: dict[str, Any], prefix: str = "") -> T:
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    if cls is CanConfig:
        # python-can keywords of the chosen interface: everything [can] does not name.
        named = known - {"options"}
        extra = {k: v for k, v in data.items() if k not in named}
        data = {k: v for k, v in data.items() if k in named}
        for k, v in extra.items():
            _coerce(v, CanOption, f"{prefix}.{k}")
        if extra:
            data["options"] = extra
    unknown = sorted(set(data) - known)
    if unknown:
        where = f"[{prefix}]" if prefix else "top level"
        raise ConfigError(
            f"unknown config key(s) {', '.join(unknown)} in {where}; "
            f"accepted: {', '.join(sorted(known))}"
        )
    kwargs = {
        name: _coerce(value, hints[name], f"{prefix}.{name}" if prefix else name)
        for name, value in data.items()
    }
    return cls(**kwargs)


def config_from_dict(data: dict[str, Any]) -> Config:
    cfg = _build(Config, data)
    validate(cfg)
    return cfg


def load_config(path: str | Path | None = None) -> Config:
    """Load and validate a TOML config; ``None`` loads the shipped default."""
    path = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    if not path.exists():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path} is not valid TOML: {exc}") from exc
    return config_from_dict(data)


def _validate_clinic(cfg: Config) -> None:
    c = cfg.clinic
    for task in TASK_NAMES:
        name = c.speed_field(task)
        limits = getattr(c, name)
        if len(limits) != 2 or not 0 < limits[0] <= limits[1]:
            raise ConfigError(f"clinic.{name} must be [min, max] with 0 < min <= max, got {limits}")
    if not 0 < c.incline_limit_deg <= 15.0:
        raise ConfigError(f"clinic.incline_limit_deg must be in (0, 15], got {c.incline_limit_deg}")
    if not c.max_trial_s > 0:
        raise ConfigError(f"clinic.max_trial_s must be positive, got {c.max_trial_s}")
    if not 0 < c.torque_limit_nm <= cfg.control.torque_limit_nm:
        raise ConfigError(
            "clinic.torque_limit_nm must be in (0, control.torque_limit_nm = "
            f"{cfg.control.torque_limit_nm}], got {c.torque_limit_nm}"
        )


def validate(cfg: Config) -> None:
    """Cross-field checks that types alone cannot express."""
    _validate_clinic(cfg)
    st = cfg.storage
    for name in ("min_free_mb", "recording_kb_per_s", "reserve_mb"):
        if not getattr(st, name) >= 0:
            raise ConfigError(f"storage.{name} must be >= 0, got {getattr(st, name)}")
    if not 0 < st.database_busy_timeout_s <= 600:
        raise ConfigError(
            "storage.database_busy_timeout_s must be in (0, 600] s, "
            f"got {st.database_busy_timeout_s}"
        )
    if cfg.device not in DEVICE_NAMES:
        raise ConfigError(f"device must be one of {', '.join(DEVICE_NAMES)}, got {cfg.device!r}")
    _validate_can(cfg.can)
    _validate_motors(cfg.motors)
    _validate_heel_strikes(cfg.heel_strikes, cfg.motors)
    if not 0 < cfg.control.torque_limit_nm <= 22.0:
        raise ConfigError(
            "control.torque_limit_nm must be in (0, 22] N·m (AK80-9 peak), "
            f"got {cfg.control.torque_limit_nm}"
        )
    if cfg.control.rate_hz <= 0:
        raise ConfigError("control.rate_hz must be positive")
    _validate_realtime(cfg.control)
    _validate_stalls(cfg.control)
    _validate_assist(cfg.assist)
    try:
        cfg.sim.trial_events()
    except EventError as exc:
        raise ConfigError(str(exc)) from None
    est = cfg.estimator
    if est.kernel_size < 2 or not est.dilations or min(est.dilations) < 1:
        raise ConfigError("estimator.kernel_size must be >= 2 and dilations positive integers")
    rf = 1 + (est.kernel_size - 1) * sum(est.dilations)
    window = round(est.window_s * cfg.control.rate_hz) + 1
    if rf != window:
        raise ConfigError(
            f"estimator receptive field is {rf} samples but the window is {window} samples "
            f"({est.window_s} s at {cfg.control.rate_hz} Hz, both ends included); "
            "choose kernel_size and dilations so that 1 + (kernel_size-1)*sum(dilations) "
            "equals the window"
        )
    ad = cfg.adaptation
    if ad.method not in METHODS:
        raise ConfigError(f"adaptation.method must be one of {', '.join(METHODS)}")
    if not 0 <= ad.rmse_low_pct < ad.rmse_high_pct:
        raise ConfigError("adaptation.rmse_low_pct must be >= 0 and below rmse_high_pct")
    if not 0 < ad.gate_floor_pct < ad.rmse_high_pct:
        raise ConfigError(
            f"adaptation.gate_floor_pct must be in (0, rmse_high_pct), got {ad.gate_floor_pct}"
        )
    if not (math.isfinite(ad.max_update_age_s) and 0.1 <= ad.max_update_age_s <= 60.0):
        raise ConfigError(
            "adaptation.max_update_age_s must be in [0.1, 60] s (an update's age when it "
            f"reaches the loop), got {ad.max_update_age_s}"
        )
    if ad.replay_k < 0 or ad.trigger_every_heel_strikes < 1 or ad.cycles_per_update < 1:
        raise ConfigError("adaptation.replay_k >= 0, trigger and cycles_per_update >= 1")
    if ad.grid_pc <= 0 or ad.grid_duration_s <= 0:
        raise ConfigError("adaptation grid intervals must be positive")
    if not ad.ridge_alpha > 0:
        raise ConfigError(f"adaptation.ridge_alpha must be positive, got {ad.ridge_alpha}")
    if ad.ridge_history not in RIDGE_HISTORIES:
        raise ConfigError(
            f"adaptation.ridge_history must be one of {', '.join(RIDGE_HISTORIES)}, "
            f"got {ad.ridge_history!r}"
        )


def _validate_realtime(c: ControlConfig) -> None:
    if c.rt_policy not in ("fifo", "other"):
        raise ConfigError(f"control.rt_policy must be 'fifo' or 'other', got {c.rt_policy!r}")
    if not 1 <= c.rt_priority <= 98:
        raise ConfigError(
            f"control.rt_priority must be in 1..98 (99 is the kernel's own), got {c.rt_priority}"
        )
    if c.rt_cpu < -1:
        raise ConfigError(f"control.rt_cpu must be a core index or -1 (the last), got {c.rt_cpu}")
    if not -20 <= c.rt_fallback_nice <= 0:
        raise ConfigError(f"control.rt_fallback_nice must be in -20..0, got {c.rt_fallback_nice}")
    period = 1.0 / c.rate_hz
    if not (math.isfinite(c.runaway_limit_s) and 5 * period <= c.runaway_limit_s <= 10.0):
        raise ConfigError(
            f"control.runaway_limit_s must be in [{5 * period:g}, 10] s (at least five "
            f"periods), got {c.runaway_limit_s}"
        )


def _validate_assist(a: AssistConfig) -> None:
    positive = (
        "still_window_s",
        "still_range_deg",
        "still_posture_deg",
        "still_window_unzeroed_s",
        "still_range_unzeroed_deg",
        "step_gap_factor",
        "max_stride_s",
        "stride_spread_pct",
        "disagree_pct",
        "residual_deg",
        "fade_out_s",
        "fade_in_s",
    )
    for name in positive:
        value = getattr(a, name)
        if not (math.isfinite(value) and value > 0):
            raise ConfigError(f"assist.{name} must be a positive number, got {value}")
    if not 0.0 <= a.reduced_scale <= 1.0:
        raise ConfigError(f"assist.reduced_scale must be in [0, 1], got {a.reduced_scale}")
    if not 0 <= a.confident_strides <= 10:
        raise ConfigError(f"assist.confident_strides must be in 0..10, got {a.confident_strides}")
    if a.fade_out_s > 0.5:
        raise ConfigError(
            f"assist.fade_out_s must be at most 0.5 s (zero torque within 0.5 s of the last "
            f"step), got {a.fade_out_s}"
        )
    if a.step_gap_factor < 1.2:
        raise ConfigError(
            f"assist.step_gap_factor must be at least 1.2 strides, got {a.step_gap_factor}"
        )


def _validate_stalls(c: ControlConfig) -> None:
    period_s = 1.0 / c.rate_hz
    if not (math.isfinite(c.motor_watchdog_s) and 2 * period_s <= c.motor_watchdog_s <= 1.0):
        raise ConfigError(
            f"control.motor_watchdog_s must be in [{2 * period_s:g}, 1] s (two ticks to the "
            f"motors' CAN timeout), got {c.motor_watchdog_s}"
        )
    if not (math.isfinite(c.stall_fault_s) and c.motor_watchdog_s < c.stall_fault_s <= 10.0):
        raise ConfigError(
            "control.stall_fault_s must be longer than control.motor_watchdog_s "
            f"({c.motor_watchdog_s} s) and at most 10 s, got {c.stall_fault_s}"
        )
    beat_s = 0.05  # the runtime's beat (controller.runtime.runtime.SUPERVISE_PERIOD_S)
    if not (math.isfinite(c.supervisor_timeout_s) and 3 * beat_s <= c.supervisor_timeout_s <= 10.0):
        raise ConfigError(
            f"control.supervisor_timeout_s must be in [{3 * beat_s:g}, 10] s (at least three "
            f"of the runtime's {beat_s * 1e3:.0f} ms beats), got {c.supervisor_timeout_s}"
        )


#: Largest standard (11-bit) CAN id.
_MAX_STANDARD_ID = 0x7FF
#: Arbitration id of the host and of mini-cheetah-lineage replies (ak80_9.DEFAULT_HOST_ID).
_HOST_ID = 0
#: Truth frames of the simulated device (controller.hardware.sensors.DEFAULT_TRUTH_ID).
_SIM_TRUTH_ID = 0x710


def _validate_can(can: CanConfig) -> None:
    if not can.interface:
        raise ConfigError("can.interface must name a python-can interface, e.g. 'socketcan'")
    if not can.channel:
        raise ConfigError("can.channel must name a channel, e.g. 'can0'")
    if can.bitrate <= 0:
        raise ConfigError(f"can.bitrate must be positive (e.g. 1000000), got {can.bitrate}")
    for name in can.options:
        if not name.isidentifier():
            raise ConfigError(f"can.{name} is not a python-can keyword name")


def _validate_motors(m: MotorsConfig) -> None:
    for name, value in (("left_id", m.left_id), ("right_id", m.right_id)):
        if not 1 <= value <= 0xFF:
            raise ConfigError(f"motors.{name} must be a motor CAN id in 1..255, got {value}")
    if m.left_id == m.right_id:
        raise ConfigError(f"motors.left_id and motors.right_id must differ, both are {m.left_id}")
    if len(m.direction) != 2 or any(d not in (1.0, -1.0) for d in m.direction):
        raise ConfigError(
            f"motors.direction must be [left, right], each 1.0 or -1.0, got {list(m.direction)}"
        )
    model = m.motor_model()
    if not (math.isfinite(m.gear_ratio) and m.gear_ratio >= 0):
        raise ConfigError(
            f"motors.gear_ratio must be positive (or 0: the model's), got {m.gear_ratio}"
        )
    if m.gear_ratio and m.gear_ratio != model.gear_ratio:
        raise ConfigError(
            f"motors.gear_ratio {m.gear_ratio} is not the {model.name}'s {model.gear_ratio}:1 "
            "(the gear is built into the motor); leave it out or set the model's"
        )
    if not (math.isfinite(m.reply_timeout_s) and 0 < m.reply_timeout_s <= 0.05):
        raise ConfigError(
            f"motors.reply_timeout_s must be in (0, 0.05] s (a tick is 10 ms), "
            f"got {m.reply_timeout_s}"
        )
    if not (math.isfinite(m.standing_tolerance_deg) and m.standing_tolerance_deg > 0):
        raise ConfigError(
            f"motors.standing_tolerance_deg must be positive, got {m.standing_tolerance_deg}"
        )
    m.limits()  # every range finite and > 0


def _validate_heel_strikes(h: HeelStrikesConfig, m: MotorsConfig) -> None:
    if h.source not in HEEL_STRIKE_CONFIG_NAMES:
        raise ConfigError(
            f"heel_strikes.source must be one of {', '.join(HEEL_STRIKE_CONFIG_NAMES)}, "
            f"got {h.source!r}"
        )
    ids = {
        "left_id": h.left_id,
        "right_id": h.right_id,
        "footswitch_left_id": h.footswitch_left_id,
        "footswitch_right_id": h.footswitch_right_id,
    }
    for name, value in ids.items():
        if not 0 <= value <= _MAX_STANDARD_ID:
            raise ConfigError(
                f"heel_strikes.{name} must be a standard CAN id in 0..0x7FF, got {value:#x}"
            )
        if value in (_HOST_ID, _SIM_TRUTH_ID, m.left_id, m.right_id):
            raise ConfigError(
                f"heel_strikes.{name} = {value:#x} collides with the host id 0, a motor id "
                f"({m.left_id}, {m.right_id}) or the simulator's truth id {_SIM_TRUTH_ID:#x}"
            )
    if len(set(ids.values())) != len(ids):
        raise ConfigError(f"heel_strikes ids must be distinct, got {ids}")
