#!/usr/bin/env python3
"""Orientation accuracy on BROAD trials: our two methods against VQF, Fusion, Madgwick and Mahony.

    nice python bench/broad.py [FILES.npz ...] [--rate 100] [--skip-slow] [--json-only]

Default files: ``../shared/data/broad/*.npz`` relative to the repository root. Prints one table with the
BROAD error metric (Laidig et al. 2021; see ../shared/data/broad/README.md): total, heading and inclination
RMSE in degrees over ``movement`` samples with valid optical reference, 9D raw and 6D after removing one
constant heading offset; mean rows; and the µs per online update of each filter (measured in this run, a
Python loop calling each filter's per-sample update). The last line is JSON with all figures.

Frames: BROAD's ``opt_quat`` maps the IMU frame to ENU. Our estimators output IMU -> NED; we convert with
q_enu = Q_ENU_NED ⊗ q_ned (a half turn about (1, 1, 0)/√2). VQF outputs ENU. Fusion is run with its
convention attribute set to ENU *after* construction (imufusion 1.3.3 ignores the constructor argument),
with gyro in °/s and acc in g, and the settings of Fusion's own example. ``ahrs`` Madgwick converges to
NWU: q_enu = Rz(90°) ⊗ q_nwu; ``ahrs`` Mahony (0.4.0) converges to ENU (with the NWU conversion its 9D
heading is off by 90° on every trial).
Peers are benchmark-only extras (``pip install -e .[bench]``).
"""
from __future__ import annotations

import argparse
import glob
import json
import math
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vimu_mav import ahrs as vahrs  # noqa: E402
from vimu_mav.estimate import block_average  # noqa: E402

Q_ENU_NED = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])
Q_ENU_NWU = np.array([math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)])
G0 = 9.80665


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (N,4) or (4,) arrays."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, float), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, float), -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def qconj(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, float) * np.array([1.0, -1.0, -1.0, -1.0])


def broad_errors(q_est_enu: np.ndarray, q_ref_enu: np.ndarray, mask: np.ndarray, sixd: bool
                 ) -> tuple[float, float, float]:
    """BROAD metric: q_err = q_est ⊗ conj(q_ref) (earth frame); RMSE in degrees of total 2 acos|w|,
    heading 2 atan(|z|/|w|), inclination 2 acos √(w² + z²), over ``mask``. For 6D first remove one
    constant heading offset (circular mean of the heading error over the mask) from the estimate."""
    ok = mask & np.all(np.isfinite(q_ref_enu), axis=1) & np.all(np.isfinite(q_est_enu), axis=1)
    qe = q_est_enu[ok] / np.linalg.norm(q_est_enu[ok], axis=1, keepdims=True)
    qr = q_ref_enu[ok]
    err = qmul(qe, qconj(qr))
    if sixd:
        head = 2.0 * np.arctan2(err[:, 3], err[:, 0])
        off = math.atan2(np.mean(np.sin(head)), np.mean(np.cos(head)))
        rz = np.array([math.cos(-off / 2), 0.0, 0.0, math.sin(-off / 2)])
        err = qmul(rz, err)
    w = np.abs(err[:, 0])
    z = np.abs(err[:, 3])
    total = 2.0 * np.arccos(np.clip(w, -1.0, 1.0))
    heading = 2.0 * np.arctan2(z, w)
    incl = 2.0 * np.arccos(np.clip(np.sqrt(err[:, 0] ** 2 + err[:, 3] ** 2), -1.0, 1.0))
    rms = lambda a: float(np.degrees(np.sqrt(np.mean(a ** 2))))  # noqa: E731
    return rms(total), rms(heading), rms(incl)


# ---------------------------------------------------------------------------------------------- runners
# each runner: (gyr, acc, mag|None, dt) -> (quaternions ENU (N,4), µs per update)

def run_ours(method: str, lead_s: float = 0.0):
    def make(dt):
        if lead_s:
            return vahrs.QuatFilter(vahrs.QuatParams(output_lead_s=lead_s))
        return vahrs.make_estimator(method)

    def run(gyr, acc, mag, dt):
        est = make(dt)
        g, a = gyr.tolist(), acc.tolist()
        m = mag.tolist() if mag is not None else None
        upd = est.update
        out = np.empty((len(g), 4))
        t0 = time.perf_counter()
        if m is None:
            for i in range(len(g)):
                upd(g[i], a[i], None, dt)
                out[i] = est.quat
        else:
            for i in range(len(g)):
                upd(g[i], a[i], m[i], dt)
                out[i] = est.quat
        t_all = time.perf_counter() - t0
        # cost of update() alone, on a fresh filter (the output copy above is not the filter's cost)
        est2 = make(dt)
        upd = est2.update
        n = min(len(g), 20000)
        t0 = time.perf_counter()
        if m is None:
            for i in range(n):
                upd(g[i], a[i], None, dt)
        else:
            for i in range(n):
                upd(g[i], a[i], m[i], dt)
        us = (time.perf_counter() - t0) / n * 1e6
        del t_all
        return qmul(Q_ENU_NED, out), us
    return run


