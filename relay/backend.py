"""The relay's controller side: one small interface, two implementations.

The network side (:mod:`relay.daemon`: sessions, the watchdog, status) forwards
quadlink frames to a backend and gets quadlink frames back; it never knows which
flight controller flies:

* ``--fc quadlink``: :class:`relay.serial_link.SerialLink` itself, the frames go to
  and come from the serial link unchanged;
* ``--fc betaflight``: :class:`relay.betaflight.BetaflightBackend`, which turns
  SETPOINTs into RC channels re-sent at 50 Hz over MSP and answers the ground
  station's requests from what Betaflight reports. Its setpoint path, the one place
  to change what a setpoint flies: ``send`` -> ``on_setpoint`` (the pure arm switch,
  :mod:`relay.arm_switch`, decides; a disarm or the level frame goes out at once) ->
  each 20 ms tick ``current_channels(now)`` (:mod:`relay.rc_map`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import Any, Protocol

from relay.config import RelayConfig
from shared.frame import Frame


class ControllerBackend(Protocol):
    """What the relay needs of the controller side."""

    decoder: Any
    """Has ``rejects`` (a Counter of bad input from the controller, by kind)."""
    dropped: Counter[str]
    """Frames that could not be written, by reason."""

    @property
    def up(self) -> bool:
        """The serial link (device or URL) is open."""

    @property
    def opens(self) -> int:
        """Times the serial link was opened."""

    def send(self, data: bytes, *, setpoint: bool = False, t_in: float | None = None) -> bool:
        """One verified quadlink frame for the controller: a SETPOINT (the ground
        station's or the watchdog's failsafe / disarm) or a request, whose answer
        comes back through ``on_frames``. False when the link is down."""

    async def run(self) -> None:
        """Open the link and keep it open (reconnecting) until cancelled."""

    def close(self) -> None:
        """Drop the link now (shutdown)."""


def make_backend(
    cfg: RelayConfig,
    *,
    on_frames: Callable[[list[Frame]], None],
    on_state: Callable[[bool], None],
    on_written: Callable[[float | None], None],
) -> ControllerBackend:
    """The backend for ``cfg.fc``. ``on_written(t_in)`` is called per frame written to
    the controller (``t_in``: when the frame that caused it arrived, or None)."""
    if cfg.fc == "betaflight":
        from relay.betaflight import BetaflightBackend

        return BetaflightBackend(
            cfg.serial,
            cfg.baud,
            failsafe_power=cfg.failsafe_power,
            failsafe_duration=cfg.failsafe_duration,
            on_frames=on_frames,
            on_state=on_state,
            on_written=on_written,
        )
    from relay.serial_link import SerialLink

    return SerialLink(
        cfg.serial,
        cfg.baud,
        on_frames=on_frames,
        on_state=on_state,
        on_written=on_written,
        max_age_s=cfg.max_age,
    )
