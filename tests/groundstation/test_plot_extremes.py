"""`groundstation plot` of a log with values no sensor has (1e308, a log from before the
decoder's range checks or written by something else): drawn without them, and without
matplotlib's overflow warnings."""

from __future__ import annotations

from pathlib import Path

from .helpers import run_gs

START = '{"t":0.0,"utc":"2026-12-16T17:15:34.000Z","type":"start","mode":"table","table":"x.csv"}'


def _rec(t: float, typ: str, body: str) -> str:
    return f'{{"t":{t},"utc":"2026-12-16T17:15:34.000Z","type":"{typ}",{body}}}'


async def test_plot_of_1e308_draws_without_overflow_warnings(tmp_path: Path) -> None:
    lines = [START]
    for k in range(20):
        t = 0.1 * k
        big = "1e308" if k % 3 == 0 else "1.0"
        lines.append(
            _rec(t, "setpoint", '"power":0.5,"angle_x":0,"angle_y":0,"angle_z":0,"flags":1')
        )
        lines.append(_rec(t, "attitude", f'"angle_x":{big},"angle_y":-{big},"angle_z":0'))
        lines.append(_rec(t, "motors", f'"m":[0.5,0.5,{big},0.5]'))
        lines.append(_rec(t, "vertical", f'"height":{big},"vz":0,"hover":0.5,"airborne":true'))
        lines.append(_rec(t, "link", f'"rtt_p50_ms":{big},"loss_pct":0'))
    log = tmp_path / "big.jsonl"
    log.write_text("\n".join(lines) + "\n")
    r = await run_gs("plot", str(log), "--out", str(tmp_path / "big.png"))
    assert r.rc == 0, r.err
    assert "Warning" not in r.err and "overflow" not in r.err, r.err
    assert (tmp_path / "big.png").read_bytes()[:4] == b"\x89PNG"
