"""Serial link speed against the emulator: command round trip and joint-stream rate at 115200 and 1 Mbaud.

The emulator paces its bytes as a UART at the given baud rate would (both directions), so each round
trip is compared with the physical limit: the transmission time of the request and reply bytes.
Target: round trip < 2 x transmission time + 1 ms.

    .venv/bin/python benchmarks/bench_serial.py [--repeats 200]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from common import record  # noqa: E402

import twin  # noqa: E402, F401
from twin.control.emulator import CabinetEmulator  # noqa: E402
from twin.control.protocol import get_protocol  # noqa: E402
from twin.control.protocol.link import CabinetLink, transmission_time  # noqa: E402
from twin.control.protocol.messages import ReadJoints, ReadStatus, StreamWaypoints  # noqa: E402
from twin.control.serial_backend import SerialController  # noqa: E402
from twin.sim.cell import SimCell  # noqa: E402


def round_trips(link: CabinetLink, request, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        link.request(request)
        times.append(time.perf_counter() - t)
    return times


def measure(baud: int, repeats: int) -> dict:
    proto = get_protocol("twin")
    with CabinetEmulator(SimCell.build([]), baudrate=baud) as emu, SerialController(emu.url, baudrate=baud) as ctrl:
        ctrl._pump_stop.set()  # measure the link alone: no heartbeats in between
        ctrl._pump.join()
        link = ctrl.link
        out = {}
        for name, request in (("read_joints", ReadJoints()), ("status", ReadStatus())):
            frame = proto.encode_request(request, 1)
            rt = round_trips(link, request, repeats)
            reply_len = 9 + (25 if name == "read_joints" else 62)  # ACK payloads: 1 + 6x4; 3 + 25 + 24 + 10
            wire = transmission_time(len(frame) + reply_len, baud)
            med = statistics.median(rt)
            out[name] = {
                "bytes": len(frame) + reply_len,
                "transmission_ms": round(wire * 1e3, 3),
                "round_trip_median_ms": round(med * 1e3, 3),
                "round_trip_p90_ms": round(float(np.percentile(rt, 90)) * 1e3, 3),
                "ratio_to_transmission": round(med / wire, 3),
                "target_ms": round((2 * wire + 1e-3) * 1e3, 3),
                "meets_target": bool(med < 2 * wire + 1e-3),
            }
        # joint stream: batches of 16 waypoints (8 ms apart) kept apart from the cabinet's clock:
        # waypoints per second the link carries vs the bytes' limit
        q = tuple(float(v) for v in ctrl.read_joints())
        n_batches = max(5, repeats // 10)
        link.request(StreamWaypoints((0.0,), (q,), start=True))
        t0 = time.perf_counter()
        for i in range(n_batches):
            times = tuple(0.008 * (1 + 16 * i + k) for k in range(16))
            link.request(StreamWaypoints(times, (q,) * 16, end=i == n_batches - 1))
        dt = time.perf_counter() - t0
        batch = proto.encode_request(StreamWaypoints(times, (q,) * 16), 1)
        limit = 16 / transmission_time(len(batch) + 14, baud)
        out["stream"] = {
            "waypoints_per_s": round(16 * n_batches / dt, 1),
            "limit_waypoints_per_s": round(limit, 1),
            "ratio_to_limit": round(16 * n_batches / dt / limit, 3),
            "needed_at_125_hz": 125,
        }
        return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    results = {str(baud): measure(baud, args.repeats) for baud in (115200, 1_000_000)}
    a, b = results["115200"]["read_joints"], results["1000000"]["read_joints"]
    summary = (
        f"read_joints round trip {a['round_trip_median_ms']} ms at 115200 ({a['ratio_to_transmission']}x the "
        f"{a['transmission_ms']} ms wire time), {b['round_trip_median_ms']} ms at 1 Mbaud "
        f"({b['ratio_to_transmission']}x {b['transmission_ms']} ms); stream "
        f"{results['115200']['stream']['waypoints_per_s']:.0f} / {results['1000000']['stream']['waypoints_per_s']:.0f}"
        " waypoints/s"
    )
    record("serial", {"repeats": args.repeats, "results": results}, summary)


if __name__ == "__main__":
    main()
