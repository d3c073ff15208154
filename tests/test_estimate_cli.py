"""`quad-sim estimate`: output format, parameters, and one-line errors for bad input."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.estimate import estimate_main
from shared import quaternion as Q

HEADER = "t,gx,gy,gz,ax,ay,az,extra\n"


def write_log(path: Path, rows: int = 50, tilt_deg: float = 10.0) -> Path:
    """A resting IMU tilted about X, sampled at 100 Hz, with an extra ignored column."""
    a = Q.rotate_inv(Q.from_axis_angle((1.0, 0.0, 0.0), math.radians(tilt_deg)), (0, 0, 1))
    lines = [HEADER]
    for k in range(rows):
        lines.append(f"{k * 0.01:.2f},0,0,0,{a[0]:.6f},{a[1]:.6f},{a[2]:.6f},junk\n")
    path.write_text("".join(lines))
    return path


def run_main(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = estimate_main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def test_output_format_to_stdout(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = write_log(tmp_path / "imu.csv", rows=200)
    rc, out, err = run_main([str(log)], capsys)
    assert rc == 0 and err.count("\n") == 1 and err.startswith("quad-sim estimate: ")
    rows = list(csv.reader(out.splitlines()))
    assert rows[0] == ["t", "qw", "qx", "qy", "qz"]
    assert len(rows) == 201
    assert rows[1][0] == "0.00" and rows[-1][0] == "1.99"  # t echoed as written
    for r in rows[1:]:
        q = tuple(float(c) for c in r[1:])
        assert abs(math.sqrt(sum(c * c for c in q)) - 1.0) < 1e-6
    last = (float(rows[-1][1]), float(rows[-1][2]), float(rows[-1][3]), float(rows[-1][4]))
    assert Q.attitude_angles(last)[0] == pytest.approx(10.0, abs=0.2)  # start-up converged


def test_output_file_and_params(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = write_log(tmp_path / "imu.csv", rows=100)
    out_path = tmp_path / "q.csv"
    argv = [str(log), "-o", str(out_path), "--param", "acc_tau_s=0", "--param", "acc_weight=0"]
    argv.append("--param=startup_weight=0")  # the seed's filter (acc_tau_s 0) without weight
    rc, out, err = run_main(argv, capsys)
    assert (rc, out) == (0, "")
    # the one-line summary on stderr
    assert err == (
        "quad-sim estimate: 100 rows, 0.99 s at 100.0 Hz; final angle_x 0.00 deg, angle_y "
        "0.00 deg; gyro bias (0.000, 0.000, 0.000) deg/s; at rest 0 %; 0 samples ignored\n"
    )
    rows = out_path.read_text().splitlines()
    assert rows[0] == "t,qw,qx,qy,qz"
    assert rows[-1] == "0.99,1.000000000,0.000000000,0.000000000,0.000000000"  # no correction


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        ("", "1: header: empty file (expected a header row)"),
        ("t,gx,gy\n0,0,0\n", "1: header: expected at least 7 named columns"),
        ("0,0,0,0,0,0,1\n", "1: header: missing header row (first cell '0' is a number)"),
        (HEADER + "0,0,0,0,0,0,1\n0.01,0,x,0,0,0,1\n", "3: gy: not a number: 'x'"),
        (HEADER + "0,0,0,0,0,0,1\n0.01,0,0,0,0,0,\n", "3: az: not a number: ''"),
        (HEADER + "0,0,0,0,0,0,1\n0.01,0,0,0,nan,0,1\n", "3: ax: not finite: 'nan'"),
        (HEADER + "0,0,0,0,0,0,1\n0.01,0,0,0\n", "3: ax: missing (row has 4 of 7 columns)"),
        (
            HEADER + "0,0,0,0,0,0,1\n0.01,0,0,0,0,0,1\n0.01,0,0,0,0,0,1\n",
            "4: t: not increasing (0.01 after 0.01)",
        ),
        (HEADER + "0.5,0,0,0,0,0,1\n0.2,0,0,0,0,0,1\n", "3: t: not increasing (0.2 after 0.5)"),
    ],
)
def test_bad_input_gives_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str, expected: str
) -> None:
    log = tmp_path / "bad.csv"
    log.write_text(content)
    out_path = tmp_path / "out.csv"
    rc, _out, err = run_main([str(log), "-o", str(out_path)], capsys)
    assert rc == 2
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith(f"{log}:{expected}"), err
    assert not out_path.exists()  # no half-written output
    assert list(tmp_path.glob(".estimate-*")) == []


def test_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nope.csv"
    rc, _out, err = run_main([str(missing)], capsys)
    assert rc == 2
    assert err == f"{missing}: cannot open: No such file or directory\n"  # FILE: message


def test_not_utf8(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "bin.csv"
    log.write_bytes(HEADER.encode() + b"0,0,0,0,0,0,\xff\n")
    rc, _out, err = run_main([str(log)], capsys)
    assert rc == 2 and err.count("\n") == 1
    assert err.startswith(f"{log}:") and "not UTF-8" in err


@pytest.mark.parametrize(
    ("param", "expected"),
    [
        ("nope=1", "--param 'nope': unknown parameter"),
        ("acc_weight", "--param 'acc_weight': expected NAME=VALUE"),
        ("acc_weight=abc", "--param acc_weight: not a number: 'abc'"),
        ("acc_weight=5", "--param acc_weight: 5 outside 0..1"),
    ],
)
def test_bad_param(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], param: str, expected: str
) -> None:
    log = write_log(tmp_path / "imu.csv")
    rc, out, err = run_main([str(log), "--param", param], capsys)
    assert rc == 2 and out == ""
    assert err.startswith(f"quad-sim estimate: error: {expected}") and err.count("\n") == 1


def test_usage_error_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    rc, _out, err = run_main([], capsys)
    assert rc == 2
    assert err.startswith("quad-sim estimate: error: ") and err.count("\n") == 1


def test_help_exits_0(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _err = run_main(["--help"], capsys)
    assert rc == 0 and "acc_weight" in out


def test_python_dash_m_entry(tmp_path: Path) -> None:
    log = write_log(tmp_path / "imu.csv", rows=20)
    ok = subprocess.run(
        [sys.executable, "-m", "onboard.estimate", str(log)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.startswith("t,qw,qx,qy,qz\n") and ok.stdout.count("\n") == 21
    bad = subprocess.run(
        [sys.executable, "-m", "onboard.estimate", str(tmp_path / "missing.csv")],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and bad.stdout == ""


def test_quad_sim_console_script(tmp_path: Path) -> None:
    """The real entry point users run: `quad-sim estimate` (onboard/cli.py dispatches)."""
    exe = Path(sys.executable).with_name("quad-sim")
    if not exe.exists():
        pytest.skip("quad-sim console script not installed next to the interpreter")
    log = write_log(tmp_path / "imu.csv", rows=30)
    out_path = tmp_path / "q.csv"
    ok = subprocess.run(
        [str(exe), "estimate", str(log), "-o", str(out_path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert ok.returncode == 0, ok.stderr
    assert out_path.read_text().splitlines()[0] == "t,qw,qx,qy,qz"
    bad = tmp_path / "bad.csv"
    bad.write_text(HEADER + "0,0,0,0,0,0,1\n0,0,0,0,0,0,1\n")
    res = subprocess.run(
        [str(exe), "estimate", str(bad)], capture_output=True, text=True, timeout=60, check=False
    )
    assert res.returncode == 2
    assert res.stderr == f"{bad}:3: t: not increasing (0 after 0)\n"


def test_stdout_closed_early_is_quiet(tmp_path: Path) -> None:
    log = write_log(tmp_path / "imu.csv", rows=20000)
    proc = subprocess.Popen(
        [sys.executable, "-m", "onboard.estimate", str(log)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.read(100)
    proc.stdout.close()  # like `| head -c 100`
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 1
    assert "Traceback" not in err and err == ""


def test_utf8_bom_header_is_accepted(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "bom.csv"
    log.write_bytes(b"\xef\xbb\xbf" + (HEADER + "0,0,0,0,0,0,1\n").encode())
    rc, out, err = run_main([str(log)], capsys)
    assert rc == 0 and err.startswith("quad-sim estimate: 1 rows,") and out.count("\n") == 2


@settings(max_examples=150, deadline=None)
@given(
    body=st.lists(
        st.lists(
            st.one_of(
                st.floats(allow_nan=True, allow_infinity=True).map(repr),
                st.text(alphabet='0123456789.-+eEnaif x,"\n', max_size=8),
            ),
            max_size=9,
        ),
        max_size=12,
    ),
    header=st.booleans(),
)
def test_fuzz_any_csv_gives_output_or_one_line_error(body: list[list[str]], header: bool) -> None:
    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "fuzz.csv"
        text = (HEADER if header else "") + "".join(",".join(r) + "\n" for r in body)
        log.write_text(text)
        out_path = Path(d) / "out.csv"
        rc = estimate_main([str(log), "-o", str(out_path)])
        assert rc in (0, 2)
        if rc == 0:
            rows = out_path.read_text().splitlines()
            assert rows[0] == "t,qw,qx,qy,qz"
            for r in rows[1:]:
                assert all(math.isfinite(float(c)) for c in r.split(",")[1:])
        else:
            assert not out_path.exists()


def test_gyro_cal_removes_a_large_offset(tmp_path: Path) -> None:
    """A resting, level sensor with a 0.05 rad/s gyro offset: beyond what the seed's
    filter follows by itself at rest (docs/ESTIMATOR.md), fine with --gyro-cal; the
    default at-rest filter finds it itself (rest detection)."""
    lines = [HEADER]
    for k in range(2000):  # 20 s at 100 Hz
        lines.append(f"{k * 0.01:.2f},0.05,-0.03,0.01,0,0,1,\n")
    log = tmp_path / "biased.csv"
    log.write_text("".join(lines))

    def final_tilt(extra: list[str]) -> float:
        out_path = tmp_path / "q.csv"
        assert estimate_main([str(log), "-o", str(out_path), *extra]) == 0
        last = out_path.read_text().splitlines()[-1].split(",")
        return Q.tilt_deg((float(last[1]), float(last[2]), float(last[3]), float(last[4])))

    seed = ["--param", "acc_tau_s=0"]
    assert final_tilt(seed) > 5.0
    assert final_tilt([*seed, "--gyro-cal", "1"]) < 0.05
    assert final_tilt([]) < 0.05
    assert final_tilt(["--gyro-cal", "1"]) < 0.05


def test_gyro_cal_range(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = write_log(tmp_path / "imu.csv")
    rc, _out, err = run_main([str(log), "--gyro-cal", "-1"], capsys)
    assert rc == 2 and err == "quad-sim estimate: error: --gyro-cal -1: outside 0..3600 s\n"
