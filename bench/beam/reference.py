"""Reference beam of the cart's probe from an independent field simulator (pymust, a port of
the MUST toolbox), for the simulator's beam test (tests/sim_beam.rs).

Run by hand, not at test time (the data file is committed):

    python3 -m venv /tmp/pm && /tmp/pm/bin/pip install pymust==0.1.9
    /tmp/pm/bin/python bench/beam/reference.py > config/beam/pymust-reference.json

The probe: 7.5 MHz linear array, 65 % pulse-echo bandwidth, pitch 0.3 mm (kerf 0.05 mm),
element height 4 mm, elevation lens at 20 mm, 27 active elements focused at 20 mm in
transmit, dynamic receive focus with an aperture at F-number 2 (at most the 27 elements),
c = 1540 m/s. For each depth the script computes pymust's field (pfield, with its
spectrum) across elevation at the beam's centre and across the lateral direction in the
elevation's centre, and gives

- the two-way amplitude profiles (one-way RMS pressure squared, normalised) and their FWHM;
- the phase-aware decorrelation of fully developed speckle for an elevational shift d:
  rho(d) = sum_f int h_f(z) conj(h_f(z - d)) dz / sum_f int |h_f(z)|^2 dz over the two-way
  responses h_f, and rho_I(d) = |rho(d)|^2 (the envelope-intensity correlation).

rho_I comes from the exact Rayleigh-Sommerfeld integral over the element height (lens delay,
exact distances) across the band, not from pymust's field, whose elevation phase is not right
for this: pymust 0.1.9 adds the elevation path's quadratic phase k z^2 / 2r twice (its
distances include the elevation offset and its multi-Gaussian beam model adds it again: at
10 mm, 0.5 mm off-axis, -0.52 rad against -0.94 from the exact integral and -0.94 from a
brute-force sum over the whole 27-element aperture), and it updates the elevation model at only
three frequencies of the band; its elevational profile is also about 20 % wider near the focus
than the exact sum (its four-Gaussian model of the rectangular element). So the elevational FWHM
is the brute-force sum's over the whole aperture (`elevational_fwhm_mm`; pymust's is kept as
`elevational_fwhm_mm_pymust`), the lateral FWHM is pymust's (transmit times dynamic receive),
and pymust's own rho_I is kept as `rho_i_pymust`, for the record.
"""

import json
import sys

import numpy as np
import pymust

C = 1540.0
DEPTHS_MM = [5.0, 10.0, 15.0, 20.0, 30.0, 40.0]
RECEIVE_F_NUMBER = 2.0
SHIFTS_MM = [round(0.05 * k, 2) for k in range(0, 25)]  # 0 .. 1.2 mm


def probe():
    p = pymust.utils.Param()
    p.fc = 7.5e6
    p.bandwidth = 65
    p.pitch = 0.3e-3
    p.kerf = 0.05e-3
    p.width = p.pitch - p.kerf
    p.Nelements = 27
    p.height = 4e-3
    p.focus = 20e-3
    p.c = C
    p.attenuation = 0
    return p


def fwhm(x, a):
    """Full width at half maximum of a profile sampled at x (linear interpolation)."""
    a = a / a.max()
    i = int(np.argmax(a))
    lo = i
    while lo > 0 and a[lo] > 0.5:
        lo -= 1
    hi = i
    while hi < len(a) - 1 and a[hi] > 0.5:
        hi += 1
    xl = x[lo] + (0.5 - a[lo]) * (x[lo + 1] - x[lo]) / (a[lo + 1] - a[lo])
    xh = x[hi - 1] + (0.5 - a[hi - 1]) * (x[hi] - x[hi - 1]) / (a[hi] - a[hi - 1])
    return float(xh - xl)


def strip_field(depth_mm, zs_mm, k_per_mm, height_mm=4.0, lens_mm=20.0, n=401):
    """One-way field across elevation at a depth: the Rayleigh-Sommerfeld integral over the
    element height with the lens's delay, exact distances (no paraxial step), phase relative
    to the on-axis path."""
    zeta = np.linspace(-height_mm / 2, height_mm / 2, n)
    r = np.sqrt(depth_mm**2 + (zs_mm[:, None] - zeta[None, :]) ** 2)
    phase = k_per_mm * (r - zeta[None, :] ** 2 / (2 * lens_mm) - depth_mm)
    return np.sum(np.exp(1j * phase) * (depth_mm / r) / r, axis=1)


