"""Lockstep speed: simulated seconds per wall second, controller + estimator + plant.

    .venv/bin/python bench/sim_speed.py [--duration 20] [--repeat 5] [--profile]

Flies 1 s on the ground, then ``--duration`` s of flight with a tilt every
second, at the configured 500 Hz control / 1 kHz plant rates, with vibration
and noise on (the default config). Reports wall and CPU time, the real-time
factor, the cost per control period, and the split between the plant + sensor
model (World.advance) and the firmware (FlightController.step, of which
IMU_Horizon.update). ``--profile`` adds the cProfile top 15 (by own time).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import statistics
import time

from onboard.sim import Simulation
from shared.ids import SetpointFlag
from shared.messages import Setpoint

ARM = int(SetpointFlag.ARM)


def fly(sim: Simulation, duration: float) -> None:
    sim.step_until(1.0)
    sim.send_setpoint(0.0, flags=ARM)
    end = sim.t + duration
    k = 0
    while sim.t < end - 1e-9:  # setpoints at 10 Hz, the tilt flips every second
        sim.deliver(Setpoint(0.52, 3.0 if (k // 10) % 2 else -3.0, 0.0, 0.0, ARM))
        sim.step_until(min(end, sim.t + 0.1))
        k += 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument(
        "--repeat", type=int, default=5, help="runs; the best and the median are reported"
    )
    args = ap.parse_args()
    runs = []
    load0 = os.getloadavg()[0]
    sim = Simulation(seed=1)
    for _ in range(args.repeat):
        sim = Simulation(seed=1)
        w0, c0 = time.perf_counter(), time.process_time()
        fly(sim, args.duration)
        runs.append((time.perf_counter() - w0, time.process_time() - c0))
    simulated = sim.t
    periods = sim.k
    wall = min(r[0] for r in runs)
    cpu = min(r[1] for r in runs)
    med_wall = statistics.median(r[0] for r in runs)
    print(
        f"simulated {simulated:.1f} s ({periods} control periods, "
        f"{periods * sim.substeps} plant steps), best of {args.repeat} runs"
    )
    print(f"wall {wall:.3f} s (median {med_wall:.3f} s), cpu {cpu:.3f} s")
    print(
        f"real-time factor: {simulated / wall:.1f}x wall (median {simulated / med_wall:.1f}x), "
        f"{simulated / cpu:.1f}x cpu"
    )
    print(
        f"per control period: {cpu / periods * 1e6:.1f} us cpu "
        f"(median {statistics.median(r[1] for r in runs) / periods * 1e6:.1f} us)"
    )
    print(f"load average (1 min): {load0:.2f} before, {os.getloadavg()[0]:.2f} after the runs")

    # split: time the parts on the same state
    n = 5000
    w = sim.world
    fc = sim.fc
    motors = fc.motors
    c0 = time.process_time()
    for _ in range(n):
        w.advance(motors, sim.substeps)
    t_world = (time.process_time() - c0) / n
    gyro, accel = w.read_imu()
    c0 = time.process_time()
    for _ in range(n):
        fc.imu.update(gyro, accel, sim.dt)
    t_imu = (time.process_time() - c0) / n
    t = sim.t
    c0 = time.process_time()
    for i in range(n):
        fc.step(t + i * 1e-6, gyro, accel)
    t_fc = (time.process_time() - c0) / n
    print(
        f"split per period: plant+sensor {t_world * 1e6:.1f} us, firmware {t_fc * 1e6:.1f} us "
        f"(IMU_Horizon.update {t_imu * 1e6:.1f} us)"
    )
    if args.profile:
        prof = cProfile.Profile()
        sim2 = Simulation(seed=1)
        prof.enable()
        fly(sim2, min(args.duration, 5.0))
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(15)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
