"""sbgECom decoder benchmark: throughput on one core with the Ellipse's message mix, and a fuzz run.

    python bench/bench_sbg_decoder.py [--seconds 600] [--fuzz-inputs 100000] [--out bench/results/sbg_decoder.json]

The stream is SYNTHETIC (written by drivers.sbgecom's encoder; no real capture exists): per second of
device time IMU_SHORT 200 Hz, MAG 50 Hz, EKF_EULER 50 Hz, STATUS and UTC_TIME 1 Hz (302 frames/s).
It is fed in serial-read-sized chunks. Reported: frames/s (FrameDecoder), logs/s (LogDecoder),
measurements/s (LogDecoder + conversion to companion.types with the online device clock), CRC
throughput, the CPU share of one core at the real rate, and the CPU share of the whole serial driver
(SbgSerialSource on a pseudo-terminal fed at the real rate, every 2 ms, by a separate writer process)
beside the floor of the same wake-ups with a bare asyncio reader. The fuzz run feeds random and
mutated streams in random chunks and checks that nothing raises and every byte is accounted for.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import subprocess
import sys
import tempfile
import time
import tty
from provenance import stamped  # bench/provenance.py
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion.config import ImuSensor
from drivers import sbgecom as s
from drivers.sbg import DeviceClock, SbgConverter, SbgSerialSource

RATES_HZ = {"IMU_SHORT": 200, "MAG": 50, "EKF_EULER": 50, "STATUS": 1, "UTC_TIME": 1}
FRAMES_PER_S = sum(RATES_HZ.values())


def synthetic_stream(seconds: int, rng: random.Random) -> bytes:
    """SYNTHETIC device output in emission order."""
    frames = []
    for k in range(seconds * 200):
        t = 1_000_000 + 5000 * k
        a = (rng.gauss(0, 0.5), rng.gauss(0, 0.5), rng.gauss(-9.81, 0.5))
        w = (rng.gauss(0, 0.1), rng.gauss(0, 0.1), rng.gauss(0, 0.1))
        frames.append(s.encode_log(s.ImuShort(t, 0x3FF, a, w, 25.0)))
        if k % 4 == 0:
            frames.append(s.encode_log(s.Mag(t, 0x1FF, (0.3, 0.1, 0.9), a)))
            frames.append(
                s.encode_log(s.EkfEuler(t, (0.01, -0.02, rng.uniform(-3, 3)), (0.01, 0.01, 0.05), 0x37, 0.17, 0.6))
            )
        if k % 200 == 0:
            frames.append(s.encode_log(s.Status(t, 0x7F, 0, 0x1F, 0, k // 200, 12)))
            frames.append(s.encode_log(s.UtcTime(t, 1 << 1, 2025, 2, 17, 0, 0, k // 200 % 60, 0, 0)))
    return b"".join(frames)


def chunks(data: bytes, size: int) -> list[bytes]:
    return [data[i : i + size] for i in range(0, len(data), size)]


def timed(run) -> tuple[float, float, int]:
    """(wall s, CPU s of this process, items) of run()."""
    wall, cpu = time.perf_counter(), time.process_time()
    n = run()
    return time.perf_counter() - wall, time.process_time() - cpu, n


def throughput(stream: bytes, chunk_bytes: int) -> dict:
    parts = chunks(stream, chunk_bytes)

    def frames() -> int:
        dec = s.FrameDecoder()
        return sum(len(dec.feed(p)) for p in parts)

    def logs() -> int:
        dec = s.LogDecoder()
        return sum(len(dec.feed(p)) for p in parts)

    def measurements() -> int:
        dec, conv = s.LogDecoder(), SbgConverter(DeviceClock.online())
        n = 0
        for p in parts:
            for entry in dec.feed(p):
                n += conv.convert(entry, entry.time_stamp_us * 1e-6 + 0.001) is not None
        return n

    rows = {}
    for name, run in (("frames", frames), ("logs", logs), ("measurements", measurements)):
        wall, cpu, n = timed(run)
        rows[name] = {"items": n, "wall_s": wall, "cpu_s": cpu, "per_s": n / cpu}
    return rows


def crc_throughput(stream: bytes) -> dict:
    data = stream[: 1 << 20]
    out = {}
    for name, fn, repeat in (
        ("crc16_kermit (binascii)", s.crc16_kermit, 20),
        ("crc16_kermit_table (Python)", s.crc16_kermit_table, 1),
    ):
        wall, cpu, _ = timed(lambda fn=fn, repeat=repeat: [fn(data) for _ in range(repeat)] and 0)
        out[name] = {"MB_per_s": repeat * len(data) / cpu / 1e6}
    return out


def mutate(data: bytes, rng: random.Random) -> bytes:
    buf = bytearray(data)
    for _ in range(rng.randrange(1, 6)):
        op = rng.randrange(6)
        i = rng.randrange(len(buf) + 1)
        if op == 0 and buf:
            buf[min(i, len(buf) - 1)] ^= 1 << rng.randrange(8)
        elif op == 1:
            buf[i:i] = rng.randbytes(rng.randrange(1, 40))
        elif op == 2:
            del buf[i : i + rng.randrange(1, 40)]
        elif op == 3:
            buf[i:i] = rng.choice((b"\xff\x5a", b"\xff", b"\xff\x5a\x2c\x00\xff\x0f", b"$GPGGA,,,*47\r\n"))
        elif op == 4:
            j = rng.randrange(len(buf) + 1)
            buf[i:i] = buf[min(i, j) : max(i, j)][:200]
        else:
            del buf[i:]
    return bytes(buf)


def fuzz(stream: bytes, n_inputs: int, rng: random.Random) -> dict:
    """Random and mutated inputs, each fed in random chunks to a fresh decoder and to one long-lived one."""
    persistent = s.LogDecoder()
    fed_persistent = 0
    exceptions, violations, logs = 0, 0, 0
    wall = time.perf_counter()
    for k in range(n_inputs):
        if k % 3 == 0:
            data = rng.randbytes(rng.randrange(0, 512))
        else:
            start = rng.randrange(0, len(stream) - 2048)
            data = mutate(stream[start : start + rng.randrange(0, 2048)], rng)
        dec = s.LogDecoder()
        try:
            pos = 0
            while pos < len(data):
                step = rng.randrange(1, 300)
                logs += len(dec.feed(data[pos : pos + step]))
                persistent.feed(data[pos : pos + step])
                pos += step
            dec.finish()
        except Exception:
            exceptions += 1
            continue
        fed_persistent += len(data)
        c = dec.counters
        if (
            c["frame_bytes"] + c["skipped_bytes"] + c["truncated_bytes"] != len(data)
            or c["logs"] != c["frames"] - c["unknown_logs"] - c["short_payload"]
        ):
            violations += 1
    persistent.finish()
    c = persistent.counters
    persistent_ok = c["frame_bytes"] + c["skipped_bytes"] + c["truncated_bytes"] == fed_persistent
    return {
        "inputs": n_inputs,
        "exceptions": exceptions,
        "accounting_violations": violations,
        "persistent_decoder_accounting_ok": persistent_ok,
        "logs_decoded": logs,
        "persistent_counters": dict(c),
        "wall_s": time.perf_counter() - wall,
    }


_PACED_WRITER = """
import os, sys, time
fd, rate = int(sys.argv[1]), float(sys.argv[3])
data = open(sys.argv[2], "rb").read()
t0, sent = time.monotonic(), 0
while sent < len(data):
    due = min(len(data), int((time.monotonic() - t0) * rate))
    while sent < due:
        sent += os.write(fd, data[sent:due])
    time.sleep(0.002)
