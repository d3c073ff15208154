"""Helpers for the onboard tests: frames in, typed messages out."""

from __future__ import annotations

from onboard.firmware import FlightController
from shared.frame import Frame
from shared.messages import Message, from_frame, to_frame


def ask(fc: FlightController, msg: Message, t: float = 0.0, seq: int = 7) -> Message:
    """Send ``msg`` to the controller as a frame; the decoded response."""
    reply = fc.handle_frame(to_frame(msg, seq), t)
    assert reply is not None, f"no response to {msg}"
    assert reply.seq == seq
    assert reply.cmd == (msg.cmd | 0x80)
    return from_frame(reply)


def raw(fc: FlightController, frame: Frame, t: float = 0.0) -> Frame | None:
    return fc.handle_frame(frame, t)