def run_vqf_online(gyr, acc, mag, dt):
    import vqf
    est = vqf.VQF(dt)
    res = est.updateBatch(np.ascontiguousarray(gyr), np.ascontiguousarray(acc),
                          None if mag is None else np.ascontiguousarray(mag))
    q = res["quat9D"] if mag is not None else res["quat6D"]
    est = vqf.VQF(dt)
    n = min(len(gyr), 20000)
    t0 = time.perf_counter()
    if mag is None:
        for i in range(n):
            est.update(gyr[i], acc[i])
    else:
        for i in range(n):
            est.update(gyr[i], acc[i], mag[i])
    return np.asarray(q), (time.perf_counter() - t0) / n * 1e6


def run_vqf_offline(gyr, acc, mag, dt):
    import vqf
    res = vqf.offlineVQF(np.ascontiguousarray(gyr), np.ascontiguousarray(acc),
                         None if mag is None else np.ascontiguousarray(mag), dt)
    q = res["quat9D"] if mag is not None else res["quat6D"]
    return np.asarray(q), float("nan")


def run_fusion(gyr, acc, mag, dt):
    import imufusion
    est = imufusion.Ahrs()
    s = imufusion.AhrsSettings()
    s.convention = imufusion.CONVENTION_ENU          # set after construction (README fact)
    s.sample_rate = 1.0 / dt
    # the settings of Fusion's own example (gain 0.5, gyro range 2000 °/s, rejection 10°, recovery 5 s);
    # with the bare AhrsSettings() defaults (rejection off) trial 30 diverges to 30° total
    s.gain = 0.5
    s.gyroscope_range = 2000
    s.acceleration_rejection = 10
    s.magnetic_rejection = 10
    s.rejection_timeout = int(5.0 / dt)
    est.set_settings(s)
    gd = np.degrees(gyr)
    ag = acc / G0
    out = np.empty((len(gyr), 4))
    t0 = time.perf_counter()
    if mag is None:
        for i in range(len(gd)):
            est.update_no_magnetometer(gd[i], ag[i])
            out[i] = est.get_quaternion()
    else:
        for i in range(len(gd)):
            est.update(gd[i], ag[i], mag[i])
            out[i] = est.get_quaternion()
    us = (time.perf_counter() - t0) / len(gd) * 1e6
    return out, us


def run_ahrs(name: str, q_enu_from: np.ndarray | None):
    """``ahrs`` package filters; ``q_enu_from`` maps their earth frame to ENU (None: already ENU)."""
    def run(gyr, acc, mag, dt):
        import ahrs
        cls = getattr(ahrs.filters, name)
        est = cls(frequency=1.0 / dt)
        out = np.empty((len(gyr), 4))
        q = np.array([1.0, 0.0, 0.0, 0.0])
        t0 = time.perf_counter()
        if mag is None:
            for i in range(len(gyr)):
                q = est.updateIMU(q, gyr[i], acc[i])
                out[i] = q
        else:
            for i in range(len(gyr)):
                q = est.updateMARG(q, gyr[i], acc[i], mag[i])
                out[i] = q
        us = (time.perf_counter() - t0) / len(gyr) * 1e6
        return (out if q_enu_from is None else qmul(q_enu_from, out)), us
    return run


METHODS = {
    "ours-quaternion": run_ours("quaternion"),
    "ours-paper": run_ours("paper"),
    # analysis only, not a default: output extrapolated by 3.5 ms (one BROAD sample), the lag of BROAD's IMU
    # data behind its optical reference that every filter shows (shifting any output by one sample lowers
    # its inclination error on all three trials); fitted on these data, so not a result
    "ours-q-lead3.5ms": run_ours("quaternion", lead_s=0.0035),
    "vqf-online": run_vqf_online,
    "vqf-offline": run_vqf_offline,
    "imufusion": run_fusion,
    "madgwick": run_ahrs("Madgwick", Q_ENU_NWU),     # converges to NWU
    "mahony": run_ahrs("Mahony", None),              # converges to ENU (measured: NWU gives 90° heading)
}
SLOW = {"madgwick", "mahony"}


# ---------------------------------------------------------------------------------------------- nav

