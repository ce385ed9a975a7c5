#!/usr/bin/env python3
"""The README's lab flow against a running gonio server, with its results checked:
sample -> AFM upload -> sweep -> prediction -> calibration -> comparison and plot.

    python3 deploy/lab_flow.py --url http://127.0.0.1:8620 --key KEY

The server should run on the simulated instruments (`gonio serve --sim`): the AFM files
uploaded here are written by this script (Gwyddion Simple Field) from a synthetic Gaussian
surface with the `[sim]` roughness of config/default.toml (sigma 0.2 um, correlation length
2 um), the surface the simulated camera sees, so the prediction from the profiles must follow
the measured sweep once G is fitted. Exits non-zero with a message on the first failed check.
Standard library only.
"""

import argparse
import math
import random
import struct
import sys
import time

from gonio_client import Gonio, GonioError

SIGMA_UM, T_UM = 0.2, 2.0
# Around specular (theta_l = -theta_v = -24.6 deg) where the simulated surface reflects.
ANGLES = [-44.6, -34.6, -29.6, -27.6, -25.6, -24.6, -23.6, -21.6, -19.6, -14.6, -4.6]


def gaussian_profiles(lines, points, length_um, seed):
    """Heights (um) with the Gaussian ACF sigma^2 exp(-d^2/T^2): white noise smoothed by the
    kernel exp(-2 x^2 / T^2) (its self-convolution is the ACF), then scaled to sigma."""
    rng = random.Random(seed)
    dx = length_um / points
    half = int(2.5 * T_UM / dx)
    kernel = [math.exp(-2.0 * (k * dx) ** 2 / T_UM**2) for k in range(-half, half + 1)]
    out = []
    for _ in range(lines):
        noise = [rng.gauss(0.0, 1.0) for _ in range(points + 2 * half)]
        line = [sum(kv * noise[i + j] for j, kv in enumerate(kernel)) for i in range(points)]
        mean = sum(line) / points
        rms = math.sqrt(sum((h - mean) ** 2 for h in line) / points)
        out.append([(h - mean) * SIGMA_UM / rms for h in line])
    return out


def gsf(rows, length_um):
    """A Gwyddion Simple Field file of `rows` (heights in um), stored in metres."""
    ny, nx = len(rows), len(rows[0])
    header = (
        "Gwyddion Simple Field 1.0\n"
        f"XRes = {nx}\nYRes = {ny}\nXReal = {length_um * 1e-6}\nYReal = {ny * length_um / nx * 1e-6}\n"
        "XYUnits = m\nZUnits = m\nTitle = Height\n"
    ).encode()
    header += b"\0" * (4 - len(header) % 4)
    return header + b"".join(struct.pack("<f", h * 1e-6) for row in rows for h in row)


def check(ok, what):
    if not ok:
        print(f"FAILED: {what}", file=sys.stderr)
        sys.exit(1)
    print(f"ok: {what}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--url", required=True)
    ap.add_argument("--key", required=True)
    ap.add_argument("--lines", type=int, default=96, help="scan lines per file (two files)")
    args = ap.parse_args()
    g = Gonio(args.url, key=args.key, timeout_s=120)
    t0 = time.monotonic()

    name = f"Al-synthetic-{int(time.time())}"
    sample = g.create_sample(name, "Al", notes="lab flow")
    check(sample["name"] == name and sample["material"] == "Al", "sample created")
    try:
        g.create_sample(name, "Al")
        check(False, "a second sample of the same name is refused")
    except GonioError as e:
        check(e.status == 409 and e.code == "conflict", "a second sample of the same name is refused (409)")

    length = 64.0
    files = [(f"surface-{i}.gsf", gsf(gaussian_profiles(args.lines, 1024, length, 100 + i), length)) for i in range(2)]
    batch = g.upload_afm(sample["id"], files, azimuth_deg=0, batch="b1")
    check(len(batch["files"]) == 2, "two AFM files stored in one batch")
    rms = batch["stats"]["rms_height_um"]
    check(abs(rms - SIGMA_UM) < 0.1 * SIGMA_UM, f"batch rms height {rms:.4f} um is the synthetic sigma {SIGMA_UM}")
    try:
        g.upload_afm(sample["id"], [("notes.txt", b"these are my lab notes, not a scan")])
        check(False, "a file that is no AFM scan is refused")
    except GonioError as e:
        check(e.status == 422 and "notes.txt" in e.message, "a file that is no AFM scan is refused (422, named)")

    dry = g.dry_run(sample["id"], {"theta_l_deg": ANGLES, "settle_s": 0.02})
    check(len(dry["steps"]) == len(ANGLES) and not dry["violations"], "dry run expands the plan, no violations")
    created = g.create_sweep(sample["id"], {"theta_l_deg": ANGLES, "settle_s": 0.02})
    sweep_id = created["sweep"]["id"]
    done = g.wait_sweep(sweep_id, timeout_s=600)
    check(done["state"] == "completed", f"sweep {sweep_id} completed ({done['state']})")
    check(done["job"]["state"] == "succeeded" and done["job"]["progress"]["fraction"] == 1.0, "its job succeeded")
    points = g.points(sweep_id)
    check([p["step_index"] for p in points] == list(range(len(ANGLES))), "every step stored once, in order")
    check(all(abs(p["position_deg"] - a) < 0.02 for p, a in zip(points, ANGLES)), "the stage reached every angle")
    check(all(p["flux"] > 0 for p in points), "every point has a positive flux")

    pred = g.create_prediction(sample["id"], theta_l_deg=ANGLES, azimuths_deg=[0.0])
    pid = pred["prediction"]["id"]
    p = g.wait_prediction(pid, timeout_s=600)
    check(p["state"] == "done", f"prediction {pid} done ({p['state']}: {p.get('error')})")
    check(len(p["result"]["theta_l_deg"]) == len(ANGLES), "one predicted value per angle")
    csv = g.prediction_csv(pid)
    check(csv.splitlines()[0].startswith("theta_l_deg") and len(csv.splitlines()) == len(ANGLES) + 1, "CSV has a row per angle")

    cal = g.calibrate(sweep_id, pid)
    check(cal["g"] > 0 and cal["points"] == len(ANGLES), f"calibration G = {cal['g']:.4g} over {cal['points']} points")
    # The same surface, measured through the simulated camera and HDR, and predicted from its
    # profiles: after G they agree (the server's own integration test holds 5 % with 512 lines;
    # these 2 x 96 lines of the same seeded surface give NRMSE 0.015 and -1.2 % at the peak).
    check(cal["nrmse"] < 0.05, f"prediction follows the measurement: NRMSE {cal['nrmse']:.3f} < 0.05")
    check(abs(cal["peak_ratio_error"]) < 0.05, f"peak height within 5 % ({cal['peak_ratio_error']:+.3f})")
    cmp = g.compare(pid)
    check(cmp["calibration_id"] == cal["id"] and abs(cmp["nrmse"] - cal["nrmse"]) < 1e-12, "comparison uses that calibration")
    ctype, svg = g.plot(pid)
    check(ctype.startswith("image/svg+xml") and b"measured, sweep" in svg, "plot shows prediction and measurement")
    print(f"lab flow passed in {time.monotonic() - t0:.1f} s")


if __name__ == "__main__":
    main()
