"""The replayed link: trace files, the seeded model in virtual time, the proxy on real UDP,
and a short table flown through it against the real relay and quad-sim."""

from __future__ import annotations

import asyncio
import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from groundstation.linkreplay import (
    Direction,
    LinkModel,
    LinkProxy,
    Trace,
    TraceInvalid,
    load_trace,
    parse_trace,
)
from groundstation.linktest import Probe, verdict
from shared.models import HostPort
from tests.groundstation.helpers import Result, run_gs, write_table

LTE = Path(__file__).resolve().parents[1] / "data" / "lte" / "lab-2025-03-18-lte-rtt.csv"
"""The development trace (tests/data/lte/README.md)."""


def trace(rows: list[tuple[str, str]]) -> Trace:
    text = "time,rtt_ms\n" + "".join(f"{t},{r}\n" for t, r in rows)
    return parse_trace(text, Path("t.csv"))


@pytest.mark.parametrize(
    ("body", "where", "what"),
    [
        ("when,rtt\n10:00:00,50\n", "t.csv:1", "header must be 'time,rtt_ms'"),
        ("time,rtt_ms\n10:00:00,50\n10:00:01,fast\n", "t.csv:3", "'fast' is not a number"),
        ("time,rtt_ms\n10:00:00,50\n10:61:00,50\n", "t.csv:3", "out of range"),
        ("time,rtt_ms\n10:00:00,50\n10:00:01,-3\n", "t.csv:3", "outside 0"),
        ("time,rtt_ms\n10:00:05,50\n10:00:01,50\n", "t.csv:3", "goes backwards"),
        ("time,rtt_ms\n10:00:05,50\n10:00:05,50\n", "t.csv:3", "repeats"),
        ("time,rtt_ms\n10:00:05,50,1\n", "t.csv:2", "expected 2 fields"),
        ("time,rtt_ms\n10:00:05,50\n", "t.csv", "fewer than 2 probes"),
        ("time,rtt_ms\n10:00:05,\n10:00:06,\n", "t.csv", "every probe is lost"),
    ],
)
def test_a_bad_trace_is_one_line_naming_file_and_line(body: str, where: str, what: str) -> None:
    with pytest.raises(TraceInvalid) as exc:
        parse_trace(body, Path("t.csv"))
    msg = str(exc.value)
    assert msg.startswith(where + ": ") and what in msg and "\n" not in msg, msg


def test_the_development_trace_loads_with_its_readme_figures() -> None:
    tr = load_trace(LTE)
    assert len(tr.offsets) == 1777 and tr.min_rtt_ms == pytest.approx(54, abs=0.5)
    assert tr.period_s == 1.0 and tr.lost_fraction() == 0.0
    # past midnight and sub-second times (what link-test --record writes)
    t = trace([("23:59:59.900", "50"), ("00:00:00.000", "60"), ("00:00:00.100", "")])
    assert t.offsets == pytest.approx((0.0, 0.1, 0.2)) and t.rtts_ms[2] is None


def test_the_model_stalls_in_order_drops_lost_probes_and_is_seeded() -> None:
    rows = [(f"10:00:{s:02d}", "50") for s in range(10)]
    rows[3] = ("10:00:03", "850")  # 800 ms over the minimum: a stall somewhere in second 3
    rows[6] = ("10:00:06", "")  # lost: second 6 dropped both ways
    m = LinkModel(trace(rows), seed=7)
    assert m.one_way_s == pytest.approx(0.025)
    assert m.deliver_at(Direction.UP, 0.5) == pytest.approx(0.525)
    (stall,) = [p for p in m.stalls(0, 9.9) if not p.lost]
    assert 3.0 <= stall.stall_start < 4.0 and stall.stall_s == pytest.approx(0.8)
    d, other = stall.direction, Direction.DOWN if stall.direction == Direction.UP else Direction.UP
    inside = [stall.stall_start + k * 0.1 for k in range(8)]
    times = [m.deliver_at(d, t) for t in inside]
    end = stall.stall_start + 0.8 + 0.025
    assert all(t == pytest.approx(end) for t in times)  # held, delivered together, in order
    assert m.deliver_at(other, inside[2]) == pytest.approx(inside[2] + 0.025)  # one direction
    assert m.deliver_at(Direction.UP, 6.5) is None and m.deliver_at(Direction.DOWN, 6.0) is None
    assert m.deliver_at(Direction.UP, 7.0) is not None
    # the trace loops, with its own draws each lap; the same seed draws the same
    assert m.deliver_at(Direction.UP, 16.5) is None
    again = LinkModel(trace(rows), seed=7)
    assert again.probe(3) == m.probe(3) and LinkModel(trace(rows), seed=8).probe(3) != m.probe(3)
    assert LinkModel(trace(rows), seed=7, start_s=6.0).deliver_at(Direction.UP, 0.2) is None
    with pytest.raises(ValueError, match="outside the trace"):
        LinkModel(trace(rows), start_s=10.0)


