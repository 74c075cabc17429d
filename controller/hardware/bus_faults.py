"""The ways a CAN bus to two hip motors fails, each a named fault that ends in zero torque.

Where this sits in the data flow: :class:`controller.hardware.exo.CanExoskeleton` classifies what
it sees on the bus (error frames, failed sends, missing or implausible replies) into a
:class:`BusFault`, reports it in the loop's reading (the loop then latches zero torque)
and raises :class:`BusFaultError` from the enable sequence, so a trial that cannot be
driven safely never starts. The failure modes are those the open CubeMars/T-motor
driver stacks' users report:

* **error frames** arrive as frames with ``is_error_frame`` set and the error class in
  the id bits (Linux ``include/uapi/linux/can/error.h``): bus-off ``0x40``, controller
  problems ``0x04`` (data byte 1 says warning or error-passive), no ACK ``0x20``, TX
  timeout ``0x01``. python-can's socketcan backend subscribes to all of them, while its
  ``bus.state`` keeps saying ACTIVE, so the frames are what to watch;
* a **send** raises ``can.CanOperationError`` (``ENOBUFS``: the transmit queue is full
  because nothing acknowledges, e.g. the motor power was cut by a hardware e-stop);
* a motor in **servo mode** or with a **wrong id** is powered but never answers an
  MIT-mode frame;
* a reply does **not prove motor mode**: firmware answers every frame in any mode;
* the output **position after power-up** can be off by a rotor turn (40 deg at 9:1),
  hence zeroing at every donning.
"""

from __future__ import annotations

import errno
from dataclasses import dataclass
from enum import StrEnum
from typing import Final

import can


class BusFault(StrEnum):
    """Why the exoskeleton's bus cannot be trusted; compares equal to its string value."""

    #: The CAN controller went bus-off (error class 0x40): it no longer sends at all.
    BUS_OFF = "bus_off"
    #: The controller reports error-warning or error-passive (class 0x04): the bus is
    #: failing (wiring, termination, a node babbling) and frames are being lost.
    CONTROLLER_PASSIVE = "controller_passive"
    #: Nobody acknowledged our frame (class 0x20): motors unpowered or not connected.
    NO_ACK = "no_ack"
    #: ``bus.send`` failed (e.g. ENOBUFS when nothing acknowledges) or TX timed out.
    SEND_FAILED = "send_failed"
    #: ``bus.recv`` failed (an error the interface reports, not a lost bus).
    RECEIVE_FAILED = "receive_failed"
    #: The bus itself is gone: the socketcand connection closed (the daemon or
    #: ``hipexo sim-device`` ended), the CAN adapter was unplugged (ENODEV, ENETDOWN), the
    #: bus was shut down. Nothing sent arrives any more; see :func:`bus_lost_reason`.
    BUS_LOST = "bus_lost"
    #: A motor does not answer MIT-mode frames (servo mode, wrong id, no power).
    MOTOR_SILENT = "motor_silent"
    #: A motor answers but did not confirm motor mode.
    MOTOR_NOT_ENABLED = "motor_not_enabled"
    #: A hip reads more than half a rotor turn from the standing zero: re-zero first.
    POSITION_OFFSET = "position_offset"
    #: A motor's reply carries a non-zero error code.
    MOTOR_ERROR = "motor_error"
    #: A frame on a motor's reply channel that is not a valid reply.
    MALFORMED_FRAME = "malformed_frame"
    #: A frame on a sensor id that is not a valid sensor frame.
    MALFORMED_SENSOR_FRAME = "malformed_sensor_frame"


@dataclass(frozen=True)
class ExoFault:
    """One fault as reported: the kind, the side (None for the whole bus) and why."""

    fault: BusFault
    detail: str
    side: str | None = None

    def __str__(self) -> str:
        return f"{self.fault}: {self.detail}"


class BusFaultError(RuntimeError):
    """Raised where a caller must not go on (enabling, bring-up); carries the fault."""

    def __init__(self, fault: BusFault, detail: str, side: str | None = None) -> None:
        self.fault = fault
        self.detail = detail
        self.side = side
        super().__init__(f"{fault}: {detail}")

    @property
    def exo_fault(self) -> ExoFault:
        return ExoFault(self.fault, self.detail, self.side)

    def __reduce__(self) -> tuple[object, ...]:
        return (BusFaultError, (self.fault, self.detail, self.side))


#: errno values that mean the bus (or the connection to it) is gone, not that one frame
#: failed: a closed or reset TCP connection (socketcand), an adapter that disappeared.
#: ENOBUFS is not among them: a full transmit queue is a bus nobody acknowledges.
BUS_LOST_ERRNOS: Final = frozenset(
    {
        errno.EPIPE,
        errno.ECONNRESET,
        errno.ECONNABORTED,
        errno.ENOTCONN,
        errno.ESHUTDOWN,
        errno.EBADF,
        errno.ENODEV,
        errno.ENXIO,
        errno.ENETDOWN,
    }
)


