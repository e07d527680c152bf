"""Fetch throughput: bounded concurrency against strictly sequential, side by side in one run.

Serves 500 distinct Street View Static images from the local fake server
(``tests/pipeline/_fake_streetview.py``) with 50 ms of injected latency per request, and
downloads them (the server runs in a child process) through the panos stage's own machinery: ``HttpClient`` (rate
limiter, retries, one session per thread), ``RawCache.put_verified`` (temp file,
Pillow verify + load, rename) and ``run_bounded`` on a thread pool. Each mode
gets a fresh cache, so every image is really downloaded and decoded.

Ideal throughput is ``workers / latency`` (16 / 0.05 s = 320 images/s); the
goal is at least 10x sequential and 80% of ideal.

    .venv/bin/python bench/fetch.py [--n 500] [--latency-ms 50] [--workers 16]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from pipeline.panoramas._http import HttpClient, HttpSettings, RawCache, run_bounded  # noqa: E402


class _Remote:
    """The fake server in a child process: its request handling never competes for our GIL."""

    def __init__(self, url: str, api_key: str):
        self.url, self.api_key = url, api_key


def fetch_all(srv, n: int, workers: int, size: int, cache_dir: Path) -> tuple[float, int, float]:
    """Download images 0..n-1; return (wall seconds, bytes, client CPU seconds)."""
    settings = HttpSettings(timeout_s=10, max_retries=3, backoff_base_s=0.05, rate_per_s=-1)
    client = HttpClient(settings, secrets=[srv.api_key])
    cache = RawCache(cache_dir)
    url = f"{srv.url}/maps/api/streetview"

    def one(i: int) -> int:
        params = {"size": f"{size}x{size}", "pano": "P1", "heading": str(i), "pitch": "0", "fov": "90",
                  "key": srv.api_key}
        return len(client.get_image(url, params=params, cache=cache, cache_key=f"bench:{i}"))

    total = 0
    c0 = time.process_time()
    t0 = time.perf_counter()
    if workers <= 1:
        for i in range(n):
            total += one(i)
    else:
        with ThreadPoolExecutor(max_workers=workers) as ex:
            for _, fut in run_bounded(ex, one, range(n), window=2 * workers):
                total += fut.result()
    dt = time.perf_counter() - t0
    cpu = time.process_time() - c0
    client.close()
    return dt, total, cpu


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=500, help="images per mode")
    ap.add_argument("--latency-ms", type=float, default=50.0, help="latency the fake server adds to every answer")
    ap.add_argument("--workers", type=int, default=16, help="concurrency of the parallel mode")
    ap.add_argument("--size", type=int, default=256, help="side of each served JPEG")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)

    # The server renders and encodes every image before it starts, so the timed runs measure fetching only.
    cmd = [sys.executable, str(ROOT / "tests" / "pipeline" / "_fake_streetview.py"),
           "--latency-ms", str(args.latency_ms), "--warm-static", str(args.n), "--size", str(args.size)]
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        url, key = proc.stdout.readline().split()
        srv = _Remote(url, key)
        with tempfile.TemporaryDirectory() as tmp:
            seq_s, seq_bytes, seq_cpu = fetch_all(srv, args.n, 1, args.size, Path(tmp) / "seq")
            par_s, par_bytes, par_cpu = fetch_all(srv, args.n, args.workers, args.size, Path(tmp) / "par")
    finally:
        proc.stdin.close()
        proc.wait(timeout=30)
    assert seq_bytes == par_bytes
    lat = args.latency_ms / 1000.0
    seq_rate, par_rate = args.n / seq_s, args.n / par_s
    ideal_seq, ideal_par = 1 / lat, args.workers / lat
    res = {
        "n": args.n, "latency_ms": args.latency_ms, "workers": args.workers, "image_bytes_mean": seq_bytes // args.n,
        "sequential_s": round(seq_s, 3), "sequential_per_s": round(seq_rate, 1),
        "concurrent_s": round(par_s, 3), "concurrent_per_s": round(par_rate, 1),
        "speedup": round(par_rate / seq_rate, 2), "ideal_per_s": ideal_par,
        "fraction_of_ideal": round(par_rate / ideal_par, 3),
        "client_cpu_ms_per_image": round(1000 * (seq_cpu + par_cpu) / (2 * args.n), 2),
        "cpu_count": os.cpu_count(), "load_avg_1m": round(os.getloadavg()[0], 2),
    }
    print(f"Fetching {args.n} images ({res['image_bytes_mean']:,} bytes each) "
          f"with {args.latency_ms:g} ms injected latency:\n")
    print("| mode | workers | seconds | images/s | ideal images/s | % of ideal |")
    print("|---|---:|---:|---:|---:|---:|")
    print(f"| sequential | 1 | {seq_s:.2f} | {seq_rate:.1f} | {ideal_seq:.0f} "
          f"| {100 * seq_rate / ideal_seq:.0f}% |")
    print(f"| concurrent | {args.workers} | {par_s:.2f} | {par_rate:.1f} | {ideal_par:.0f} "
          f"| {100 * par_rate / ideal_par:.0f}% |")
    print(f"\nspeed-up {res['speedup']:.1f}x (goal >= 10x); "
          f"{100 * res['fraction_of_ideal']:.0f}% of ideal (goal >= 80%)")
    print(
        f"client CPU {res['client_cpu_ms_per_image']:.1f} ms per image (request, verify, cache write); "
        f"{res['cpu_count']} CPUs, load average {res['load_avg_1m']:.1f} during the run"
    )
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
