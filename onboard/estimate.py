"""`quad-sim estimate IMU.csv [-o OUT.csv] [--param NAME=VALUE ...]`.

Runs :class:`onboard.imu_horizon.ImuHorizon` alone over a recorded IMU log, so
users can judge the filter on their own sensor data. Input: CSV with a header
row; the first 7 columns are ``t`` [s], gyro x/y/z [rad/s], accel x/y/z [g]
(body-frame specific force, about (0, 0, +1) level at rest); further columns
are ignored (the BROAD files work as they are). Output: CSV ``t,qw,qx,qy,qz``,
one row per input row, ``q`` rotating body vectors into the world frame (world
Z up; the initial heading is arbitrary).

The file is streamed row by row. After a run, one summary line goes to stderr
(``quad-sim estimate: N rows, T s at F Hz; final angle_x/angle_y; gyro bias; at rest
P %; K samples ignored``). Bad input gives one line
``FILE:LINE: column: message`` on stderr (``FILE: message`` when it is about the whole
file: it cannot be opened or written) and exit status 2; usage errors give
one ``quad-sim estimate: error: ...`` line and exit 2.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import itertools
import math
import os
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from typing import NoReturn, TextIO

from onboard.errors import OnboardError
from onboard.helptext import TABLES
from onboard.imu_horizon import ImuHorizon
from shared.helptext import document_one
from shared.quaternion import attitude_angles

PROG = "quad-sim estimate"
COLUMNS = ("t", "gx", "gy", "gz", "ax", "ay", "az")
"""Names used in error messages for the first 7 columns (the input's own names are not checked)."""
EXIT_OK = 0
EXIT_USAGE = 2
EXIT_BROKEN_PIPE = 1


class InputError(OnboardError):
    """A problem in the input file, already formatted as ``FILE:LINE: column: message``."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise InputError(f"{PROG}: error: {message}")


DESCRIPTION = "Run the IMU_Horizon attitude estimator over a recorded IMU CSV log."


def epilog() -> str:
    """The parameter names ``--param`` accepts (above the examples)."""
    names = ", ".join(t.name for t in ImuHorizon.TUNABLES)
    return f"Estimator parameters (--param): {names}. See docs/ESTIMATOR.md."


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``quad-sim estimate``'s arguments (also on its entry in ``quad-sim --help``'s tree)."""
    p.add_argument("imu", metavar="IMU.csv", help="t [s], gyro x/y/z [rad/s], accel x/y/z [g]")
    p.add_argument("-o", "--output", metavar="OUT.csv", help="write here instead of stdout")
    p.add_argument(
        "--gyro-cal",
        type=float,
        default=0.0,
        metavar="S",
        help="subtract the mean gyro of the first S seconds (sensor at rest then); default 0",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set an estimator parameter (repeatable)",
    )


def _parser() -> _Parser:
    p = _Parser(prog=PROG, description=DESCRIPTION, epilog=epilog())
    add_arguments(p)
    document_one(p, TABLES, "estimate")
    return p


def _apply_params(est: ImuHorizon, specs: list[str]) -> None:
    known = {t.name: t for t in ImuHorizon.TUNABLES}
    for spec in specs:
        name, sep, text = spec.partition("=")
        name = name.strip()
        if not sep:
            raise InputError(f"{PROG}: error: --param {spec!r}: expected NAME=VALUE")
        tunable = known.get(name)
        if tunable is None:
            raise InputError(
                f"{PROG}: error: --param {name!r}: unknown parameter (known: {', '.join(known)})"
            )
        try:
            value = float(text)
        except ValueError:
            raise InputError(f"{PROG}: error: --param {name}: not a number: {text!r}") from None
        if not tunable.check(value):
            raise InputError(
                f"{PROG}: error: --param {name}: {value:g} outside {tunable.lo:g}..{tunable.hi:g}"
            )
        setattr(est, name, value)


def read_imu_rows(path: str, stream: TextIO) -> Iterator[tuple[str, list[float]]]:
    """Yield ``(t_text, [t, gx, gy, gz, ax, ay, az])`` per data row; raise :class:`InputError`."""
    reader = csv.reader(stream)
    try:
        header = next(reader, None)
        if header is None:
            raise InputError(f"{path}:1: header: empty file (expected a header row)")
        names = [h.strip() for h in header]
        if len(names) < len(COLUMNS) or not all(names[: len(COLUMNS)]):
            raise InputError(
                f"{path}:1: header: expected at least {len(COLUMNS)} named columns "
                f"({', '.join(COLUMNS)}), got {len(names)}"
            )
        if _looks_numeric(names[0]):
            raise InputError(
                f"{path}:1: header: missing header row (first cell {names[0]!r} is a number)"
            )
        prev_t = -math.inf
        for row in reader:
            line = reader.line_num
            if not row or (len(row) == 1 and not row[0].strip()):
                continue
            if len(row) < len(COLUMNS):
                col = COLUMNS[len(row)]
                raise InputError(
                    f"{path}:{line}: {col}: missing (row has {len(row)} of {len(COLUMNS)} columns)"
                )
            values: list[float] = []
            for i, col in enumerate(COLUMNS):
                cell = row[i].strip()
                try:
                    v = float(cell)
                except ValueError:
                    raise InputError(f"{path}:{line}: {col}: not a number: {cell!r}") from None
                if not math.isfinite(v):
                    raise InputError(f"{path}:{line}: {col}: not finite: {cell!r}")
                values.append(v)
            t = values[0]
            if t <= prev_t:
                raise InputError(f"{path}:{line}: t: not increasing ({t:.9g} after {prev_t:.9g})")
            prev_t = t
            yield row[0].strip(), values
    except csv.Error as exc:
        raise InputError(f"{path}:{reader.line_num}: csv: {exc}") from None
    except UnicodeDecodeError as exc:
        raise InputError(
            f"{path}:{reader.line_num + 1}: csv: not UTF-8 text ({exc.reason})"
        ) from None


def _looks_numeric(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


@dataclass(frozen=True, slots=True)
class RunSummary:
    """What :func:`run` did: rows, the first and last time stamp, rows at rest."""

    rows: int
    t_first: float
    t_last: float
    rest_rows: int

    def line(self, est: ImuHorizon) -> str:
        """The one-line summary printed on stderr (with the estimator's final state)."""
        span = self.t_last - self.t_first
        rate = (self.rows - 1) / span if span > 0.0 else 0.0
        # (rounded, then + 0.0: no "-0.00")
        ax, ay, _ = (round(a, 2) + 0.0 for a in attitude_angles(est.q))
        bx, by, bz = (round(math.degrees(b), 3) + 0.0 for b in est.bias)
        rest = 100.0 * self.rest_rows / self.rows if self.rows else 0.0
        return (
            f"{PROG}: {self.rows} rows, {span:.2f} s at {rate:.1f} Hz; final angle_x "
            f"{ax:.2f} deg, angle_y {ay:.2f} deg; gyro bias ({bx:.3f}, {by:.3f}, {bz:.3f}) "
            f"deg/s; at rest {rest:.0f} %; {est.rejected} samples ignored"
        )


def run(
    est: ImuHorizon, path: str, stream: TextIO, out: TextIO, gyro_cal_s: float = 0.0
) -> RunSummary:
    """Estimate over ``stream`` (named ``path`` in errors), writing CSV to ``out``.

    ``gyro_cal_s`` > 0: the mean gyro of the rows in the first ``gyro_cal_s`` seconds
    (the sensor must be at rest then) is subtracted from every row, as the firmware's
    MPU6050 driver does at start-up; those rows are buffered until the mean is known.
    """
    out.write("t,qw,qx,qy,qz\n")
    rows = read_imu_rows(path, stream)
    offset = (0.0, 0.0, 0.0)
    pending: list[tuple[str, list[float]]] = []
    if gyro_cal_s > 0.0:
        for row in rows:
            pending.append(row)
            if row[1][0] - pending[0][1][0] >= gyro_cal_s:
                break
        if pending:
            k = 1.0 / len(pending)
            offset = (
                k * sum(r[1][1] for r in pending),
                k * sum(r[1][2] for r in pending),
                k * sum(r[1][3] for r in pending),
            )
    ox, oy, oz = offset
    prev_t: float | None = None
    t_first = 0.0
    update = est.update
    n = 0
    n_rest = 0
    for t_text, (t, gx, gy, gz, ax, ay, az) in itertools.chain(pending, rows):
        if prev_t is None:
            dt = 0.0
            t_first = t
        else:
            dt = t - prev_t
        prev_t = t
        qw, qx, qy, qz = update((gx - ox, gy - oy, gz - oz), (ax, ay, az), dt)
        out.write(f"{t_text},{qw:.9f},{qx:.9f},{qy:.9f},{qz:.9f}\n")
        n += 1
        n_rest += est.rest
    return RunSummary(n, t_first, t_first if prev_t is None else prev_t, n_rest)


def estimate_main(argv: list[str]) -> int:
    """Entry point of ``quad-sim estimate`` (``argv`` without the subcommand); exit status."""
    try:
        try:
            args = _parser().parse_args(argv)
        except SystemExit as exc:  # --help
            return int(exc.code or 0)
        est = ImuHorizon()
        _apply_params(est, args.param)
        gyro_cal: float = args.gyro_cal
        if not 0.0 <= gyro_cal <= 3600.0:
            raise InputError(f"{PROG}: error: --gyro-cal {gyro_cal:g}: outside 0..3600 s")
        path: str = args.imu
        try:
            stream = open(path, encoding="utf-8-sig", newline="")  # noqa: SIM115
        except OSError as exc:
            raise InputError(f"{path}: cannot open: {exc.strerror or exc}") from None
        with stream:
            if args.output is None:
                try:
                    summary = run(est, path, stream, sys.stdout, gyro_cal)
                    sys.stdout.flush()
                except BrokenPipeError:
                    # the reader went away (`| head`): stop quietly, like other filters
                    devnull = os.open(os.devnull, os.O_WRONLY)
                    os.dup2(devnull, sys.stdout.fileno())
                    os.close(devnull)
                    return EXIT_BROKEN_PIPE
            else:
                summary = _run_to_file(est, path, stream, args.output, gyro_cal)
    except InputError as exc:
        sys.stdout.flush()
        sys.stderr.write(f"{exc}\n")
        return EXIT_USAGE
    sys.stderr.write(summary.line(est) + "\n")
    return EXIT_OK


def _run_to_file(
    est: ImuHorizon, path: str, stream: TextIO, out_path: str, gyro_cal: float
) -> RunSummary:
    """Write through a temporary file renamed into place, so errors leave no half file."""
    out_dir = os.path.dirname(os.path.abspath(out_path))
    try:
        fd, tmp = tempfile.mkstemp(prefix=".estimate-", suffix=".csv", dir=out_dir)
    except OSError as exc:
        raise InputError(f"{out_path}: cannot write: {exc.strerror or exc}") from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as out:
            summary = run(est, path, stream, out, gyro_cal)
        try:
            os.replace(tmp, out_path)
        except OSError as exc:
            raise InputError(f"{out_path}: cannot write: {exc.strerror or exc}") from None
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return summary


if __name__ == "__main__":
    raise SystemExit(estimate_main(sys.argv[1:]))