def bus_lost_reason(error: BaseException | None) -> str | None:
    """Why ``error`` (or an exception it was raised from) means the bus is gone; else None.

    python-can's socketcand client lets the socket's ``OSError`` through on send
    (``BrokenPipeError`` once the daemon's end closed), its socketcan backend wraps the
    errno in ``CanOperationError.error_code`` (ENODEV after the adapter was unplugged),
    and every backend refuses with "closed bus" once shut down.
    """
    seen: set[int] = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        code = getattr(error, "errno", None)
        if not isinstance(code, int):
            code = getattr(error, "error_code", None)
        if isinstance(error, ConnectionError | EOFError) or code in BUS_LOST_ERRNOS:
            name = errno.errorcode.get(code, "") if isinstance(code, int) else ""
            return f"{name or type(error).__name__}: {error}"
        if isinstance(error, can.CanError) and "closed bus" in str(error):
            return str(error)
        error = error.__cause__ or error.__context__
    return None


# Linux CAN error classes (can_id bits of an error frame) and controller status bits
# (data[1] of a CAN_ERR_CRTL frame), from include/uapi/linux/can/error.h.
CAN_ERR_TX_TIMEOUT: Final = 0x001
CAN_ERR_LOSTARB: Final = 0x002
CAN_ERR_CRTL: Final = 0x004
CAN_ERR_PROT: Final = 0x008
CAN_ERR_TRX: Final = 0x010
CAN_ERR_ACK: Final = 0x020
CAN_ERR_BUSOFF: Final = 0x040
CAN_ERR_BUSERROR: Final = 0x080
CAN_ERR_RESTARTED: Final = 0x100
CAN_ERR_CRTL_RX_OVERFLOW: Final = 0x01
CAN_ERR_CRTL_TX_OVERFLOW: Final = 0x02
CAN_ERR_CRTL_RX_WARNING: Final = 0x04
CAN_ERR_CRTL_TX_WARNING: Final = 0x08
CAN_ERR_CRTL_RX_PASSIVE: Final = 0x10
CAN_ERR_CRTL_TX_PASSIVE: Final = 0x20
CAN_ERR_CRTL_ACTIVE: Final = 0x40
_CRTL_BAD: Final = (
    CAN_ERR_CRTL_RX_OVERFLOW
    | CAN_ERR_CRTL_TX_OVERFLOW
    | CAN_ERR_CRTL_RX_WARNING
    | CAN_ERR_CRTL_TX_WARNING
    | CAN_ERR_CRTL_RX_PASSIVE
    | CAN_ERR_CRTL_TX_PASSIVE
)


def classify_error_frame(msg: can.Message) -> ExoFault | None:
    """The fault an error frame means, or None for one that needs no action.

    Bus-off, no ACK, a controller in warning/passive state (or with a queue overflow)
    and TX timeouts are faults. Lost arbitration, single protocol/transceiver errors
    (which CAN retransmits by itself) and "restarted" / "back to error-active" are not:
    if they go on, the controller state or missing replies become a fault anyway.
    """
    if not msg.is_error_frame:
        return None
    cls = msg.arbitration_id
    data = bytes(msg.data)
    where = f"error frame class 0x{cls:03x}"
    if cls & CAN_ERR_BUSOFF:
        return ExoFault(BusFault.BUS_OFF, f"{where}: the CAN controller is bus-off")
    if cls & CAN_ERR_ACK:
        return ExoFault(
            BusFault.NO_ACK,
            f"{where}: no node acknowledged (motor power off, cable or termination)",
        )
    if cls & CAN_ERR_CRTL:
        status = data[1] if len(data) > 1 else _CRTL_BAD
        if status & _CRTL_BAD:
            names = [
                name
                for bit, name in (
                    (CAN_ERR_CRTL_RX_OVERFLOW, "rx overflow"),
                    (CAN_ERR_CRTL_TX_OVERFLOW, "tx overflow"),
                    (CAN_ERR_CRTL_RX_WARNING, "rx warning"),
                    (CAN_ERR_CRTL_TX_WARNING, "tx warning"),
                    (CAN_ERR_CRTL_RX_PASSIVE, "rx error-passive"),
                    (CAN_ERR_CRTL_TX_PASSIVE, "tx error-passive"),
                )
                if status & bit
            ]
            return ExoFault(
                BusFault.CONTROLLER_PASSIVE,
                f"{where}: controller {', '.join(names) or 'problem'} (status 0x{status:02x})",
            )
        return None
    if cls & CAN_ERR_TX_TIMEOUT:
        return ExoFault(BusFault.SEND_FAILED, f"{where}: transmission timed out")
    return None