def test_the_verdict_counts_holds_and_landings() -> None:
    probes = [Probe(k * 0.1, 0.05) for k in range(600)]  # 60 s at 10 Hz, 50 ms
    for k in range(100, 109):  # 0.9 s lost
        probes[k] = Probe(k * 0.1, None)
    for k in range(300, 340):  # 4 s lost: a hold that lands
        probes[k] = Probe(k * 0.1, None)
    probes[500] = Probe(50.0, 0.7)  # one late answer: no gap at all (10 Hz goes on)
    v = verdict(probes, 60.0)
    assert (v.holds, v.landings) == (2, 1) and v.longest_hold_s == 3.0
    assert v.longest_gap_s == pytest.approx(4.1)
    assert "held 2 times, longest 3.0 s, and landed 1 time" in v.text(0.5, 3.0)


class _Echo(asyncio.DatagramProtocol):
    """The relay's side of the proxy: answers every datagram with itself."""

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.transport.sendto(data, addr)


class _Ground(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.got: list[tuple[float, bytes]] = []

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.got.append((asyncio.get_running_loop().time(), data))


async def test_the_proxy_delays_and_drops_on_real_udp_as_modelled() -> None:
    loop = asyncio.get_running_loop()
    # 0.1 s probes of 20 ms; one of 520 ms (a 0.5 s stall); two lost
    rows = [(f"10:00:00.{k}00", "20") for k in range(10)] + [("10:00:01.000", "20")]
    rows[1] = ("10:00:00.100", "520")  # the stall ends by 0.7 s
    rows[8], rows[9] = ("10:00:00.800", ""), ("10:00:00.900", "")
    model = LinkModel(trace(rows), seed=3)
    echo, _ = await loop.create_datagram_endpoint(_Echo, local_addr=("127.0.0.1", 0))
    port = echo.get_extra_info("sockname")[1]
    try:
        async with LinkProxy(model, HostPort(host="127.0.0.1", port=port)) as proxy:
            ground = _Ground()
            gs, _ = await loop.create_datagram_endpoint(
                lambda: ground, remote_addr=proxy.address.pair
            )
            sent: list[float] = []
            t0 = proxy._t0
            for k in range(100):  # 1 s at 100 Hz
                await asyncio.sleep(max(0.0, t0 + 0.01 * k - loop.time()))
                sent.append(proxy.model_time())
                gs.sendto(k.to_bytes(2, "big"))
            await asyncio.sleep(1.0)
            gs.close()
        seqs = [int.from_bytes(d, "big") for _, d in ground.got]
        assert seqs == sorted(seqs), "in order"
        expected: dict[int, float] = {}  # what the model says: seq -> back at (model time)
        for k, t in enumerate(sent):
            up = model.deliver_at(Direction.UP, t)
            down = None if up is None else model.deliver_at(Direction.DOWN, up)
            if down is not None:
                expected[k] = down
        assert 20 <= len(expected) <= 90  # the trace drops and holds some: a real test
        # a datagram at the edge of a lost interval may go either way on a loaded machine
        assert len(set(expected) ^ set(seqs)) <= 4, (sorted(expected), seqs)
        late = [(k, back - t0, expected[k]) for (back, _), k in zip(ground.got, seqs, strict=True)
                if k in expected and abs(back - t0 - expected[k]) > 0.08]  # fmt: skip
        assert len(late) <= 4, late
        held = [k for k, at in expected.items() if at - sent[k] > 0.3]
        assert held and set(held) & set(seqs), "some came back held by the 0.5 s stall"
        c = proxy.counts()
        assert c["up_dropped"] + c["down_dropped"] >= 10 and c["up_held"] + c["down_held"] >= 3
    finally:
        echo.close()


async def _fly_over(
    tmp_path: Path, name: str, rtt_ms: Callable[[int], str], seconds: int, table_body: str
) -> tuple[Result, list[dict[str, Any]]]:
    """``fly TABLE --sim --link`` over a trace of ``seconds`` probes (``rtt_ms(s)`` each,
    "" for a lost one); the result and the flight log's records."""
    rows = "".join(f"10:{s // 60:02d}:{s % 60:02d},{rtt_ms(s)}\n" for s in range(seconds))
    link = tmp_path / name
    link.write_text("time,rtt_ms\n" + rows, encoding="utf-8")
    table = write_table(tmp_path / "t.csv", table_body)
    logs = tmp_path / "logs"
    r = await run_gs(
        "fly", str(table), "--sim", "--link", str(link), "--log", str(logs), "--no-plot",
        timeout_s=120,
    )  # fmt: skip
    logs_found = [p for p in logs.glob("*.jsonl") if not p.stem.endswith("-truth")]
    assert len(logs_found) == 1, r.out + r.err
    return r, [json.loads(line) for line in logs_found[0].read_text().splitlines()]


async def test_a_short_table_over_a_spiky_trace_completes(tmp_path: Path) -> None:
    # spikes of 300-450 ms every few seconds: today's relay rides through gaps under 0.5 s
    r, recs = await _fly_over(
        tmp_path, "spiky.csv", lambda s: "400" if s % 4 == 2 else "300" if s % 4 == 0 else "60",
        40, "30,0,0,0,2\n40,0,3,0,2\n",
    )  # fmt: skip
    assert r.rc == 0, r.err
    assert "replayed link: spiky.csv from 0 s" in r.err
    # the preflight's line comes before the flight , not under its report
    assert r.out.index("preflight ") < r.out.index("flight report:"), r.out
    (replay,) = [x for x in recs if x["type"] == "link_replay"]
    assert replay["start_s"] == 0 and replay["trace"].endswith("spiky.csv")
    link = [x for x in recs if x["type"] == "link"][-1]
    assert link["all_rtt_max_ms"] >= 250 and link["longest_gap_s"] is not None
    assert "link silences: longest" in r.out and "link holds: none" in r.out


async def test_bad_link_options_are_refused_before_anything_starts(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("time,rtt_ms\n10:00:00,50\n10:00:01,x\n", encoding="utf-8")
    table = write_table(tmp_path / "t.csv", "30,0,0,0,1\n")
    r = await run_gs("fly", str(table), "--sim", "--link", str(bad), "--log", str(tmp_path))
    assert r.rc == 2 and f"{bad}:3: rtt_ms 'x' is not a number" in r.err, r.err
    assert not [p for p in tmp_path.iterdir() if p.suffix == ".jsonl"]  # noqa: ASYNC240
    r = await run_gs(
        "fly", str(table), "--relay", "127.0.0.1:9", "--key", str(bad), "--link", str(bad)
    )
    assert r.rc == 2 and "--link replays a trace in front of the simulator" in r.err, r.err
    r = await run_gs("sim", "--link", str(bad))
    assert r.rc == 2 and f"{bad}:3:" in r.err, r.err


async def test_a_table_over_stalls_of_up_to_a_second_holds_and_completes(tmp_path: Path) -> None:
    """v3 over a harsh stretch (a 0.9 s stall every 3 s once in the air, each in a random
    direction): a height table (streamed from this station) is held through the stalls of
    its setpoints and completes, with holds and no stage 2. (A stall while arming, on the
    ground at power 0, is FAILSAFE at once: nothing to hold.)"""
    r, recs = await _fly_over(
        tmp_path, "harsh.csv", lambda s: "900" if s % 3 == 1 and s > 5 else "60", 60,
        "1.5 m,0,0,0,8\n1.5 m,3,0,0,4\n1.5 m,0,0,0,4\nland,0,0,0,12\n",
    )  # fmt: skip
    assert r.rc == 0, r.out + r.err
    names = [x["name"] for x in recs if x["type"] == "event"]
    assert "failsafe" not in names and "abort" not in names, names
    holds = [x for x in recs if x["type"] == "hold"]
    assert holds and all(h["resumed"] for h in holds), r.out
    assert "link holds: none" not in r.out and "landed 0" in r.out, r.out
    assert recs[-1]["type"] == "end" and recs[-1]["result"] == "completed"


async def test_a_five_second_outage_lands_gently(tmp_path: Path) -> None:
    """Into a 5 s outage at 2 m (lost probes: nothing crosses either way): the relay holds,
    then lands the vehicle (stage 2); the ground station aborts, and the touchdown is
    gentle, never a fall."""
    r, recs = await _fly_over(
        tmp_path, "outage.csv", lambda s: "" if 10 <= s < 15 else "60", 60,
        "2 m,0,0,0,30\nland,0,0,0,15\n",
    )  # fmt: skip
    assert r.rc == 1, r.out + r.err
    assert "disarmed in the air" not in r.out, r.out
    speed = re.search(r"touchdown: (\d+\.\d+) m/s", r.out)
    assert speed and float(speed.group(1)) <= 1.5, r.out
    assert recs[-1]["type"] == "end" and recs[-1]["result"] == "aborted"
    # the relay's stage 2 began in the silence: counted, and its hold did not "resume"
    names = [x["name"] for x in recs if x["type"] == "event"]
    assert "failsafe" in names and "relay failsafes 1" in r.out, r.out
    assert all(not h["resumed"] for h in recs if h["type"] == "hold"), r.out
