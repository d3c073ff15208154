"""Property tests: publish() and the replay reader take anything without raising."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st

from groundstation.dashboard import Dashboard
from groundstation.dashboard.server import _hostname, _is_loopback_name
from groundstation.logreader import LogInvalid, read_log

json_leaf = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20)
json_value = st.recursive(
    json_leaf,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner),
    max_leaves=12,
)
record = st.dictionaries(
    st.sampled_from(["t", "type", "utc", "angle_x", "m", "state", "name"]) | st.text(max_size=6),
    json_value,
    max_size=8,
)
anything = record | json_value | st.binary(max_size=10) | st.builds(object)


@settings(max_examples=100)
@given(st.lists(anything, max_size=20))
def test_publish_never_raises_and_always_yields_strict_json(items: list[Any]) -> None:
    d = Dashboard("127.0.0.1", 0)
    for it in items:
        d.publish(it)
    snap = json.loads(
        d.snapshot_text(), parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c))
    )
    assert snap["type"] == "state"
    assert d.published + d.publish_errors == len(items)
    assert len(snap["records"]) <= d.published


@settings(max_examples=60)
@given(st.lists(st.text(max_size=40) | record.map(json.dumps), max_size=15))
def test_replay_reader_takes_anything_or_names_the_line(
    tmp_path_factory: Any, lines: list[str]
) -> None:
    path = Path(tmp_path_factory.mktemp("log")) / "f.jsonl"
    text = "\n".join(line.replace("\n", " ").replace("\r", " ") for line in lines)
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        good = read_log(path)
    except LogInvalid as exc:
        assert str(exc).startswith(str(path)) and "\n" not in str(exc)
    else:
        assert good[0]["type"] == "start"
        assert all(isinstance(r["t"], float) and math.isfinite(r["t"]) for r in good)


def test_host_header_names() -> None:
    assert _hostname("127.0.0.1:8765") == "127.0.0.1"
    assert _hostname("[::1]:8765") == "::1"
    assert _hostname("localhost") == "localhost"
    for name in ("127.0.0.1", "127.9.9.9", "::1", "localhost", "LOCALHOST"):
        assert _is_loopback_name(name), name
    for name in ("evil.example", "192.168.1.5", "0.0.0.0", "", "localhost.evil.example"):
        assert not _is_loopback_name(name), name
    assert Dashboard("127.0.0.1")._loopback_only
    assert not Dashboard("0.0.0.0")._loopback_only