def elevation_fwhm_exact(depth_mm, k0_per_mm):
    """Two-way elevational FWHM from a brute-force Rayleigh-Sommerfeld sum over the whole
    active aperture (27 elements focused at 20 mm, each element 0.25 mm wide and 4 mm high
    behind the lens), exact distances, over the band (3-point Gauss-Hermite on the pulse-echo
    power spectrum; (RMS one-way)^2, as pymust's profile)."""
    pitch, width, n, focus, lens, height = 0.3, 0.25, 27, 20.0, 20.0, 4.0
    xe = (np.arange(n) - (n - 1) / 2) * pitch
    zeta = np.linspace(-height / 2, height / 2, 161)
    xs = np.linspace(-width / 2, width / 2, 5)
    zs = np.arange(0.0, 4.0, 0.01)
    s = 0.325 / np.sqrt(2 * np.log(2)) / np.sqrt(2) * np.sqrt(3)
    power = np.zeros(len(zs))
    for f, w in [(1 - s, 1 / 6), (1.0, 2 / 3), (1 + s, 1 / 6)]:
        k = k0_per_mm * f
        field = np.zeros(len(zs), dtype=complex)
        for e in xe:
            delay = np.sqrt(focus**2 + e**2) - focus
            X = (e + xs)[None, :, None]
            Z = zeta[None, None, :]
            R = np.sqrt(X**2 + depth_mm**2 + (zs[:, None, None] - Z) ** 2)
            field += np.sum(np.exp(1j * k * (R - Z**2 / (2 * lens) - delay)) / R * (depth_mm / R), axis=(1, 2))
        power += w * np.abs(field) ** 2
    profile = power / power.max()  # (RMS one-way)^2, normalised
    i = np.where(profile >= 0.5)[0][-1]
    a, b = profile[i], profile[i + 1]
    return float(2 * (zs[i] + (a - 0.5) / (a - b) * 0.01))


def rho_i(h, step_mm):
    """Envelope-intensity correlation of fully developed speckle for each shift, from the
    two-way responses h[frequency, z] (weights included)."""
    energy = np.sum(np.abs(h) ** 2)
    out = []
    for d in SHIFTS_MM:
        k = int(round(d / step_mm))
        overlap = energy if k == 0 else np.sum(h[:, k:] * np.conj(h[:, :-k]))
        out.append(float(abs(overlap / energy) ** 2))
    return out


def main():
    param = probe()
    delays = pymust.txdelay(0.0, 20e-3, param)
    options = pymust.utils.Options()
    options.WaitBar = False
    options.dBThresh = -40
    out = {
        "generator": "bench/beam/reference.py",
        "pymust_version": "0.1.9",
        "probe": {
            "centre_frequency_mhz": 7.5,
            "bandwidth_percent": 65,
            "pitch_mm": 0.3,
            "kerf_mm": 0.05,
            "element_height_mm": 4.0,
            "elevation_focus_mm": 20.0,
            "active_elements": 27,
            "transmit_focus_mm": 20.0,
            "receive_f_number": RECEIVE_F_NUMBER,
            "speed_of_sound_m_s": C,
        },
        "shifts_mm": SHIFTS_MM,
        "depths": [],
    }
    step = 0.01  # mm
    zs = np.arange(-4.0, 4.0 + step / 2, step)
    xs = np.arange(-4.0, 4.0 + step / 2, step)
    for depth in DEPTHS_MM:
        y = depth * 1e-3
        n = len(zs)
        # Elevation (pymust's y axis) at the lateral centre.
        rp, spect, idx = pymust.pfield(
            np.zeros(n), zs * 1e-3, np.full(n, y), delays, param, options=options
        )
        spect = np.asarray(spect)[:, 0, :].T  # [frequency, z]
        # The decorrelation from the exact integral over the band: a Gaussian pulse-echo
        # spectrum with the probe's 65 % (-6 dB) bandwidth, 21 frequencies from 0.5 to 1.5 fc.
        sigma = 0.325 / np.sqrt(2 * np.log(2))
        fs = np.linspace(0.5, 1.5, 21)
        weights = np.exp(-((fs - 1) ** 2) / (2 * sigma**2))
        k0 = 2 * np.pi * param.fc / C * 1e-3  # rad/mm
        exact = np.stack([w * strip_field(depth, zs, k0 * f) ** 2 for w, f in zip(weights, fs)])
        el_profile = np.asarray(rp).ravel() ** 2
        # Lateral (pymust's x axis): transmit focused at 20 mm with all 27 elements; receive
        # focused at the depth with an aperture growing at F-number 2 (at most the 27).
        m = len(xs)
        rx_delays = pymust.txdelay(0.0, y, param)
        rp_tx, _, _ = pymust.pfield(xs * 1e-3, np.zeros(m), np.full(m, y), delays, param, options=options)
        rx = probe()
        elements = np.arange(param.Nelements) - (param.Nelements - 1) / 2
        half_aperture = min(depth / RECEIVE_F_NUMBER / 2, (param.Nelements - 1) / 2 * 0.3)
        rx.TXapodization = (np.abs(elements * 0.3) <= half_aperture + 1e-9).astype(np.float32)
        rp_rx, _, _ = pymust.pfield(xs * 1e-3, np.zeros(m), np.full(m, y), rx_delays, rx, options=options)
        lat_profile = np.asarray(rp_tx).ravel() * np.asarray(rp_rx).ravel()
        entry = {
            "depth_mm": depth,
            "elevational_fwhm_mm": elevation_fwhm_exact(depth, k0),
            "elevational_fwhm_mm_pymust": fwhm(zs, el_profile),
            "lateral_fwhm_mm": fwhm(xs, lat_profile),
            "rho_i": rho_i(exact, step),
            "rho_i_pymust": rho_i(spect**2, step),
        }
        out["depths"].append(entry)
        print(
            f"{depth:4.0f} mm: FWHM el {entry['elevational_fwhm_mm']:.3f} (pymust {entry['elevational_fwhm_mm_pymust']:.3f}) lat {entry['lateral_fwhm_mm']:.3f}; "
            f"rho_I(0.35) {entry['rho_i'][7]:.3f} (pymust's field: {entry['rho_i_pymust'][7]:.3f})",
            file=sys.stderr,
        )
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