"""


def _paced_writer(master: int, path: str, bytes_per_s: float) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", _PACED_WRITER, str(master), path, str(bytes_per_s)], pass_fds=(master,)
    )


def live_cpu_share(stream: bytes, stream_seconds: int, live_seconds: float) -> dict:
    """CPU of this process while SbgSerialSource reads a pty fed at the real rate by another process,
    and the same for a bare reader (add_reader + os.read only): the floor of the wake-ups alone."""
    data = stream[: int(len(stream) * live_seconds / stream_seconds)]
    rate = len(stream) / stream_seconds
    expected = sum(not isinstance(x, (s.Status, s.UtcTime)) for x in s.LogDecoder().feed(data))
    master, slave = os.openpty()
    tty.setraw(slave)
    source = SbgSerialSource(ImuSensor(port=os.ttyname(slave), baud=921600), reconnect_s=0.05)

    async def consume() -> int:
        n = 0
        async for _ in source:
            n += 1
            if n == expected:
                return n

    async def driver(path: str) -> dict:
        task = asyncio.create_task(consume())
        while not source.counters["opens"]:  # open() flushes the input: start writing after it
            await asyncio.sleep(0.01)
        wall, cpu = time.perf_counter(), time.process_time()
        writer = _paced_writer(master, path, rate)
        n = await asyncio.wait_for(task, live_seconds + 30)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        writer.wait()
        return {
            "seconds": wall,
            "measurements": n,
            "cpu_s": cpu,
            "cpu_share_pct": 100.0 * cpu / wall,
            "reads": source.counters["reads"],
            "counters": dict(source.counters),
        }

    async def bare(path: str) -> dict:
        loop = asyncio.get_running_loop()
        reads = [0, 0]

        def on_readable() -> None:
            reads[0] += 1
            reads[1] += len(os.read(slave, 65536))

        loop.add_reader(slave, on_readable)
        wall, cpu = time.perf_counter(), time.process_time()
        writer = _paced_writer(master, path, rate)
        while reads[1] < len(data):
            await asyncio.sleep(0.05)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        loop.remove_reader(slave)
        writer.wait()
        return {"seconds": wall, "cpu_s": cpu, "cpu_share_pct": 100.0 * cpu / wall, "reads": reads[0]}

    with tempfile.NamedTemporaryFile(suffix=".sbg") as f:
        f.write(data)
        f.flush()
        result = asyncio.run(driver(f.name))
        result["bare_reader"] = asyncio.run(bare(f.name))
    os.close(master)
    os.close(slave)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=int, default=600, help="device seconds of synthetic output")
    parser.add_argument("--chunk-bytes", type=int, default=512, help="bytes per feed() (one serial read)")
    parser.add_argument("--fuzz-inputs", type=int, default=100_000)
    parser.add_argument(
        "--live-seconds",
        type=float,
        default=10.0,
        help="seconds of real-rate streaming through a pty for the driver's CPU share (0: skip)",
    )
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "sbg_decoder.json")
    args = parser.parse_args(argv)

    rng = random.Random(args.seed)
    stream = synthetic_stream(args.seconds, rng)
    rows = throughput(stream, args.chunk_bytes)
    crc = crc_throughput(stream)
    fuzz_result = fuzz(stream, args.fuzz_inputs, rng)
    live = live_cpu_share(stream, args.seconds, args.live_seconds) if args.live_seconds > 0 else None

    print(
        f"synthetic stream: {args.seconds} s of device time, {len(stream)} bytes, {FRAMES_PER_S} frames/s "
        f"({', '.join(f'{k} {v} Hz' for k, v in RATES_HZ.items())}), fed in {args.chunk_bytes}-byte chunks"
    )
    print(f"{'stage':<14}{'items':>10}{'CPU s':>9}{'items/s (1 core)':>19}{'x real rate':>13}{'CPU share':>11}")
    for name, r in rows.items():
        real = FRAMES_PER_S if name != "measurements" else 300  # STATUS and UTC_TIME yield no measurement
        r["x_real_rate"] = r["per_s"] / real
        r["cpu_share_at_real_rate_pct"] = 100.0 * real / r["per_s"]
        print(
            f"{name:<14}{r['items']:>10}{r['cpu_s']:>9.3f}{r['per_s']:>19,.0f}{r['x_real_rate']:>13,.0f}"
            f"{r['cpu_share_at_real_rate_pct']:>10.3f}%"
        )
    for name, r in crc.items():
        print(f"{name:<30}{r['MB_per_s']:>10.2f} MB/s")
    if live:
        floor = live["bare_reader"]
        print(
            f"SbgSerialSource on a pty at the real rate: {live['measurements']} measurements, {live['reads']} reads"
            f" in {live['seconds']:.1f} s, CPU {live['cpu_s']:.3f} s = {live['cpu_share_pct']:.2f}% of one core"
            f" (bare asyncio reader, {floor['reads']} reads: {floor['cpu_share_pct']:.2f}%)"
        )
    f = fuzz_result
    print(
        f"fuzz: {f['inputs']} inputs in {f['wall_s']:.1f} s, exceptions {f['exceptions']}, "
        f"accounting violations {f['accounting_violations']}, persistent decoder consistent "
        f"{f['persistent_decoder_accounting_ok']}, logs decoded {f['logs_decoded']}"
    )

    result = {
        "stream": {
            "seconds": args.seconds,
            "bytes": len(stream),
            "frames_per_s": FRAMES_PER_S,
            "rates_hz": RATES_HZ,
            "chunk_bytes": args.chunk_bytes,
            "synthetic": True,
        },
        "throughput": rows,
        "crc": crc,
        "fuzz": fuzz_result,
        "live_serial": live,
        "python": sys.version.split()[0],
        "seed": args.seed,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(stamped(result), indent=2) + "\n")
    print(f"wrote {args.out}")
    ok = f["exceptions"] == 0 and f["accounting_violations"] == 0 and f["persistent_decoder_accounting_ok"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
