#!/usr/bin/env python3
"""3D FFT benchmark: qobm (Rust, rustfft + rayon) against scipy.fft (pocketfft) in one run.

    python3 benches/fft_vs_scipy.py                 # default shapes, 2 threads
    python3 benches/fft_vs_scipy.py --kind c2c --kind r2c --kind c2r --markdown out.md

For each shape it times, back to back in the same run:
  c2c  qobm fft::fft3 (in place, forward)        vs scipy.fft.fftn(x, workers=2), complex64
  r2c  qobm fft::rfft3 (allocates its output)    vs scipy.fft.rfftn(x, workers=2), float32
  c2r  qobm fft::irfft3 (allocates its output)   vs scipy.fft.irfftn(X, s, workers=2)
in --rounds rounds that alternate which side runs first; each round is --warmup untimed runs
then --reps timed ones. The table gives the median and the minimum over all timed runs
(wall clock), and the median CPU time of the whole process (all threads) as a second
measure on a shared machine, with the 1-minute load average during the measurement.

numpy and scipy come from a virtual environment at benches/.venv, created on first use
(`python3 -m venv benches/.venv && benches/.venv/bin/pip install numpy scipy threadpoolctl`).
The qobm timings come from the example binary `fft_bench`, built here with
`cargo build --release -p qobm-core --example fft_bench`.

Not part of CI (it takes minutes); run it by hand on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
VENV = HERE / ".venv"
DEFAULT_SHAPES = ["64x256x256", "128x512x512", "60x240x240", "100x300x300"]


def ensure_venv() -> None:
    """Re-executes this script inside benches/.venv (creating it) unless numpy/scipy import."""
    try:
        import numpy  # noqa: F401
        import scipy.fft  # noqa: F401

        return
    except ImportError:
        pass
    py = VENV / "bin" / "python"
    if Path(sys.prefix).resolve() == VENV.resolve():
        sys.exit("numpy/scipy missing inside benches/.venv: "
                 "benches/.venv/bin/pip install numpy scipy threadpoolctl")
    if not py.exists():
        print(f"creating {VENV} (numpy, scipy, threadpoolctl)", file=sys.stderr)
        subprocess.check_call([sys.executable, "-m", "venv", str(VENV)])
        subprocess.check_call([str(py), "-m", "pip", "install", "-q",
                               "numpy", "scipy", "threadpoolctl"])
    os.execv(str(py), [str(py), str(Path(__file__).resolve()), *sys.argv[1:]])


def parse_shape(s: str) -> tuple[int, int, int]:
    parts = [int(p) for p in s.lower().split("x")]
    if len(parts) != 3 or min(parts) < 1:
        raise argparse.ArgumentTypeError(f"shape {s!r} must be ZxYxX")
    return tuple(parts)  # type: ignore[return-value]


def loadavg() -> tuple[float, float, float]:
    try:
        return os.getloadavg()
    except OSError:
        return (float("nan"),) * 3


def wait_quiet(limit: float, max_wait_s: float) -> None:
    """Waits (up to max_wait_s) until the 1-minute load average is below `limit`."""
    t0 = time.time()
    while loadavg()[0] >= limit and time.time() - t0 < max_wait_s:
        print(f"  load {loadavg()[0]:.2f} >= {limit}: waiting", file=sys.stderr)
        time.sleep(15)


def median(v: list[float]) -> float:
    s = sorted(v)
    n = len(s)
    return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


def time_scipy(kind: str, shape, warmup: int, reps: int, workers: int):
    import numpy as np
    import scipy.fft as sf

    rng = np.random.default_rng(0)
    if kind == "c2c":
        x = (rng.uniform(-1, 1, shape).astype(np.float32)
             + 1j * rng.uniform(-1, 1, shape).astype(np.float32)).astype(np.complex64)
        f = lambda: sf.fftn(x, workers=workers)  # noqa: E731
    elif kind == "r2c":
        x = rng.uniform(-1, 1, shape).astype(np.float32)
        f = lambda: sf.rfftn(x, workers=workers)  # noqa: E731
    elif kind == "c2r":
        spec = sf.rfftn(rng.uniform(-1, 1, shape).astype(np.float32), workers=workers)
        f = lambda: sf.irfftn(spec, s=shape, workers=workers)  # noqa: E731
    else:
        raise ValueError(kind)
    wall, cpu = [], []
    for r in range(warmup + reps):
        t, c = time.perf_counter(), time.process_time()
        y = f()
        dt, dc = time.perf_counter() - t, time.process_time() - c
        assert y.dtype in (np.complex64, np.float32), y.dtype  # single precision kept
        del y
        if r >= warmup:
            wall.append(dt * 1e3)
            cpu.append(dc * 1e3)
    return wall, cpu


def time_qobm(binary: Path, kind: str, shape, warmup: int, reps: int, threads: int):
    cmd = [str(binary), "--shape", "x".join(map(str, shape)), "--kind", kind,
           "--threads", str(threads), "--warmup", str(warmup), "--reps", str(reps)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    d = json.loads(out.strip().splitlines()[-1])
    return d["times_ms"], d["cpu_ms"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shape", action="append", type=parse_shape,
                    help="ZxYxX (repeatable); default: " + ", ".join(DEFAULT_SHAPES))
    ap.add_argument("--kind", action="append", choices=["c2c", "r2c", "c2r"],
                    help="transform kinds (repeatable); default: c2c r2c")
    ap.add_argument("--threads", type=int, default=2, help="qobm threads = scipy workers")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5, help="timed repetitions per round")
    ap.add_argument("--rounds", type=int, default=3,
                    help="alternating qobm/scipy rounds (each: warm-up + reps)")
    ap.add_argument("--no-build", action="store_true", help="use the existing binary")
    ap.add_argument("--wait-quiet", type=float, metavar="LOAD",
                    help="before each measurement wait until the 1-min load < LOAD")
    ap.add_argument("--max-wait", type=float, default=300, help="seconds, for --wait-quiet")
    ap.add_argument("--markdown", type=Path, help="also write the table to this file")
    ap.add_argument("--json", type=Path, help="write all raw timings to this file")
    args = ap.parse_args()
    shapes = args.shape or [parse_shape(s) for s in DEFAULT_SHAPES]
    kinds = args.kind or ["c2c", "r2c"]

    ensure_venv()
    import numpy as np
    import scipy

    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    binary = target / "release" / "examples" / "fft_bench"
    if not args.no_build:
        subprocess.run(["cargo", "build", "--release", "-q", "-p", "qobm-core",
                        "--example", "fft_bench"], cwd=ROOT, check=True)
    info = json.loads(subprocess.run([str(binary), "--info"], check=True,
                                     capture_output=True, text=True).stdout)
    try:
        from threadpoolctl import threadpool_info
        blas = [(p.get("internal_api"), p.get("architecture")) for p in threadpool_info()]
    except Exception:  # informative only
        blas = []
    cpu_model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu_model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    env = {
        "cpu": cpu_model, "nproc": os.cpu_count(), "python": platform.python_version(),
        "numpy": np.__version__, "scipy": scipy.__version__,
        "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"),
        "blas (threadpoolctl, unused by scipy.fft)": blas, "qobm_cpu_features": info,
    }
    print(json.dumps(env), file=sys.stderr)

    rows, raw = [], []
    for shape in shapes:
        for kind in kinds:
            if args.wait_quiet is not None:
                wait_quiet(args.wait_quiet, args.max_wait)
            l0 = loadavg()[0]
            # Rounds alternate which side goes first, so both see the same (shared)
            # machine on average; the statistics pool the repetitions of all rounds.
            qw, qc, sw, sc = [], [], [], []
            for rnd in range(args.rounds):
                sides = ["qobm", "scipy"] if rnd % 2 == 0 else ["scipy", "qobm"]
                for side in sides:
                    if side == "qobm":
                        w, c = time_qobm(binary, kind, shape, args.warmup, args.reps,
                                         args.threads)
                        qw += w
                        qc += c
                    else:
                        w, c = time_scipy(kind, shape, args.warmup, args.reps, args.threads)
                        sw += w
                        sc += c
            l1 = loadavg()[0]
            r = dict(shape="x".join(map(str, shape)), kind=kind, qobm_ms=median(qw),
                     scipy_ms=median(sw), qobm_min_ms=min(qw), scipy_min_ms=min(sw),
                     qobm_cpu_ms=median(qc), scipy_cpu_ms=median(sc), load=(l0 + l1) / 2)
            r["ratio"] = r["qobm_ms"] / r["scipy_ms"]
            rows.append(r)
            raw.append(dict(r, qobm_times_ms=qw, scipy_times_ms=sw, qobm_cpu=qc, scipy_cpu=sc))
            print(f"  {r['shape']:>12} {kind}: qobm {r['qobm_ms']:8.1f} ms  "
                  f"scipy {r['scipy_ms']:8.1f} ms  ratio {r['ratio']:.2f}  "
                  f"(load {r['load']:.2f})", file=sys.stderr)

    lines = [
        "| shape (z×y×x) | transform | qobm ms | scipy ms | qobm/scipy | qobm min | "
        "scipy min | min ratio | qobm CPU ms | scipy CPU ms | load avg |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    names = {"c2c": "complex64 c2c", "r2c": "float32 r2c", "c2r": "c2r (inverse)"}
    ms = lambda v: f"{v:.1f}" if v >= 10 else f"{v:.2f}"  # noqa: E731
    for r in rows:
        lines.append(
            f"| {r['shape'].replace('x', '×')} | {names[r['kind']]} | {ms(r['qobm_ms'])} | "
            f"{ms(r['scipy_ms'])} | {r['ratio']:.2f} | {ms(r['qobm_min_ms'])} | "
            f"{ms(r['scipy_min_ms'])} | {r['qobm_min_ms'] / r['scipy_min_ms']:.2f} | "
            f"{r['qobm_cpu_ms']:.0f} | {r['scipy_cpu_ms']:.0f} | {r['load']:.2f} |")
    table = "\n".join(lines)
    print(table)
    if args.markdown:
        args.markdown.write_text(table + "\n")
    if args.json:
        args.json.write_text(json.dumps(dict(env=env, args=vars(args) | {
            "shape": [list(s) for s in shapes], "markdown": str(args.markdown),
            "json": str(args.json)}, results=raw), indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
