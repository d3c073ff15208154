"""Synthetic flight-log records (the docs/FLIGHTLOG.md shapes) for dashboard tests."""

from __future__ import annotations

import asyncio
import base64
import math
import os
import socket
from typing import Any

RATE_HZ = 20.0
HANDSHAKE_TIMEOUT_S = 5.0


def _utc(t: float) -> str:
    whole = int(t)
    return f"2026-12-13T23:40:{whole % 60:02d}.{int((t - whole) * 1000):03d}Z"


def start_record(mode: str = "table") -> dict[str, Any]:
    return {
        "t": 0.0,
        "utc": _utc(0.0),
        "type": "start",
        "mode": mode,
        "table": "tables/thesis-table1.csv" if mode == "table" else None,
        "relay": "127.0.0.1:9000",
        "sim": True,
        "version": "0.1.0",
    }


def tick_records(k: int, rate_hz: float = RATE_HZ, state: str = "LINKED") -> list[dict[str, Any]]:
    """The records of tick ``k`` of a synthetic table flight at ``rate_hz``."""
    t = k / rate_hz
    base = {"t": round(t, 4), "utc": _utc(t)}
    sp_x = 10.0 * math.sin(2 * math.pi * t / 6.0)
    sp_y = 8.0 * math.cos(2 * math.pi * t / 9.0)
    sp_z = 30.0 * math.sin(2 * math.pi * t / 20.0)
    power = 0.45 + 0.1 * math.sin(2 * math.pi * t / 5.0)
    lag = 0.3
    out: list[dict[str, Any]] = [
        {
            **base,
            "type": "setpoint",
            "seq": k,
            "power": round(power, 4),
            "angle_x": round(sp_x, 3),
            "angle_y": round(sp_y, 3),
            "angle_z": round(sp_z, 3),
            "flags": 1,
            "source": "table",
            "row": int(t // 2),
        },
        {
            **base,
            "type": "attitude",
            "angle_x": round(10.0 * math.sin(2 * math.pi * (t - lag) / 6.0), 3),
            "angle_y": round(8.0 * math.cos(2 * math.pi * (t - lag) / 9.0), 3),
            "angle_z": round(30.0 * math.sin(2 * math.pi * (t - lag) / 20.0), 3),
            "rate_x": 3.0,
            "rate_y": -2.0,
            "rate_z": 1.0,
            "unknown_future_field": [1, 2],
        },
        {
            **base,
            "type": "motors",
            "m": [round(power + d * 0.05 * math.sin(t), 4) for d in (1, -1, 0.5, -0.5)],
        },
    ]
    if k % 5 == 0:
        out.append(
            {
                **base,
                "type": "relay_status",
                "state": state,
                "serial_up": True,
                "uptime_ms": int(t * 1000) + 5000,
                "rx_accepted": k,
                "rx_rejected": 0,
                "serial_tx_frames": k,
                "serial_rx_frames": 3 * k,
                "failsafe_count": 0,
            }
        )
    if k % int(rate_hz) == 0:
        out.append(
            {
                **base,
                "type": "link",
                "rtt_p50_ms": 40.0 + 5 * math.sin(t),
                "rtt_p95_ms": 70.0 + 10 * math.sin(t),
                "loss_pct": 1.0 + math.sin(t / 3) ** 2,
                "longest_gap_s": 0.2 + 0.1 * math.sin(t / 5) ** 2,
                "requests": 3 * k,
                "responses": 3 * k,
                "timeouts": 0,
            }
        )
        row = int(t // 2)
        out.append(
            {
                **base,
                "type": "progress",
                "row": row,
                "rows": 30,
                "row_time_left": 2.0 - (t % 2.0),
                "time_left": 60.0 - t,
                "next_rows": [[45, 5.0, 0.0, 0.0, 2.0], [50, 0.0, 5.0, 0.0, 2.0]],
            }
        )
    return out


def event(t: float, name: str, detail: str = "") -> dict[str, Any]:
    return {"t": t, "utc": _utc(t), "type": "event", "name": name, "detail": detail}


async def stalled_ws_client(url_host: str, port: int) -> socket.socket:
    """A WebSocket client that completes the handshake and then never reads a byte."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.setblocking(False)
    loop = asyncio.get_running_loop()
    await asyncio.wait_for(loop.sock_connect(sock, (url_host, port)), HANDSHAKE_TIMEOUT_S)
    key = base64.b64encode(os.urandom(16)).decode()
    req = (
        f"GET /ws HTTP/1.1\r\nHost: {url_host}:{port}\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    await loop.sock_sendall(sock, req.encode())
    head = b""
    while b"\r\n\r\n" not in head:
        chunk = await asyncio.wait_for(loop.sock_recv(sock, 1), HANDSHAKE_TIMEOUT_S)
        assert chunk, "server closed during handshake"
        head += chunk
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock
