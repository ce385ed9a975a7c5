#!/usr/bin/env python3
"""gonio's NumPy reference for in-plane reflectance by the MACF route (thesis ch. 8).

A second, deliberately plain implementation of what `gonio predict` computes, written against
the thesis and the project's physics specification (forward model §2, MPSD projections §3, MACF
route §4), for `gonio bench predict` (speed, side by side) and for the test that checks both
against the Beckmann-Kirchhoff series. It shares no code with gonio: vectorised NumPy, one FFT
pass per distinct half-vector height, no interpolation in hz.

    numpy_macf.py --theta-v 24.6 --theta-l=-60:10:0.5 --wavelength 0.5 \
        --index 0.8126+6.0481j --out curve.csv scan1.gsf scan2.gsf@90 scan3.gsf@90:b2

Inputs are Gwyddion Simple Field (.gsf) height channels, each row one scan line along x.
`FILE@AZIMUTH_DEG[:BATCH]` sets the scan azimuth of a file's lines (default 0) and its tilt
batch (default: one batch per azimuth), as for `gonio predict`. Output CSV `theta_l_deg,intensity`
with

    intensity = [(1 + l.v)/hz]^2 * (|F_perp|^2 + |F_par|^2)/2 * P(2k h_xy)      (Eq. 4.6, G = 1)

in um^2, P the expected periodogram per unit area of the W x W Kirchhoff window (W the longest
scan), diffuse plus coherent part. Angles that cannot be predicted (light at or below the
horizon, hz < 0.05) are left out and named on stderr. Lengths are um, angles degrees at the
interface. Errors go to stderr with exit status 2.

The steps, per distinct hz (q = 2 k hz):
1. m = exp(-i q z) per line, zero-padded to >= 2L; the pooled power spectra give the raw
   autocorrelation sums A(d) = sum_j sum_n m(n+d) conj m(n) (Eq. 4.4, 8.1); dividing by the pair
   count N (L - d) gives the unbiased MACF slice r(d), r(0) = 1 (Eq. 8.9, 8.16).
2. Coherent plateau c = |E[m]|^2: the mean of Re r over lags L/4..L/2 when it stands clear of
   the tail's scatter and the tail is flat; 0 otherwise (PHYSICS.md section 4).
3. Default bandlimit (section 8.4.2): the first lag where |r - c| increases; r - c is kept below
   it (linear in between samples, so it falls to 0 at the bandlimit).
4. The 2D diffuse MACF: one azimuth, Re(r - c) revolved (isotropic); several, circumferential
   linear interpolation between the rays at beta and beta + pi (conjugated) (Eq. 8.18-8.19).
5. Eq. 8.21: project Lambda_W R onto the sample azimuth of the plane of incidence, then a 1D
   Fourier transform at u = 2k h_x; Lambda_W(x, y) = (1 - |x|/W)(1 - |y|/W). The coherent part
   is c W^2 sinc^2(u_x W/2) sinc^2(u_y W/2).
"""

import argparse
import cmath
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import fft

HZ_MIN = 0.05
MAGIC = b"Gwyddion Simple Field 1.0\n"
# Lines transformed together: bounds the working set (lines x FFT length complex values).
CHUNK_VALUES = 1 << 21
# Points of the (s, t) projection grid evaluated at once.
GRID_VALUES = 1 << 21
SI_PREFIX = {"": 1.0, "k": 1e3, "m": 1e-3, "u": 1e-6, "\u00b5": 1e-6, "n": 1e-9, "p": 1e-12}


class InputError(Exception):
    """Bad input: the message names the file, line or argument."""


@dataclass
class ProfileSet:
    label: str
    azimuth: float  # rad
    batch: str
    dx: float  # um
    z: np.ndarray  # (lines, points), um

    @property
    def length(self):
        return self.z.shape[1] * self.dx


@dataclass
class Group:
    """Sets whose line direction agrees modulo pi; beta in [0, pi)."""

    beta: float
    members: list = field(default_factory=list)  # (ProfileSet, reversed)

    @property
    def lines(self):
        return sum(s.z.shape[0] for s, _ in self.members)


def metres_per_unit(unit, where):
    unit = unit.strip()
    if unit.endswith("m") and unit[:-1] in SI_PREFIX:
        return SI_PREFIX[unit[:-1]]
    raise InputError(f"{where}: unsupported length unit {unit!r}")


def read_gsf(path):
    """Heights (lines, points) in um and the sample spacing in um."""
    raw = path.read_bytes()
    if not raw.startswith(MAGIC):
        raise InputError(f"{path}: not a Gwyddion Simple Field file (bad magic line)")
    end = raw.find(b"\0", len(MAGIC))
    if end < 0:
        raise InputError(f"{path}: header is not terminated by a NUL byte")
    header = {}
    text = raw[len(MAGIC):end].decode("utf-8", errors="replace")
    for number, line in enumerate(text.splitlines(), start=2):
        if not line.strip():
            continue
        key, sep, value = line.partition("=")
        if not sep:
            raise InputError(f"{path}:{number}: expected 'Key = value', got {line!r}")
        header[key.strip()] = value.strip()

    def number(key, kind):
        if key not in header:
            raise InputError(f"{path}: header has no {key}")
        try:
            return kind(header[key])
        except ValueError:
            raise InputError(f"{path}: {key} = {header[key]!r} is not a number") from None

    xres, yres, xreal = number("XRes", int), number("YRes", int), number("XReal", float)
    if xres < 2 or yres < 1 or not (math.isfinite(xreal) and xreal > 0):
        raise InputError(f"{path}: XRes = {xres}, YRes = {yres}, XReal = {xreal} describe no profiles")
    xy = metres_per_unit(header.get("XYUnits", "m"), f"{path}: XYUnits") * 1e6
    zs = metres_per_unit(header.get("ZUnits", "m"), f"{path}: ZUnits") * 1e6
    start = (end // 4 + 1) * 4  # data begins after 1-4 NULs, on a multiple of 4
    need = 4 * xres * yres
    if len(raw) - start < need:
        raise InputError(f"{path}: {xres} x {yres} samples need {need} bytes, the file holds {len(raw) - start}")
    z = np.frombuffer(raw, "<f4", count=xres * yres, offset=start).reshape(yres, xres)
    bad = np.argwhere(~np.isfinite(z))
    if bad.size:
        row, col = bad[0]
        raise InputError(f"{path}: sample {col} of line {row} is {z[row, col]}")
    return z.astype(np.float64) * zs, xreal * xy / xres


def parse_input(spec):
    """FILE[@AZIMUTH_DEG[:BATCH]] -> (path, azimuth deg, batch)."""
    file, at, rest = spec.rpartition("@")
    if at:
        angle, _, batch = rest.partition(":")
        try:
            deg = float(angle)
        except ValueError:
            deg = None
        if deg is not None:
            if not math.isfinite(deg) or not file:
                raise InputError(f"{spec}: expected FILE@AZIMUTH_DEG[:BATCH]")
            return Path(file), deg, batch or f"azimuth {angle.strip()}"
    return Path(spec), 0.0, "azimuth 0"


def parse_sweep(text):
    parts = text.split(":")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise InputError(f"--theta-l {text!r}: expected FROM:TO:STEP in degrees") from None
    if len(values) == 1:
        return np.array(values)
    if len(values) != 3:
        raise InputError(f"--theta-l {text!r}: expected FROM:TO:STEP in degrees")
    lo, hi, step = values
    if step == 0 or (hi - lo) * step < 0:
        raise InputError(f"--theta-l {text!r}: step {step} does not lead from {lo} to {hi}")
    n = int(math.floor((hi - lo) / step + 1e-9)) + 1
    return lo + step * np.arange(n)


def remove_batch_tilt(sets):
    """One plane per batch, per-line offsets free (thesis section 5.3.3): least squares for the
    gradient g with each line's slope g . (cos beta, sin beta); only g . a is observable when a
    batch has one direction, which the minimum-norm solution gives."""
    m, b = np.zeros((2, 2)), np.zeros(2)
    for s in sets:
        a = np.array([math.cos(s.azimuth), math.sin(s.azimuth)])
        x = np.arange(s.z.shape[1]) * s.dx
        xc = x - x.mean()
        m += s.z.shape[0] * (xc @ xc) * np.outer(a, a)
        b += ((s.z - s.z.mean(axis=1, keepdims=True)) @ xc).sum() * a
    g = np.linalg.lstsq(m, b, rcond=1e-9)[0]
    for s in sets:
        slope = g @ np.array([math.cos(s.azimuth), math.sin(s.azimuth)])
        x = np.arange(s.z.shape[1]) * s.dx
        s.z = s.z - slope * (x - x.mean())


def group_by_direction(sets):
    groups = []
    for s in sets:
        a = s.azimuth % (2 * math.pi)
        reversed_ = a >= math.pi - 1e-9
        beta = a - math.pi if reversed_ else a
        beta = 0.0 if abs(beta) < 1e-9 else beta
        g = next((g for g in groups if abs(g.beta - beta) < 1e-9), None)
        if g is None:
            g = Group(beta)
            groups.append(g)
        first = g.members[0][0] if g.members else s
        if abs(s.dx - first.dx) > 1e-9 * first.dx:
            raise InputError(
                f"{s.label} (dx = {s.dx} um) and {first.label} (dx = {first.dx} um) share the "
                f"azimuth {math.degrees(beta):g} deg but not the sample spacing")
        g.members.append((s, reversed_))
    return groups


def unbiased_macf(group, q):
    """Pooled unbiased MACF r(d) of a group at q = 2k hz, lags 0..min L - 1."""
    points = min(s.z.shape[1] for s, _ in group.members)
    n_fft = fft.next_fast_len(2 * max(s.z.shape[1] for s, _ in group.members))
    sums = np.zeros(points, complex)
    pairs = np.zeros(points)
    workers = os.cpu_count() or 1
    for s, reversed_ in group.members:
        power = np.zeros(n_fft)
        chunk = max(1, CHUNK_VALUES // n_fft)
        for start in range(0, s.z.shape[0], chunk):
            spectrum = fft.fft(np.exp(-1j * q * s.z[start:start + chunk]), n=n_fft, axis=1, workers=workers)
            power += (spectrum.real ** 2 + spectrum.imag ** 2).sum(axis=0)
        a = fft.ifft(power, workers=workers)[:points]
        sums += np.conj(a) if reversed_ else a
        pairs += s.z.shape[0] * (s.z.shape[1] - np.arange(points))
    return sums / pairs


def coherent_plateau(r):
    """c = |E[m]|^2 from the tail L/4..L/2 of the MACF, or 0 when the tail is noise around 0 or
    still decaying (then it is no plateau)."""
    n = len(r)
    tail = r.real[n // 4:max(n // 2, n // 4 + 2)]
    c, scatter = tail.mean(), tail.std()
    halves = np.array_split(tail, 2)
    drift = abs(halves[0].mean() - halves[1].mean())
    if c > 0 and c > 3 * scatter and drift < 0.1 * c:
        return min(c, 1.0)
    return 0.0


def default_bandlimit(r, c):
    """First lag (samples) at which |r - c| increases, searched up to L/2 (section 8.4.2)."""
    mag = np.abs(r[:len(r) // 2 + 1] - c)
    rises = np.nonzero(np.diff(mag) > 0)[0]
    return int(rises[0]) + 1 if rises.size else None


class DiffuseMacf:
    """2D diffuse MACF from radial slices (lags 0..cut-1 of r - c, 0 from the bandlimit on)."""

    def __init__(self, slices):
        self.slices = slices  # (beta, dx, values)
        self.radius = max(len(v) * dx for _, dx, v in slices)
        self.step = min(dx for _, dx, _ in slices)
        rays = [(beta, i, False) for i, (beta, _, _) in enumerate(slices)]
        rays += [(beta + math.pi, i, True) for i, (beta, _, _) in enumerate(slices)]
        self.rays = sorted(rays)

    def radial(self, ray, rho):
        beta, i, conj = ray
        _, dx, v = self.slices[i]
        grid = dx * np.arange(len(v) + 1)
        re = np.interp(rho, grid, np.append(v.real, 0.0), right=0.0)
        im = np.interp(rho, grid, np.append(v.imag, 0.0), right=0.0)
        return re - 1j * im if conj else re + 1j * im

    def __call__(self, x, y):
        rho = np.hypot(x, y)
        if len(self.slices) == 1:
            return self.radial(self.rays[0], rho).real
        angles = np.array([a for a, _, _ in self.rays])
        alpha = np.arctan2(y, x) % (2 * math.pi)
        hi = np.searchsorted(angles, alpha, side="right") % len(angles)
        lo = (hi - 1) % len(angles)
        span = (angles[hi] - angles[lo]) % (2 * math.pi)
        w = ((alpha - angles[lo]) % (2 * math.pi)) / np.where(span > 0, span, 2 * math.pi)
        values = np.stack([self.radial(ray, rho) for ray in self.rays])
        pick = lambda idx: np.take_along_axis(values, idx[None], axis=0)[0]
        return (1 - w) * pick(lo) + w * pick(hi)


def expected_periodogram(macf, phi, window, u):
    """P(u e_phi) = F{prj_phi(Lambda_W R)}(u) (Eq. 8.21), um^2, for the frequencies u (rad/um).
    Trapezoid on a grid of half the finest sample spacing; prj(-s) = conj prj(s)."""
    h = macf.step / 2
    s = h * np.arange(int(math.ceil(macf.radius / h)) + 1)
    t = h * np.arange(-len(s) + 1, len(s))
    cp, sp = math.cos(phi), math.sin(phi)
    prj = np.empty(len(s), complex)
    rows = max(1, GRID_VALUES // len(t))
    for start in range(0, len(s), rows):
        S, T = np.meshgrid(s[start:start + rows], t, indexing="ij")
        x, y = S * cp - T * sp, S * sp + T * cp
        lam = np.clip(1 - np.abs(x) / window, 0, None) * np.clip(1 - np.abs(y) / window, 0, None)
        prj[start:start + rows] = (macf(x, y) * lam).sum(axis=1) * h
    weights = np.full(len(s), 2 * h)
    weights[0] = h
    phase = np.exp(-1j * np.outer(u, s))
    return (phase @ (weights * prj)).real


def fresnel_unpolarised(cos_theta, m):
    """(|F_perp|^2 + |F_par|^2)/2 (Eq. 3.16), root with non-negative imaginary part."""
    s2 = 1 - cos_theta ** 2
    root = cmath.sqrt(m * m - s2)
    if root.imag < 0:
        root = -root
    perp = (cos_theta - root) / (cos_theta + root)
    par = (m * m * cos_theta - root) / (m * m * cos_theta + root)
    return (abs(perp) ** 2 + abs(par) ** 2) / 2


def predict(sets, theta_v_deg, theta_l_deg, wavelength, m, sample_azimuth_deg):
    """Returns (kept angles deg, intensity, notes)."""
    k = 2 * math.pi / wavelength
    tv, phi = math.radians(theta_v_deg), math.radians(sample_azimuth_deg)
    window = max(s.length for s in sets)
    groups = group_by_direction(sets)
    notes, kept, by_hz = [], [], {}
    for td in theta_l_deg:
        tl = math.radians(td)
        hz = (math.cos(tl) + math.cos(tv)) / 2
        if math.cos(tl) <= 0 or hz < HZ_MIN:
            notes.append(f"refused theta_l = {td:g} deg (hz = {hz:.4f})")
            continue
        kept.append((td, tl, hz))
        by_hz.setdefault(hz, []).append(len(kept) - 1)
    if not kept:
        raise InputError("no requested angle can be predicted")
    diffuse, coherent = np.zeros(len(kept)), np.zeros(len(kept))
    cuts, plateaus = [], []
    for hz, indices in by_hz.items():
        slices, c_lines = [], 0.0
        for g in groups:
            r = unbiased_macf(g, 2 * k * hz)
            c = coherent_plateau(r)
            cut = default_bandlimit(r, c)
            if cut is None:
                raise InputError(
                    f"scan window too short: along azimuth {math.degrees(g.beta):g} deg at hz = {hz:.4f} "
                    f"the MACF still decays at half the scan length")
            slices.append((g.beta, g.members[0][0].dx, r[:cut] - c))
            c_lines += c * g.lines
            cuts.append(cut * g.members[0][0].dx)
        c = c_lines / sum(g.lines for g in groups)
        plateaus.append(c)
        u = np.array([2 * k * (math.sin(kept[i][1]) + math.sin(tv)) / 2 for i in indices])
        diffuse[indices] = expected_periodogram(DiffuseMacf(slices), phi, window, u)
        ux, uy = u * math.cos(phi), u * math.sin(phi)
        coherent[indices] = c * window ** 2 * np.sinc(ux * window / (2 * math.pi)) ** 2 \
            * np.sinc(uy * window / (2 * math.pi)) ** 2
    negative = diffuse < 0
    if negative.any():
        notes.append(f"{negative.sum()} diffuse value(s) below 0 (truncation ringing, least "
                     f"{diffuse.min():.3e} um^2) set to 0")
        diffuse[negative] = 0
    v = np.array([math.sin(tv), 0, math.cos(tv)])
    intensity = np.empty(len(kept))
    for i, (_, tl, hz) in enumerate(kept):
        l = np.array([math.sin(tl), 0, math.cos(tl)])
        factor = ((1 + l @ v) / hz) ** 2 * fresnel_unpolarised(math.cos(tl), m)
        intensity[i] = factor * (diffuse[i] + coherent[i])
    notes.append(f"distinct hz = {len(by_hz)}, bandlimits {min(cuts):.4f}..{max(cuts):.4f} um, "
                 f"coherent fraction up to {max(plateaus):.3g}, window {window:g} um, "
                 f"{'isotropic' if len(groups) == 1 else f'{len(groups)} azimuths'}")
    return [td for td, _, _ in kept], intensity, notes


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--theta-v", type=float, default=24.6, help="camera angle, degrees")
    ap.add_argument("--theta-l", default="-60:10:0.5", help="light angles FROM:TO:STEP, degrees")
    ap.add_argument("--wavelength", type=float, default=0.5, help="um")
    ap.add_argument("--index", default="0.8126+6.0481j", help="complex index n+kj (or n+ki)")
    ap.add_argument("--sample-azimuth", type=float, default=0.0,
                    help="sample azimuth of the plane of incidence, degrees")
    ap.add_argument("--out", default="-", help="CSV path, - for stdout")
    ap.add_argument("files", nargs="+", metavar="FILE[@AZIMUTH_DEG[:BATCH]]")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    try:
        try:
            m = complex(a.index.replace("i", "j").replace(" ", ""))
        except ValueError:
            raise InputError(f"--index {a.index!r}: expected n+kj, e.g. 0.8126+6.0481j") from None
        if not (m.real > 0 and m.imag >= 0 and math.isfinite(abs(m))):
            raise InputError(f"--index {a.index!r}: must be n + ik with n > 0, k >= 0")
        if not (math.isfinite(a.wavelength) and a.wavelength > 0):
            raise InputError(f"--wavelength {a.wavelength}: must be a positive number of um")
        if not abs(a.theta_v) < 90:
            raise InputError(f"--theta-v {a.theta_v}: must lie strictly between -90 and 90")
        theta_l = parse_sweep(a.theta_l)
        sets = []
        for spec in a.files:
            path, azimuth, batch = parse_input(spec)
            try:
                z, dx = read_gsf(path)
            except OSError as e:
                raise InputError(f"{path}: {e.strerror}") from None
            sets.append(ProfileSet(str(path), math.radians(azimuth), batch, dx, z))
        for batch in sorted({s.batch for s in sets}):
            remove_batch_tilt([s for s in sets if s.batch == batch])
        angles, intensity, notes = predict(sets, a.theta_v, theta_l, a.wavelength, m, a.sample_azimuth)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows = "".join(f"{td:.6f},{val:.8e}\n" for td, val in zip(angles, intensity))
    if a.out == "-":
        sys.stdout.write("theta_l_deg,intensity\n" + rows)
    else:
        Path(a.out).write_text("theta_l_deg,intensity\n" + rows)
    for note in notes:
        print(note, file=sys.stderr)
    lines = sum(s.z.shape[0] for s in sets)
    print(f"profiles={lines} samples={max(s.z.shape[1] for s in sets)} angles={len(angles)} "
          f"seconds={time.perf_counter() - t0:.2f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
