"""Instructions per epoch and per filter update, counted by valgrind (callgrind): a load-independent cost.

    python bench/instructions.py [--rate 100] [--tree DIR ...] [--json]

On this shared machine wall and CPU time move by ±50 % from one minute to the next (other virtual
machines on the host), which hides a 5 % change. Executed instructions do not depend on the load: this
script counts them with ``valgrind --tool=callgrind`` (``apt-get install valgrind``) for

* ``replay``: decode (4096-byte chunks) + ``Session.on_event`` (the embedded default configuration: the
  core and the MAVLink outputs of that epoch), per two-IMU epoch, on a simulated ``flight`` at 2 × RATE;
* the default estimator (9D) and a pure-Python peer (``ahrs`` Madgwick, MARG and IMU-only) per update,
  on the same IMU's samples, so that the table has ratios as the timed benches do. (The C++ VQF is left to the timed
  bench: its count per update is mostly the Python-to-C++ call and depends on which of its phases the
  window covers, 5k–16k instructions for different windows of the same recording.)

Each figure is a difference of two runs of the same child process with more and fewer units (the import
and set-up cost cancels): (instructions(B) − instructions(A)) / (units(B) − units(A)). ``--tree DIR``
(repeatable) counts the ``vimu_mav`` package under DIR too, e.g. a ``git worktree`` of an older commit:
an exact A/B. The children run with ``PYTHONHASHSEED=0`` (string hashing decides dict layouts, and
with it a few per cent of the count); what remains (addresses) moves a figure by about 2 % between
runs. Instructions are not time (a cache miss costs many), but on the same interpreter and input
a change in instructions is a change in work.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.abspath(os.path.join(HERE, ".."))
CHUNK = 4096


def _child(argv: list[str]) -> int:
    """Run ``n`` units of one workload (in the callgrind child); prints the units done."""
    kind, tree, data, n = argv[0], argv[1], argv[2], int(argv[3])
    os.environ.setdefault("MAVLINK20", "1")
    sys.path.insert(0, tree)
    import numpy as np
    if kind == "replay":
        from vimu_mav.config import load_config
        from vimu_mav.protocol import StreamDecoder
        from vimu_mav.session import Session
        wire = open(data, "rb").read()
        chunks = [wire[i:i + CHUNK] for i in range(0, len(wire), CHUNK)][:n]
        dec, ses = StreamDecoder(), Session(load_config(None), calibrations={})
        feed, on = dec.feed, ses.on_event
        for c in chunks:
            for ev in feed(c):
                on(ev, dec.counters.errors)
        print(ses.epochs)
        return 0
    arr = np.load(data)
    gyr, acc, mag, dt = arr["gyr"][:n], arr["acc"][:n], arr["mag"][:n], float(arr["dt"])
    if kind == "estimator":
        from vimu_mav.ahrs import make_estimator
        est = make_estimator("quaternion")
        upd = est.update
        for g, a, m in zip(gyr.tolist(), acc.tolist(), mag.tolist()):
            upd(tuple(g), tuple(a), tuple(m), dt)
    elif kind in ("madgwick_marg", "madgwick_imu"):
        from ahrs.filters import Madgwick
        f = Madgwick(frequency=1.0 / dt)
        q = np.array([1.0, 0.0, 0.0, 0.0])
        if kind == "madgwick_marg":
            for g, a, m in zip(gyr, acc, mag):
                q = f.updateMARG(q, g, a, m)
        else:
            for g, a in zip(gyr, acc):
                q = f.updateIMU(q, g, a)
    print(len(gyr))
    return 0


def _count(kind: str, tree: str, data: str, n: int) -> tuple[int, int]:
    """(instructions, units) of one callgrind run of the child."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "cg.out")
        p = subprocess.run(["valgrind", "-q", "--tool=callgrind", f"--callgrind-out-file={out}", sys.executable,
                            os.path.abspath(__file__), "--child", kind, tree, data, str(n)],
                           capture_output=True, text=True, check=False,
                           env={**os.environ, "PYTHONHASHSEED": "0"})
        if p.returncode != 0 or not os.path.exists(out):
            raise RuntimeError(f"callgrind run of {kind} failed:\n{p.stderr[-2000:]}")
        units = int(p.stdout.strip().splitlines()[-1])
        with open(out) as f:
            m = re.search(r"^(?:summary|totals):\s+(\d+)", f.read(), re.M)
        if m is None:
            raise RuntimeError(f"no instruction total in the callgrind output of {kind}")
        return int(m.group(1)), units