def nav_errors(pos_est_enu: np.ndarray, pos_ref: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """Position error of displacements from the first valid reference sample: RMS and max over ``mask``,
    and at the end; metres."""
    ok = np.all(np.isfinite(pos_ref), axis=1)
    i0 = int(np.flatnonzero(ok)[0])
    err = np.linalg.norm((pos_est_enu - pos_est_enu[i0]) - (pos_ref - pos_ref[i0]), axis=1)
    m = mask & ok
    return {"rms_m": float(np.sqrt(np.mean(err[m] ** 2))), "max_m": float(err[m].max()),
            "final_m": float(err[ok][-1]),
            "extent_m": float(np.nanmax(np.linalg.norm(pos_ref[ok] - pos_ref[i0], axis=1)))}


def nav_broad(path: str, method: str, rate: float | None) -> dict[str, float]:
    """ZUPT navigation on a BROAD trial (opt_pos is in the optical frame, ENU-aligned like opt_quat)."""
    from vimu_mav.nav import Navigator
    d = np.load(path)
    gyr, acc, mag, _, mov, dt = load(path, rate)
    pos = np.asarray(d["opt_pos"], float)
    if rate:
        t = np.arange(len(d["imu_gyr"])) / float(d["sampling_rate"])
        _, last = block_average(t, (d["imu_gyr"],), rate)
        pos = pos[last]
    est = vahrs.make_estimator(method)
    nav = Navigator()
    g, a, m = gyr.tolist(), acc.tolist(), mag.tolist()
    out = np.empty((len(g), 3))
    for i in range(len(g)):
        est.update(g[i], a[i], m[i], dt)
        st = nav.update(i, est.quat, a[i], dt, g[i], est.att_var, est.reset_count, est.gyr_bias_rads)
        out[i] = st.pos_ned_m
    enu = np.c_[out[:, 1], out[:, 0], -out[:, 2]]
    r = nav_errors(enu, pos, mov)
    r["zupts"] = nav.zupt_count
    return r


def nav_sim_circle(seed: int = 1) -> dict[str, float]:
    """The simulator's 5 cm circle (paper Fig. 8), 20 s, one IMU, magnetometer calibrated with the
    simulator's true hard/soft iron; repeated acc/gyr reads skipped, dt = the chip's sample period."""
    import tempfile
    from vimu_mav import protocol, sim
    from vimu_mav.nav import Navigator
    from vimu_mav.samples import ImuSample
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "circle.bin"
        sim.write_capture(sim.SimConfig(scenario="circle", duration_s=20.0, seed=seed, n_imu=1), path)
        tr = dict(np.load(sim.truth_path(path)))
        ev, _ = protocol.decode_all(path.read_bytes())
    ss = [e for e in ev if isinstance(e, ImuSample) and e.valid]
    index = {int(t): i for i, t in enumerate(tr["imu_t_us"][:, 0])}
    rows = np.array([index[s.t_us] for s in ss])
    rep = [False] + [b.raw.acc == a.raw.acc and b.raw.gyr == a.raw.gyr for a, b in zip(ss, ss[1:])]
    tf = [s.t_us for s, r in zip(ss, rep) if not r]
    dt = (tf[-1] - tf[0]) * 1e-6 / (len(tf) - 1)
    a_inv, h = np.linalg.inv(tr["soft_iron"][0]), tr["hard_iron_ut"][0]
    est = vahrs.QuatFilter(vahrs.QuatParams(mag_declination_rad=math.radians(4.0)))
    nav = Navigator()
    out = []
    st = None
    for s, r in zip(ss, rep):
        if not r or st is None:
            m = tuple(a_inv @ (np.asarray(s.mag_ut) - h)) if s.mag_new else None
            est.update(s.gyr_rads, s.acc_mps2, m, dt)
            st = nav.update(s.t_us, est.quat, s.acc_mps2, dt, s.gyr_rads, est.att_var, est.reset_count,
                            est.gyr_bias_rads)
        out.append(st.pos_ned_m)
    moving = np.linalg.norm(tr["vel_ned_mps"][rows], axis=1) > 1e-6
    res = nav_errors(np.array(out), tr["pos_ned_m"][rows], moving)
    res["zupts"] = nav.zupt_count
    res["final_sigma_m"] = float(math.sqrt(st.pos_var[0]))
    return res


def load(path: str, rate: float | None):
    d = np.load(path)
    fs = float(d["sampling_rate"])
    gyr, acc, mag = d["imu_gyr"], d["imu_acc"], d["imu_mag"]
    qref, mov = d["opt_quat"], d["movement"].astype(bool)
    if rate:
        t = np.arange(len(gyr)) / fs
        (gyr, acc, mag), last = block_average(t, (gyr, acc, mag), rate)
        qref, mov = qref[last], mov[last]
        return gyr, acc, mag, qref, mov, 1.0 / rate
    return gyr, acc, mag, qref, mov, 1.0 / fs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="*")
    ap.add_argument("--rate", type=float, default=None, help="block-average to this rate (Hz) first")
    ap.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset")
    ap.add_argument("--skip-slow", action="store_true", help="leave out the pure-Python ahrs peers")
    ap.add_argument("--nav", action="store_true",
                    help="also measure ZUPT navigation: BROAD trial 14 (opt_pos) and the simulator circle")
    args = ap.parse_args(argv)
    files = args.files or sorted(glob.glob(str(ROOT.parent / "shared" / "data" / "broad" / "*.npz")))
    if not files:
        print("no BROAD files found", file=sys.stderr)
        return 2
    methods = [m for m in args.methods.split(",") if m and not (args.skip_slow and m in SLOW)]
    res: dict = {}
    cost: dict[str, list[float]] = {m: [] for m in methods}
    for f in files:
        trial = pathlib.Path(f).stem[:2]
        gyr, acc, mag, qref, mov, dt = load(f, args.rate)
        for m in methods:
            for mode in ("9D", "6D"):
                q, us = METHODS[m](gyr, acc, mag if mode == "9D" else None, dt)
                e = broad_errors(np.asarray(q), qref, mov, sixd=(mode == "6D"))
                res.setdefault(m, {}).setdefault(mode, {})[trial] = e
                if math.isfinite(us):
                    cost[m].append(us)
            print(f"# {trial} {m}: 9D {res[m]['9D'][trial][0]:.2f}°  6D {res[m]['6D'][trial][0]:.2f}°",
                  file=sys.stderr, flush=True)
    trials = [pathlib.Path(f).stem[:2] for f in files]
    rate_txt = f"{args.rate:g} Hz block-averaged" if args.rate else "285.7 Hz"
    print(f"BROAD RMSE in degrees (total / heading / inclination), {rate_txt}; µs per online update")
    hdr = f"{'method':<16} {'trial':<5} " + " ".join(f"{mode + ' ' + k:>9}" for mode in ("9D", "6D")
                                                     for k in ("tot", "head", "incl")) + f" {'µs/upd':>8}"
    print(hdr)
    print("-" * len(hdr))
    summary: dict = {"rate_hz": args.rate, "trials": trials, "methods": {}}
    for m in methods:
        us = float(np.median(cost[m])) if cost[m] else float("nan")
        rows = [(t, [*res[m]["9D"][t], *res[m]["6D"][t]]) for t in trials]
        mean = [float(v) for v in np.mean([r for _, r in rows], axis=0)]
        for t, r in rows + [("mean", mean)]:
            print(f"{m:<16} {t:<5} " + " ".join(f"{v:9.2f}" for v in r) +
                  (f" {us:8.1f}" if t == "mean" else ""))
        summary["methods"][m] = {"us_per_update": us, "mean": mean,
                                 "per_trial": {t: [float(v) for v in r] for t, r in rows},
                                 "columns": ["9D_total", "9D_heading", "9D_incl", "6D_total", "6D_heading",
                                             "6D_incl"]}
    if "ours-quaternion" in methods and "vqf-online" in methods:
        o, v = summary["methods"]["ours-quaternion"], summary["methods"]["vqf-online"]
        verdict = {
            "mean_total_9D_better": bool(o["mean"][0] < v["mean"][0]),
            "mean_incl_9D_better": bool(o["mean"][2] < v["mean"][2]),
            "mean_total_6D_better": bool(o["mean"][3] < v["mean"][3]),
            "mean_incl_6D_better": bool(o["mean"][5] < v["mean"][5]),
            "worst_trial_ratio": float(max(o["per_trial"][t][i] / v["per_trial"][t][i]
                                     for t in trials for i in (0, 3))),
        }
        summary["vs_vqf_online"] = verdict
        print("vs VQF online:", ", ".join(f"{k}={v}" for k, v in verdict.items()))
    if args.nav:
        summary["nav"] = {}
        print("ZUPT navigation, position error (m): rms / max over movement, final; path extent")
        for f in files:
            if pathlib.Path(f).stem.startswith("14"):
                for meth in ("quaternion", "paper"):
                    r = nav_broad(f, meth, args.rate)
                    summary["nav"][f"broad14_{meth}"] = r
                    print(f"  BROAD 14, {meth:<10}: {r['rms_m']:.3f} / {r['max_m']:.3f}, final {r['final_m']:.3f}; "
                          f"extent {r['extent_m']:.2f} m, {r['zupts']} ZUPTs")
        r = nav_sim_circle()
        summary["nav"]["sim_circle_5cm"] = r
        print(f"  sim circle 5 cm, quaternion: {r['rms_m']:.3f} / {r['max_m']:.3f}, final {r['final_m']:.3f}; "
              f"extent {r['extent_m']:.2f} m, {r['zupts']} ZUPTs, final reported σ {r['final_sigma_m']:.2f} m")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
