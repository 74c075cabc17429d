"""The safety envelope between the estimate and the motors (docs/architecture.md).

Every torque the loop sends passes :class:`TorqueGuard`: it is clamped to the
configured limit, slew-limited, faded to zero while inputs are bad, and held at zero
once a fault latches. :class:`InputGuard` decides, per side and tick, whether an
encoder sample may reach the estimator: non-finite, out-of-range, stale (no fresh
reply) and frozen (bit-identical for too long while walking) samples never do.

Policy for bad input, per side: hold the last good estimate for up to ``hold_s``
while the torque fades to zero over ``fade_s``; past ``fault_after_s`` of continuous
bad input the guard latches a fault and the trial ends at zero torque.

Where a torque is commanded at all - the 100 Hz loop and the bring-up's direction check -
it goes through a :class:`TorqueGuard` built by :meth:`TorqueGuard.from_config`: its limit
is the lower of ``[clinic] torque_limit_nm`` and ``[control] torque_limit_nm``
(:func:`torque_limit_nm`). After a gap in commands longer than the motors' CAN watchdog
the motors have zeroed their torque; :meth:`TorqueGuard.restart` makes the command start
from zero again and fade in as at a trial's start, because the slew limit alone (4 N·m
per tick at 400 N·m/s) would still let the motor jump from zero to the old command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from controller.core.config import Config


def torque_limit_nm(cfg: Config) -> float:
    """The torque limit that holds wherever a torque is commanded: the lower of the
    clinic's and the controller's (a clinic narrows the envelope, never widens it)."""
    return min(cfg.clinic.torque_limit_nm, cfg.control.torque_limit_nm)


class InputStatus(StrEnum):
    OK = "ok"
    NON_FINITE = "non_finite"
    OUT_OF_RANGE = "out_of_range"
    STALE = "stale"
    FROZEN = "frozen"


@dataclass(frozen=True)
class InputLimits:
    #: Physiological hip flexion range with margin (walking spans about -25..+60 deg).
    min_deg: float = -60.0
    max_deg: float = 130.0
    #: A reply older than this is stale (two ticks).
    stale_s: float = 0.02
    #: Bit-identical readings for this long while the other hip moves mean a frozen encoder.
    frozen_s: float = 0.5
    fault_after_s: float = 0.5


class InputGuard:
    """Classifies one side's encoder samples; counts how long input has been bad."""

    def __init__(self, limits: InputLimits, rate_hz: float) -> None:
        self.limits = limits
        self.dt = 1.0 / rate_hz
        self._last_value = math.nan
        self._same_for_s = 0.0
        self.bad_for_s = 0.0
        self.counts: dict[str, int] = {s.value: 0 for s in InputStatus}

    def check(self, value_deg: float, age_s: float) -> InputStatus:
        lim = self.limits
        if not math.isfinite(value_deg):
            status = InputStatus.NON_FINITE
        elif not lim.min_deg <= value_deg <= lim.max_deg:
            status = InputStatus.OUT_OF_RANGE
        elif age_s > lim.stale_s:
            status = InputStatus.STALE
        else:
            if value_deg == self._last_value:
                self._same_for_s += self.dt
            else:
                self._same_for_s = 0.0
            self._last_value = value_deg
            status = InputStatus.FROZEN if self._same_for_s >= lim.frozen_s else InputStatus.OK
        self.counts[status.value] += 1
        self.bad_for_s = 0.0 if status is InputStatus.OK else self.bad_for_s + self.dt
        return status

    @property
    def faulted(self) -> bool:
        return self.bad_for_s >= self.limits.fault_after_s


class TorqueGuard:
    """Clamp, slew-limit and fade the commanded torque; zero forever after a fault."""

    def __init__(
        self,
        limit_nm: float,
        slew_nm_per_s: float,
        rate_hz: float,
        fade_s: float = 0.2,
        assist_fade_out_s: float = 0.15,
        assist_fade_in_s: float = 0.5,
    ) -> None:
        if not 0 < limit_nm <= 22.0:
            raise ValueError(f"torque limit must be in (0, 22] N·m, got {limit_nm}")
        self.limit_nm = limit_nm
        self.max_step_nm = slew_nm_per_s / rate_hz
        self.fade_step = 1.0 / max(fade_s * rate_hz, 1.0)
        self.gain = 0.0  # ramps in at the start as well: no torque step on enable
        #: The assist scale in force (controller/control/assist.py), faded towards the
        #: scale asked for: down within ``assist_fade_out_s``, up over ``assist_fade_in_s``.
        self.assist = 1.0
        self.assist_down = 1.0 / max(assist_fade_out_s * rate_hz, 1.0)
        self.assist_up = 1.0 / max(assist_fade_in_s * rate_hz, 1.0)
        self.last_nm = 0.0
        self.faulted = False
        self.max_abs_sent_nm = 0.0

    @classmethod
    def from_config(cls, cfg: Config) -> TorqueGuard:
        """The guard every commanded torque passes: the configured limit (see
        :func:`torque_limit_nm`), slew limit and rate."""
        c, a = cfg.control, cfg.assist
        return cls(
            torque_limit_nm(cfg),
            c.slew_limit_nm_per_s,
            c.rate_hz,
            assist_fade_out_s=a.fade_out_s,
            assist_fade_in_s=a.fade_in_s,
        )

    def latch_fault(self) -> None:
        self.faulted = True

    def restart(self) -> None:
        """Commands stopped for longer than the motors' watchdog: the motor applies zero
        now, so the next command starts from zero and fades in (no step)."""
        self.gain = 0.0
        self.last_nm = 0.0

    def __call__(self, wanted_nm: float, inputs_ok: bool, assist: float = 1.0) -> float:
        """The torque to send this tick; ``assist`` (0..1) is the assist scale the gate
        asks for (the guard fades to it, never steps)."""
        want = min(1.0, max(0.0, assist)) if math.isfinite(assist) else 0.0
        if want < self.assist:
            self.assist = max(want, self.assist - self.assist_down)
        else:
            self.assist = min(want, self.assist + self.assist_up)
        if self.faulted or not math.isfinite(wanted_nm):
            target, self.gain = 0.0, 0.0
        else:
            self.gain = (
                min(1.0, self.gain + self.fade_step)
                if inputs_ok
                else max(0.0, self.gain - self.fade_step)
            )
            wanted = max(-self.limit_nm, min(self.limit_nm, wanted_nm))
            target = wanted * self.gain * self.assist
        if self.faulted:
            out = 0.0  # a fault means zero now, not a slew-limited ramp
        else:
            step = max(-self.max_step_nm, min(self.max_step_nm, target - self.last_nm))
            out = self.last_nm + step
        out = max(-self.limit_nm, min(self.limit_nm, out))
        self.last_nm = out
        self.max_abs_sent_nm = max(self.max_abs_sent_nm, abs(out))
        return out

    def fade_out(self) -> float:
        """One tick of a controlled stop: towards zero at the slew limit."""
        step = max(-self.max_step_nm, min(self.max_step_nm, -self.last_nm))
        self.last_nm += step
        return self.last_nm