def per_unit(kind: str, tree: str, data: str, n_a: int, n_b: int) -> tuple[float, int]:
    ia, ua = _count(kind, tree, data, n_a)
    ib, ub = _count(kind, tree, data, n_b)
    if ub <= ua:
        raise RuntimeError(f"{kind}: no more units in the longer run ({ua} vs {ub})")
    return (ib - ia) / (ub - ua), ub - ua


def make_inputs(tmp: str, rate_hz: float) -> tuple[str, str, int]:
    """The board's wire bytes of a 30 s flight at 2 × rate, and IMU 0's samples (rad/s, m/s², µT)."""
    sys.path.insert(0, ROOT)
    import numpy as np
    from vimu_mav.protocol import decode_all
    from vimu_mav.samples import ImuSample
    from vimu_mav.sim import BoardSim, SimConfig
    wire = b"".join(w for _, w in BoardSim(SimConfig(scenario="flight", duration_s=30.0, seed=0, rate_hz=rate_hz,
                                                     odr_hz=rate_hz if rate_hz > 100.0 else None)).wire())
    wpath = os.path.join(tmp, "wire.bin")
    with open(wpath, "wb") as f:
        f.write(wire)
    events, _ = decode_all(wire)
    s0 = [e for e in events if isinstance(e, ImuSample) and e.imu == 0 and e.valid]
    mag = [e.mag_ut for e in s0]
    last = next(m for m in mag if m is not None)
    filled = []
    for m in mag:
        last = m if m is not None else last
        filled.append(last)
    spath = os.path.join(tmp, "samples.npz")
    np.savez(spath, gyr=np.array([e.gyr_rads for e in s0]), acc=np.array([e.acc_mps2 for e in s0]),
             mag=np.array(filled), dt=1.0 / rate_hz)
    return wpath, spath, len(wire) // CHUNK


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--child":
        return _child(argv[1:])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=100.0, help="board poll rate per IMU, Hz")
    ap.add_argument("--tree", action="append", default=[], help="also count the vimu_mav package under DIR")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if shutil.which("valgrind") is None:
        print("valgrind not found: apt-get install valgrind", file=sys.stderr)
        return 2
    trees = [ROOT] + [os.path.abspath(t) for t in args.tree]
    res: dict = {"rate_hz": args.rate, "replay_instr_per_epoch": {}, "peers_instr_per_update": {}}
    with tempfile.TemporaryDirectory() as tmp:
        wire, samples, n_chunks = make_inputs(tmp, args.rate)
        a, b = max(2, n_chunks // 5), max(3, (4 * n_chunks) // 5)
        for t in trees:
            ir, n = per_unit("replay", t, wire, a, b)
            res["replay_instr_per_epoch"][t] = round(ir)
            res.setdefault("replay_epochs", n)
        for kind in ("estimator", "madgwick_marg", "madgwick_imu"):
            try:
                ir, _ = per_unit(kind, ROOT, samples, 500, 2500)
            except (RuntimeError, ImportError) as e:
                print(f"{kind}: {e}", file=sys.stderr)
                continue
            res["peers_instr_per_update"][kind] = round(ir)
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"instructions (callgrind), 2 IMUs x {args.rate:g} Hz flight; replay over {res['replay_epochs']} epochs")
    base = res["replay_instr_per_epoch"][ROOT]
    for t, ir in res["replay_instr_per_epoch"].items():
        rel = "" if t == ROOT else f"   this checkout {100.0 * (base - ir) / ir:+.1f} % against it"
        print(f"  {'replay':<14}{ir:>10,d} instr/epoch  {t}{rel}")
    peers = res["peers_instr_per_update"]
    for kind, ir in peers.items():
        print(f"  {kind:<14}{ir:>10,d} instr/update")
    if "estimator" in peers:
        e = peers["estimator"]
        print("  default estimator: " + ", ".join(f"{k} {v / e:.2f}x" for k, v in peers.items() if k != "estimator")
              + " its instructions; replay epoch = " + f"{base / e:.1f} estimator updates")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
