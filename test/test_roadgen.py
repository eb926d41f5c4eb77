"""Tests of the synthetic road, vehicle and floor-motion generators (npts_roll.sim)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal
from scipy import signal

from npts_roll.core.errors import ParameterError
from npts_roll.sim import floor, road, roadgen, vehicle

# A 13.1 km drive sampled every 0.05 m: 2^18 samples, enough Welch segments that per-bin PSD
# scatter is ~9 % (see _welch_relative_std) while generation stays ~0.1 s.
LONG_ROAD = road.RoadSpec("C", speed_m_s=20.0, duration_s=655.36, fs_hz=400.0)


def _welch_relative_std(n_samples: int, nperseg: int) -> float:
    """Relative standard deviation of one Welch PSD bin (Hann window, 50 % overlap).

    Welch (1967): K = 2 N / nperseg - 1 overlapping segments give nu = 2 K / (1 + 2 c^2)
    degrees of freedom, c = 0.167 the Hann correlation at 50 % overlap; std / mean = sqrt(2/nu).
    """
    k = 2 * n_samples // nperseg - 1
    nu = 2.0 * k / (1.0 + 2.0 * 0.167**2)
    return math.sqrt(2.0 / nu)


# --- ISO 8608 road --------------------------------------------------------------------------


def test_class_values_are_iso8608_geometric_means() -> None:
    # ISO 8608 Table (w = 2): geometric means 16, 64, 256, 1024 ... x 1e-6 m^3, x4 per class.
    expected = [16e-6 * 4**i for i in range(8)]
    assert_allclose(np.array([road.iso8608_gd_n0_m3(c) for c in "ABCDEFGH"]), np.array(expected), rtol=1e-15)
    assert road.iso8608_gd_n0_m3("c") == 256e-6
    # At n0 the PSD is Gd(n0); one octave up it is a quarter (slope -2).
    assert_allclose(road.iso8608_psd_m3(np.array([0.1, 0.2]), "B"), np.array([64e-6, 16e-6]), rtol=1e-15)


def test_profile_psd_matches_iso8608_class() -> None:
    prof = road.track_profiles(LONG_ROAD, np.random.default_rng(7))
    nperseg = 4096
    rel_std = _welch_relative_std(LONG_ROAD.n_samples, nperseg)
    fs_per_m = 1.0 / LONG_ROAD.dx_m
    # Stay a few Welch bins (0.005 cycles/m) inside the band edges, where the window smears the
    # abrupt cut-offs; 2.5 cycles/m is just under n_max = 2.83.
    for track in (prof.left_m, prof.right_m):
        n, psd = signal.welch(track, fs=fs_per_m, nperseg=nperseg)
        band = (n >= 0.03) & (n <= 2.5)
        ratio = psd[band] / road.iso8608_psd_m3(n[band], "C")
        # Every bin within 5 standard deviations of its chi-square scatter.
        assert np.all(np.abs(ratio - 1.0) < 5.0 * rel_std), (ratio.min(), ratio.max())
        # The mean over ~500 nearly independent bins to 4 standard errors (~0.017).
        assert abs(ratio.mean() - 1.0) < 4.0 * rel_std / math.sqrt(band.sum())
    # Nothing outside the band (above n_max): the spectrum there is window leakage only.
    n, psd = signal.welch(prof.left_m, fs=fs_per_m, nperseg=nperseg)
    above = n > 3.2
    assert np.all(psd[above] < 1e-3 * road.iso8608_psd_m3(3.2, "C"))


def test_profile_variance_matches_integral_of_psd() -> None:
    # Variance = integral of Gd over the band = Gd(n0) n0^2 (1/n_min - 1/n_max) for w = 2.
    prof = road.track_profiles(LONG_ROAD, np.random.default_rng(3))
    n0, lo, hi = 0.1, LONG_ROAD.n_min_cycles_per_m, LONG_ROAD.n_max_cycles_per_m
    expected = 256e-6 * n0**2 * (1.0 / lo - 1.0 / hi)
    # The variance is dominated by the few longest waves (lowest ~10 bins of the 13 km road):
    # its relative scatter is ~ sqrt(1/10); allow 3 of those.
    assert_allclose(np.var(prof.left_m), expected, rtol=3.0 * math.sqrt(0.1))


def test_temporal_psd_is_spatial_psd_over_speed() -> None:
    spec = road.RoadSpec("D", speed_m_s=25.0, duration_s=200.0, fs_hz=250.0)
    tyres = road.road_input(spec, np.random.default_rng(11), wheelbase_m=4.0)
    nperseg = 2048
    f, psd = signal.welch(tyres.front_left_m, fs=spec.fs_hz, nperseg=nperseg)
    band = (f >= 1.0) & (f <= 60.0)
    expected = road.iso8608_psd_m3(f[band] / spec.speed_m_s, "D") / spec.speed_m_s
    ratio = psd[band] / expected
    rel_std = _welch_relative_std(spec.n_samples, nperseg)
    assert np.all(np.abs(ratio - 1.0) < 5.0 * rel_std)


def test_rear_axle_sees_front_tracks_a_wheelbase_later() -> None:
    # 4.0 m at 20 m/s is 0.2 s = 80 samples at 400 Hz exactly, so the delay is a pure roll of
    # the periodic record; agreement to rounding (1e-12 of the ~cm elevations).
    spec = road.RoadSpec("C", speed_m_s=20.0, duration_s=30.0, fs_hz=400.0)
    tyres = road.road_input(spec, np.random.default_rng(5), wheelbase_m=4.0)
    assert_allclose(tyres.rear_left_m, np.roll(tyres.front_left_m, 80), atol=1e-12)
    assert_allclose(tyres.rear_right_m, np.roll(tyres.front_right_m, 80), atol=1e-12)
    # The same rng state gives the same tracks in space as in time.
    prof = road.track_profiles(spec, np.random.default_rng(5))
    assert_array_equal(prof.left_m, tyres.front_left_m)


def test_isotropic_coherence_limits_and_shape() -> None:
    n = np.array([0.0, 1e-4, 0.05, 0.1, 0.2, 0.5, 5.0])
    rho = road.isotropic_coherence(n, 1.7)
    assert rho[0] == 1.0
    assert_allclose(rho[1], 1.0, atol=1e-3)  # wavelength 10 km >> track width
    assert np.all(np.diff(rho) < 0.0)
    assert rho[-1] < 1e-20
    # w = 2: rho = x K1(x), x = 2 pi n B; at x = 1, K1(1) = 0.601907 (Abramowitz & Stegun 9.8).
    assert_allclose(road.isotropic_coherence(1.0 / (2.0 * np.pi * 1.7), 1.7), 0.6019072302, rtol=1e-9)
    # w = 3 (nu = 3/2) has the closed form (1 + x) exp(-x).
    x = np.array([0.3, 1.0, 2.5])
    assert_allclose(
        road.isotropic_coherence(x / (2 * np.pi * 1.7), 1.7, waviness=3.0), (1 + x) * np.exp(-x),
        rtol=1e-12,
    )


def test_track_coherence_follows_isotropic_model() -> None:
    prof = road.track_profiles(LONG_ROAD, np.random.default_rng(8))
    nperseg = 2048
    fs_per_m = 1.0 / LONG_ROAD.dx_m
    n, coh = signal.coherence(prof.left_m, prof.right_m, fs=fs_per_m, nperseg=nperseg)
    _, cross = signal.csd(prof.left_m, prof.right_m, fs=fs_per_m, nperseg=nperseg)
    gamma2 = road.isotropic_coherence(n, LONG_ROAD.track_width_m) ** 2
    k = LONG_ROAD.n_samples // nperseg  # independent (non-overlapping) segments
    for lo, hi in [(0.03, 0.06), (0.06, 0.12), (0.12, 0.25), (0.25, 0.5), (0.5, 2.5)]:
        m = (n >= lo) & (n < hi)
        # Estimated magnitude-squared coherence: bias ~ (1 - g2)^2 / K, per-bin standard
        # deviation ~ sqrt(2) g (1 - g2) / sqrt(K) (Carter, Knapp, Nuttall 1973); band mean to 4
        # of its standard errors plus a floor of 1/K for the bias.
        g2 = gamma2[m].mean()
        sd = math.sqrt(2.0) * math.sqrt(g2) * (1.0 - g2) / math.sqrt(k * m.sum())
        assert abs(coh[m].mean() - g2) < 4.0 * sd + 1.0 / k, (lo, coh[m].mean(), g2)
    # The isotropic cross-spectrum is real: no systematic phase where the tracks are coherent.
    m = (n >= 0.03) & (n < 0.12)
    assert abs(np.mean(np.angle(cross[m]))) < 0.05


def test_same_seed_same_road_and_motion() -> None:
    spec = road.RoadSpec("B", speed_m_s=15.0, duration_s=10.0, fs_hz=200.0)
    veh, mount = vehicle.VehicleParams(), vehicle.MountPoint()
    a = roadgen.road_floor_motion(spec, veh, mount, np.random.default_rng(42))
    b = roadgen.road_floor_motion(spec, veh, mount, np.random.default_rng(42))
    c = roadgen.road_floor_motion(spec, veh, mount, np.random.default_rng(43))
    for f in dataclasses.fields(floor.FloorMotion):
        assert_array_equal(getattr(a, f.name), getattr(b, f.name))
    assert not np.allclose(a.z_m, c.z_m)


# --- vehicle model --------------------------------------------------------------------------


def _two_mass_hz(m_body: float, m_wheel: float, k_susp: float, k_tyre: float,
                 k_ground: float = 0.0) -> list[float]:
    """Undamped frequencies of body--spring--wheel--tyre--ground, with an optional extra
    body-to-ground spring (gravity's negative stiffness in roll). Closed-form quadratic in w^2."""
    a = m_body * m_wheel
    b = -(k_susp * m_wheel + k_ground * m_wheel + (k_susp + k_tyre) * m_body)
    c = k_susp * k_tyre + k_ground * (k_susp + k_tyre)
    disc = math.sqrt(b * b - 4 * a * c)
    return sorted(math.sqrt(w2) / (2 * math.pi) for w2 in ((-b - disc) / (2 * a), (-b + disc) / (2 * a)))


def test_symmetric_vehicle_modes_match_closed_form() -> None:
    # Front = rear and a = b decouple heave, pitch, roll and axle warp into two-mass chains
    # whose frequencies are known exactly; the eigenvalues of A must reproduce them to rounding.
    veh = vehicle.VehicleParams(
        sprung_mass_kg=4000.0, roll_inertia_kg_m2=2400.0, pitch_inertia_kg_m2=12000.0,
        wheelbase_m=4.0, cg_to_front_axle_m=2.0, cg_height_above_roll_axis_m=0.5,
        unsprung_mass_front_kg=150.0, unsprung_mass_rear_kg=150.0,
        spring_front_n_per_m=100e3, spring_rear_n_per_m=100e3,
        damper_front_ns_per_m=0.0, damper_rear_ns_per_m=0.0,
        tyre_front_n_per_m=500e3, tyre_rear_n_per_m=500e3,
        anti_roll_front_nm_per_rad=0.0, anti_roll_rear_nm_per_rad=0.0,
    )
    track = 1.7
    a, _ = vehicle.vehicle_state_space(veh, track_width_m=track)
    poles = np.linalg.eigvals(a)
    assert_allclose(poles.real, 0.0, atol=1e-9)  # undamped
    got = np.sort(np.abs(poles.imag))[::2] / (2 * np.pi)

    ks, kt, mu = 100e3, 500e3, 150.0
    roll_axis_inertia = 2400.0 + 4000.0 * 0.5**2  # parallel axis to the roll axis
    expected = (
        _two_mass_hz(4000.0 / 4, mu, ks, kt)                       # heave, per corner
        + _two_mass_hz(12000.0 / (4 * 2.0**2), mu, ks, kt)         # pitch, lever a = 2 m
        + _two_mass_hz(roll_axis_inertia / track**2, mu, ks, kt,   # roll, lever B/2
                       k_ground=-4000.0 * 9.81 * 0.5 / track**2)
        + [math.sqrt((ks + kt) / mu) / (2 * math.pi)]              # axle warp, body still
    )
    assert_allclose(got, np.sort(expected), rtol=1e-9)


def test_default_ambulance_modes_are_plausible() -> None:
    modes = vehicle.vehicle_modes(vehicle.VehicleParams())
    by_name: dict[str, list[vehicle.Mode]] = {}
    for m in modes:
        by_name.setdefault(m.name, []).append(m)
    heave = by_name["heave"][0]
    roll = by_name["roll"][0]
    # Body heave between the front and rear ride frequencies sqrt(k_ride / m_corner) / 2 pi,
    # k_ride = ks kt / (ks + kt): 1.29 Hz front, 1.47 Hz rear for the defaults.
    v = vehicle.VehicleParams()
    m_front = v.sprung_mass_kg * v.cg_to_rear_axle_m / v.wheelbase_m / 2
    m_rear = v.sprung_mass_kg * v.cg_to_front_axle_m / v.wheelbase_m / 2
    ride_f = math.sqrt(60e3 * 320e3 / 380e3 / m_front) / (2 * math.pi)
    ride_r = math.sqrt(150e3 * 640e3 / 790e3 / m_rear) / (2 * math.pi)
    assert ride_f < heave.natural_frequency_hz < ride_r
    assert 1.0 < heave.natural_frequency_hz < 1.5
    assert 1.0 < roll.natural_frequency_hz < 2.0
    assert 0.15 < heave.damping_ratio < 0.4
    # Wheel hop: sqrt((ks + kt) / mu) / 2 pi = 10.6 Hz front, 9.8 Hz rear, uncoupled.
    hops = [m.natural_frequency_hz for m in modes if m.name.endswith(("_hop", "_tramp"))]
    assert len(hops) == 4
    assert all(8.5 < f < 12.0 for f in hops)
    assert all(m.damping_ratio > 0.0 for m in modes)


def test_static_gains_have_sae_signs() -> None:
    # DC gain -C A^-1 B: road displacements (SAE, down positive) held constant.
    veh, track = vehicle.VehicleParams(), 1.7
    mount = vehicle.MountPoint(x_mount_m=-0.7, y_mount_m=-0.2, floor_height_above_roll_axis_m=0.25)
    a, b, c, _ = vehicle.floor_state_space(veh, mount, track_width_m=track)
    gain = -c @ np.linalg.solve(a, b)
    z, y, theta = (vehicle.FLOOR_OUTPUTS.index(k) for k in ("z_m", "y_m", "theta_rad"))
    # All four tyres 1 cm lower: the whole car translates 1 cm down, no roll.
    all4 = gain @ np.full(4, 0.01)
    assert_allclose(all4[z], 0.01, rtol=1e-9)
    assert_allclose(all4[theta], 0.0, atol=1e-12)
    # Right tyres lower: right side down is positive roll; the floor (above the roll axis)
    # moves right, and a mount left of centre rises (z negative) relative to the heave.
    right = gain @ np.array([0.0, 0.01, 0.0, 0.01])
    assert right[theta] > 0.0  # the sign is the convention under test
    assert_allclose(right[y], 0.25 * right[theta], rtol=1e-12)
    # The centre goes down half the 1 cm; the mount 0.2 m left of it rises by 0.2 m x roll.
    assert_allclose(right[z], 0.005 - 0.2 * right[theta], rtol=1e-9)
    # Rear tyres lower: nose up (positive pitch); a mount behind the CG goes down more.
    rear = gain @ np.array([0.0, 0.0, 0.01, 0.01])
    # Held still, the body lies on the road's plane: 0 at the front axle, 1 cm at the rear one, so
    # a point 0.7 m behind the CG (cg_to_front + 0.7 m behind the front axle) is that share of 1 cm.
    assert_allclose(rear[z], 0.01 * (veh.cg_to_front_axle_m + 0.7) / veh.wheelbase_m, rtol=1e-9)
    assert_allclose(rear[theta], 0.0, atol=1e-12)


# --- floor motion ---------------------------------------------------------------------------


def _central_difference_ok(f: np.ndarray, fd: np.ndarray, f3_max: float, dt: float) -> None:
    """Check fd is the derivative of f. The central difference (f[k+1] - f[k-1]) / 2 dt differs
    from f'(t_k) by dt^2 / 6 f'''(xi) (Taylor), so by at most dt^2 / 6 max|f'''|; plus rounding
    of f at 1e-12 of its range."""
    cd = (f[2:] - f[:-2]) / (2.0 * dt)
    tol = dt**2 / 6.0 * f3_max + 1e-12 * np.ptp(f) / dt
    assert np.max(np.abs(cd - fd[1:-1])) < tol


def _bound_from_samples(fdd: np.ndarray, dt: float, order: int) -> float:
    """Bound on the 3rd (order=3) or 4th (order=4) derivative of f from samples of f'': the
    largest sampled finite difference, doubled since a peak can fall between samples."""
    d = np.gradient(fdd, dt)
    if order == 4:
        d = np.gradient(d, dt)
    return 2.0 * float(np.max(np.abs(d)))


def test_road_floor_motion_derivatives_are_consistent() -> None:
    spec = road.RoadSpec("C", speed_m_s=roadgen.ARTERIAL_SPEED_M_S, duration_s=20.0, fs_hz=500.0)
    fm = roadgen.road_floor_motion(spec, vehicle.VehicleParams(), vehicle.MountPoint(), np.random.default_rng(1))
    dt = 1.0 / spec.fs_hz
    assert fm.y_m is not None and fm.yd_m_s is not None
    for x, xd, xdd in ((fm.z_m, fm.zd_m_s, fm.zdd_m_s2),
                       (fm.theta_rad, fm.thetad_rad_s, fm.thetadd_rad_s2),
                       (fm.y_m, fm.yd_m_s, fm.ydd_m_s2)):
        _central_difference_ok(x, xd, _bound_from_samples(xdd, dt, 3), dt)
        _central_difference_ok(xd, xdd, _bound_from_samples(xdd, dt, 4), dt)
    # Lateral motion is roll about the roll axis 0.25 m below the floor: y = h theta exactly.
    assert_allclose(fm.ydd_m_s2, 0.25 * fm.thetadd_rad_s2, rtol=1e-12, atol=1e-15)
    assert_allclose(fm.t_s, np.arange(spec.n_samples) * dt, rtol=0, atol=1e-12)


def test_road_floor_motion_starts_in_steady_state() -> None:
    # Started at the periodic steady state: the record wraps around seamlessly, so the step
    # from the last sample to the first is an ordinary step (no start-up transient).
    spec = road.RoadSpec("C", speed_m_s=20.0, duration_s=10.0, fs_hz=400.0)
    fm = roadgen.road_floor_motion(spec, vehicle.VehicleParams(), vehicle.MountPoint(), np.random.default_rng(2))
    dt = 1.0 / spec.fs_hz
    wrap = fm.z_m[0] - fm.z_m[-1]
    predicted = 0.5 * dt * (fm.zd_m_s[0] + fm.zd_m_s[-1])
    # Trapezoid rule: error at most dt^3 / 12 max|z'''|.
    assert abs(wrap - predicted) < dt**3 / 12 * _bound_from_samples(fm.zdd_m_s2, dt, 3)


def test_sines_motion_exact_derivatives() -> None:
    fs = 1000.0
    t = np.arange(0.0, 2.0, 1.0 / fs)
    heave = [(1.0, 0.5, 0.3), (9.0, 1.2, 1.0), (40.0, 0.3, -0.5)]
    sway = [(2.5, 0.4, 0.0), (17.0, 0.2, 2.0)]
    roll = [(4.0, 3.0, 0.7), (33.0, 1.5, 0.1)]
    fm = floor.sines_motion(t, heave=heave, sway=sway, roll=roll)
    # Analytic: acceleration amp sin(wt + p), displacement -amp/w^2 sin(wt + p).
    w = 2 * np.pi * 9.0
    one = floor.sines_motion(t, heave=[(9.0, 1.2, 1.0)])
    assert_allclose(one.zdd_m_s2, 1.2 * np.sin(w * t + 1.0), atol=1e-12)
    assert_allclose(one.zd_m_s, -1.2 / w * np.cos(w * t + 1.0), atol=1e-14)
    assert_allclose(one.z_m, -1.2 / w**2 * np.sin(w * t + 1.0), atol=1e-16)
    assert_allclose(one.ydd_m_s2, 0.0)
    # Finite differences agree to the central-difference truncation bound.
    dt = 1.0 / fs
    assert fm.y_m is not None and fm.yd_m_s is not None
    for x, xd, xdd, terms in ((fm.z_m, fm.zd_m_s, fm.zdd_m_s2, heave),
                              (fm.y_m, fm.yd_m_s, fm.ydd_m_s2, sway),
                              (fm.theta_rad, fm.thetad_rad_s, fm.thetadd_rad_s2, roll)):
        # Exact bounds: |x'''| <= sum amp w, |x''''| <= sum amp w^2.
        b3 = sum(a * 2 * np.pi * f for f, a, _ in terms)
        b4 = sum(a * (2 * np.pi * f) ** 2 for f, a, _ in terms)
        _central_difference_ok(x, xd, b3, dt)
        _central_difference_ok(xd, xdd, b4, dt)


def test_sines_random_phases_from_rng() -> None:
    t = np.linspace(0.0, 1.0, 501)
    a = floor.FloorMotion.from_sines(t, heave=[(5.0, 1.0)], rng=np.random.default_rng(0))
    b = floor.FloorMotion.from_sines(t, heave=[(5.0, 1.0)], rng=np.random.default_rng(0))
    assert_array_equal(a.zdd_m_s2, b.zdd_m_s2)
    assert_allclose(np.max(np.abs(a.zdd_m_s2)), 1.0, rtol=1e-3)  # 500 samples/s of 5 Hz
    with pytest.raises(ParameterError, match="phase"):
        floor.sines_motion(t, heave=[(5.0, 1.0)])


def test_arterial_scenario_levels() -> None:
    # The paper's scenario over 60 s (the default is the paper's 278 s): floor vertical r.m.s.
    # of order 0.5-1.5 m/s^2, roll rate a few deg/s, most vertical energy in 1-20 Hz.
    fm = roadgen.arterial_floor_motion(np.random.default_rng(2024), duration_s=60.0, fs_hz=400.0)
    rms = fm.rms()
    assert 0.5 < rms["zdd_m_s2"] < 1.5
    assert 1.0 < math.degrees(rms["thetad_rad_s"]) < 5.0
    f, psd = signal.welch(fm.zdd_m_s2, fs=400.0, nperseg=2048)
    in_band = psd[(f >= 1.0) & (f <= 20.0)].sum() / psd.sum()
    assert in_band > 0.75
    assert math.isclose(fm.fs_hz, 400.0, rel_tol=1e-9)


# --- validation -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"road_class": "I"}, "road_class"),
        ({"road_class": 3}, "road_class"),
        ({"speed_m_s": 0.0}, "speed_m_s must be > 0"),
        ({"speed_m_s": float("nan")}, "finite"),
        ({"duration_s": -1.0}, "duration_s"),
        ({"fs_hz": True}, "number"),
        ({"track_width_m": 0.0}, "track_width_m"),
        ({"n_max_cycles_per_m": 0.01}, "must exceed"),
        ({"duration_s": 0.01}, "at least 16"),
        ({"fs_hz": 0.2, "duration_s": 1000.0}, "raise fs_hz"),  # 100 m per sample
        ({"duration_s": 1.0, "n_min_cycles_per_m": 0.011, "n_max_cycles_per_m": 0.02},
         "no Fourier component"),  # 20 m of road: first bin 0.05 cycles/m
    ],
)
def test_invalid_road_spec_raises(changes: dict[str, object], match: str) -> None:
    base: dict[str, object] = {"road_class": "B", "speed_m_s": 20.0, "duration_s": 10.0,
                               "fs_hz": 200.0}
    base.update(changes)
    with pytest.raises(ParameterError, match=match):
        road.RoadSpec(**base)  # type: ignore[arg-type]


def test_road_spec_normalises_class() -> None:
    assert road.RoadSpec("c", 20.0, 10.0, 200.0).road_class == "C"


@pytest.mark.parametrize(
    "changes",
    [
        {"sprung_mass_kg": 0.0},
        {"cg_to_front_axle_m": 4.5},
        {"damper_front_ns_per_m": -1.0},
        {"tyre_rear_n_per_m": float("inf")},
        {"roll_inertia_kg_m2": "big"},
    ],
)
def test_invalid_vehicle_raises(changes: dict[str, object]) -> None:
    with pytest.raises(ParameterError):
        vehicle.VehicleParams(**changes)  # type: ignore[arg-type]


def test_unstable_vehicle_and_short_road_raise() -> None:
    spec = road.RoadSpec("B", 20.0, 10.0, 200.0)
    tippy = vehicle.VehicleParams(cg_height_above_roll_axis_m=20.0)  # m g h beats roll stiffness
    with pytest.raises(ParameterError, match="stable"):
        roadgen.road_floor_motion(spec, tippy, vehicle.MountPoint(), np.random.default_rng(0))
    short = road.RoadSpec("B", 1.0, 3.0, 20.0)  # 3 m of road, shorter than the wheelbase
    with pytest.raises(ParameterError, match="wheelbase"):
        roadgen.road_floor_motion(short, vehicle.VehicleParams(), vehicle.MountPoint(), np.random.default_rng(0))


def test_floor_motion_validation_and_immutability() -> None:
    t = np.linspace(0.0, 1.0, 11)
    ok = {name: np.zeros(11) for name in floor._MOTION_ARRAYS}
    ok["t_s"] = t
    fm = floor.FloorMotion(**ok)
    assert len(fm) == 11 and fm.y_m is None
    with pytest.raises(ValueError):
        fm.z_m[0] = 1.0  # read-only
    with pytest.raises(ParameterError, match="samples"):
        floor.FloorMotion(**{**ok, "z_m": np.zeros(10)})
    with pytest.raises(ParameterError, match="increasing"):
        floor.FloorMotion(**{**ok, "t_s": t[::-1]})
    with pytest.raises(ParameterError, match="NaN"):
        floor.FloorMotion(**{**ok, "theta_rad": np.full(11, np.nan)})
    with pytest.raises(ParameterError, match="f_hz"):
        floor.sines_motion(t, roll=[(0.0, 1.0, 0.0)])
