//! Sensorless tracking on simulated speckle (reduced geometry): curves calibrated on frames at
//! known elevational steps, then sweeps tracked from the images alone.

use freehand::digitiser::RfFrame;
use freehand::sensorless::calibrate::calibrate;
use freehand::sensorless::{PatchGrid, SensorlessTracker};
use freehand::signal::{EnvelopeConfig, EnvelopeDetector, EnvelopeFrame};
use freehand::sim::{PhantomSpec, ProbeModel, Renderer};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};

struct Scanner {
    renderer: Renderer,
    detector: EnvelopeDetector,
    rf: RfFrame,
}

impl Scanner {
    fn new(seed: u64) -> Scanner {
        let probe = ProbeModel {
            vectors: 40,
            samples: 2600,
            ..ProbeModel::default()
        };
        let renderer = Renderer::new(probe, PhantomSpec::speckle(120.0), seed);
        let g = renderer.geometry();
        Scanner {
            detector: EnvelopeDetector::new(g, &EnvelopeConfig::default()).unwrap(),
            rf: RfFrame::new(g),
            renderer,
        }
    }

    /// Curves from 0.05 mm steps over 1.5 mm, far from where the sweeps run.
    fn calibrated_curves(&mut self) -> freehand::sensorless::DecorrelationCurves {
        let steps: Vec<(f64, EnvelopeFrame)> = (0..=30)
            .map(|k| {
                let z = 100.0 + k as f64 * 0.05;
                (z, self.frame(z, k))
            })
            .collect();
        calibrate(&steps, &grid(), 4.0, 0.05, 1.5).unwrap()
    }

    fn frame(&mut self, z: f64, k: u64) -> EnvelopeFrame {
        let pose =
            Isometry3::from_parts(Translation3::new(0.0, 0.0, z), UnitQuaternion::identity());
        self.renderer.render(&pose, k, &mut self.rf);
        let mut out = self.detector.new_frame();
        self.detector.process(&self.rf, &mut out);
        out
    }
}

fn grid() -> PatchGrid {
    PatchGrid {
        max_depth_mm: 27.0,
        ..PatchGrid::default()
    }
}

fn tracked_positions(
    scanner: &mut Scanner,
    curves: &freehand::sensorless::DecorrelationCurves,
    zs: &[f64],
) -> Vec<f64> {
    let mut tracker = SensorlessTracker::new(curves.clone(), grid(), vec![1, 2]);
    zs.iter()
        .enumerate()
        .map(|(k, &z)| {
            tracker
                .push(&scanner.frame(z, 1000 + k as u64))
                .elevation_mm
        })
        .collect()
}

/// A smoke test, not the goal: the speckle length goal is ≤ 3 % and this synthetic scanner's
/// monotone sweep comes out at −4.2 % (2026-12-17; −9.5 % before the adaptive references); the
/// bound (10 %) only says the tracker works at all. The goals are for the robustness study over unseen seeds (issue 12).
#[test]
fn smoke_speckle_sweeps_are_reconstructed_from_decorrelation() {
    let mut scanner = Scanner::new(21);
    let curves = scanner.calibrated_curves();
    assert!(curves.bands.len() >= 5);
    // Near the probe the curve falls faster than at the lens's focus: off focus the two-way
    // response's wavefront is curved, and speckle decorrelates with its complex overlap
    // (docs/simulator.md).
    let (at_focus, _) = curves.distance(0.5, 20.0);
    let (near_probe, _) = curves.distance(0.5, 6.0);
    assert!(near_probe < at_focus, "{near_probe} vs {at_focus}");

    // A monotone sweep: 6 mm in 0.15 mm steps.
    let zs: Vec<f64> = (0..=40).map(|k| k as f64 * 0.15).collect();
    let got = tracked_positions(&mut scanner, &curves, &zs);
    let length = got.last().unwrap() - got[0];
    let error = (length - 6.0) / 6.0 * 100.0;
    eprintln!("monotone sweep: reconstructed {length:.3} mm of 6 mm ({error:+.1}%)");
    assert!(error.abs() < 10.0, "length error {error:.1}%");

    // A sweep that turns back: 3 mm out, 1.5 mm back.
    let mut zs: Vec<f64> = (0..=20).map(|k| 50.0 + k as f64 * 0.15).collect();
    zs.extend((1..=10).map(|k| 53.0 - k as f64 * 0.15));
    let got = tracked_positions(&mut scanner, &curves, &zs);
    let turn = got[20] - got[0];
    let back = got[30] - got[20];
    eprintln!("direction change: out {turn:.3} mm (3.0), back {back:.3} mm (−1.5)");
    assert!(turn > 2.5 && turn < 3.5, "out {turn}");
    assert!(back < -1.0 && back > -2.0, "back {back}");
}

/// Intensity (envelope²) of a scanner frame.
fn intensity(frame: &EnvelopeFrame) -> Vec<f32> {
    frame.data.iter().map(|e| e * e).collect()
}

/// A probe pressed half an envelope sample deeper sees the same speckle, shifted axially: the
/// alignment must find it as correlated as the unshifted frame, or pressure reads as elevational
/// distance. Both frames against the same reference, with electronic noise of their own.
#[test]
fn an_axial_shift_between_samples_costs_no_correlation() {
    use freehand::sensorless::tracker::match_patches;
    let mut scanner = Scanner::new(8);
    let reference = scanner.frame(40.0, 1);
    let g = reference.geometry;
    let (nv, ns, spacing) = (g.vectors as usize, g.samples as usize, g.axial_spacing_mm);
    let mut median_correlation = |axial_mm: f64, k: u64| {
        let pose = Isometry3::from_parts(
            Translation3::new(0.0, axial_mm, 40.0),
            UnitQuaternion::identity(),
        );
        scanner.renderer.render(&pose, k, &mut scanner.rf);
        let mut shifted = scanner.detector.new_frame();
        scanner.detector.process(&scanner.rf, &mut shifted);
        let mut rho: Vec<f64> = match_patches(
            &grid(),
            &intensity(&shifted),
            &intensity(&reference),
            nv,
            ns,
            spacing,
        )
        .iter()
        .map(|m| m.correlation)
        .collect();
        rho.sort_by(f64::total_cmp);
        rho[rho.len() / 2]
    };
    let unshifted = median_correlation(0.0, 2);
    for (k, fraction) in [(3, 0.5), (4, 0.3), (5, -0.5)] {
        let shifted = median_correlation(fraction * spacing, k);
        eprintln!("shift {fraction} sample: median ρ {shifted:.4} against {unshifted:.4}");
        assert!(
            (unshifted - shifted).abs() < 0.01,
            "a {fraction}-sample shift changed the correlation by {:.4}",
            shifted - unshifted
        );
    }
}

/// The contrast factor the calibration measures, on patches it did not see: curve distance /
/// true distance falls with the patch's intensity contrast (high-contrast patches stay
/// correlated longer), and divided by the factor most of that is gone.
#[test]
fn the_contrast_factor_takes_out_what_contrast_does_to_a_distance() {
    use freehand::sensorless::tracker::match_patches;
    let mut scanner = Scanner::new(12);
    let curves = scanner.calibrated_curves();
    let k = curves
        .contrast_slope
        .expect("the calibration measures a contrast slope");
    // 12 mm in 0.15 mm steps: each patch place sees some 40 independent speckle patterns.
    let frames: Vec<(f64, Vec<f32>)> = (0..=80)
        .map(|i| {
            let z = 300.0 + i as f64 * 0.15;
            (z, intensity(&scanner.frame(z, 500 + i)))
        })
        .collect();
    let g = scanner.frame(0.0, 0).geometry;
    // Ratios (raw, corrected) by contrast, 0.15–0.45 mm apart: below 1.1 and above 1.25.
    let (mut low, mut high) = (Vec::new(), Vec::new());
    for (i, (zi, fi)) in frames.iter().enumerate() {
        for (zj, fj) in frames.iter().skip(i + 1) {
            let d = zj - zi;
            if d > 0.451 {
                continue;
            }
            for m in match_patches(
                &grid(),
                fj,
                fi,
                g.vectors as usize,
                g.samples as usize,
                g.axial_spacing_mm,
            ) {
                let raw = curves.distance(m.correlation, m.depth_mm).0 / d;
                let corrected = raw / curves.contrast_factor(m.contrast);
                if m.contrast < 1.1 {
                    low.push((raw, corrected));
                } else if m.contrast > 1.25 {
                    high.push((raw, corrected));
                }
            }
        }
    }
    let median = |v: &[(f64, f64)], pick: fn(&(f64, f64)) -> f64| {
        let mut x: Vec<f64> = v.iter().map(pick).collect();
        x.sort_by(f64::total_cmp);
        x[x.len() / 2]
    };
    let (raw_low, raw_high) = (median(&low, |p| p.0), median(&high, |p| p.0));
    let (cor_low, cor_high) = (median(&low, |p| p.1), median(&high, |p| p.1));
    eprintln!(
        "k {k:.3}; {} patches below contrast 1.1, {} above 1.25: raw {raw_low:.3} / {raw_high:.3}, \
         corrected {cor_low:.3} / {cor_high:.3}",
        low.len(),
        high.len()
    );
    assert!(low.len() > 500 && high.len() > 100);
    assert!(
        raw_low - raw_high > 0.08,
        "contrast should shorten a distance"
    );
    // Measured 2026-12-18: raw 1.000 / 0.828, corrected 1.007 / 1.042 (k 0.65, from a
    // calibration over 1.5 mm: few speckle patterns per place, so k is uncertain).
    assert!(
        (cor_low - cor_high).abs() < 0.3 * (raw_low - raw_high),
        "corrected: {cor_low:.3} against {cor_high:.3} (raw {raw_low:.3} / {raw_high:.3})"
    );
}

#[test]
fn tracking_a_frame_allocates_nothing_after_the_first() {
    let mut scanner = Scanner::new(4);
    let steps: Vec<(f64, EnvelopeFrame)> = (0..=10)
        .map(|k| (k as f64 * 0.1, scanner.frame(k as f64 * 0.1, k)))
        .collect();
    let mut curves = calibrate(&steps, &grid(), 4.0, 0.1, 1.0).unwrap();
    // With every bias reduction on, and a tilt shift (its values do not matter here): they too
    // must not allocate.
    for b in &mut curves.bands {
        b.tilt_shift_mm = Some(0.7 * (b.depth_mm - 15.0));
    }
    let mut tracker = SensorlessTracker::new(curves, grid(), vec![1, 2])
        .with_speckle_selection(freehand::sensorless::tracker::MAX_SPECKLE_CONTRAST)
        .with_noise_compensation();
    let frames: Vec<EnvelopeFrame> = (0..8)
        .map(|k| scanner.frame(20.0 + k as f64 * 0.15, 50 + k))
        .collect();
    tracker.push(&frames[0]);
    for f in &frames[1..7] {
        let info = allocation_counter::measure(|| {
            tracker.push(f);
        });
        assert_eq!(info.count_total, 0, "a push allocated");
    }
    // The fixed references at least (the adaptive ones reach back 0.9 mm here: beyond the curves).
    assert!(tracker.references().len() >= 2);
    assert!(tracker.references()[0].patches.len() >= 20);
    // With a measured orientation (the RANSAC filter in the loop) too.
    let tilt = |k: usize| {
        nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::x_axis(), 0.001 * k as f64)
    };
    for (k, f) in frames.iter().enumerate().skip(7) {
        tracker.push_oriented(f, tilt(k));
    }
    for (k, f) in frames.iter().enumerate().take(7) {
        let info = allocation_counter::measure(|| {
            tracker.push_oriented(f, tilt(k));
        });
        assert_eq!(info.count_total, 0, "an oriented push allocated");
    }
    // The fixed references at least (the adaptive ones reach back 0.9 mm here: beyond the curves).
    assert!(tracker.references().len() >= 2);
}

/// Off the elevational focus the beam's wavefront is curved, and a relative tilt shifts what the
/// speckle reads beyond the plane's geometry (docs/sensorless.md, "Tilt shift"): the images alone
/// read a deliberate 3° of tilt about twice too large (5.70°, 2026-12-18). Calibrated on speckle
/// that turns as it moves (elsewhere in the phantom), the shift has the curved wavefront's sign —
/// short above the elevational waist, long below it — and the same sweep tracked with it comes
/// within 0.6°; without the shift in the curves the test fails.
#[test]
fn the_calibrated_tilt_shift_recovers_a_deliberate_tilt() {
    use freehand::sensorless::calibrate::calibrate_tilt_shift;
    use freehand::sim::trajectory::rotation;
    use nalgebra::Vector3;
    let mut scanner = Scanner::new(31);
    let curves = scanner.calibrated_curves();
    let g = scanner.renderer.geometry();
    let c = Vector3::new(
        (g.vectors - 1) as f64 * 0.3 / 2.0,
        (g.samples - 1) as f64 * g.axial_spacing_mm / 2.0,
        0.0,
    );
    // A frame at elevation z, tilted about the frame centre.
    let mut turned = |z: f64, tilt_deg: f64, k: u64| {
        let pose = Isometry3::translation(0.0, 0.0, z)
            * Isometry3::from_parts(
                Translation3::from(c),
                rotation(tilt_deg.to_radians(), 0.0, 0.0),
            )
            * Isometry3::translation(-c.x, -c.y, 0.0);
        scanner.renderer.render(&pose, k, &mut scanner.rf);
        let mut e = scanner.detector.new_frame();
        scanner.detector.process(&scanner.rf, &mut e);
        (pose, e)
    };
    // The calibration (as config/scenarios/decorrelation-tilt-steps.toml): 0.05 mm and 0.025° a
    // frame, 3 mm out and 3 mm back.
    let (poses, turning): (Vec<Isometry3<f64>>, Vec<EnvelopeFrame>) = (0..=120u64)
        .map(|k| {
            turned(
                140.0 + 0.05 * k.min(120 - k) as f64,
                0.025 * k as f64,
                300 + k,
            )
        })
        .unzip();
    let shifted = calibrate_tilt_shift(&curves, &poses, &turning, &grid(), 1.5);
    assert!(shifted.has_tilt_shift());
    let shift: Vec<(f64, f64)> = shifted
        .bands
        .iter()
        .map(|b| (b.depth_mm, b.tilt_shift_mm.unwrap()))
        .collect();
    eprintln!("tilt shift (depth mm, mm per rad): {shift:.2?}");
    assert!(
        shift[0].1 < 0.0 && shift[shift.len() - 1].1 > 0.0,
        "{shift:?}"
    );
    // 30 frames, 0.15 mm and 0.1° of tilt apart.
    let frames: Vec<EnvelopeFrame> = (0..=30u64)
        .map(|k| turned(60.0 + k as f64 * 0.15, k as f64 * 0.1, 700 + k).1)
        .collect();
    let track = |curves: &freehand::sensorless::DecorrelationCurves| {
        let mut t = SensorlessTracker::new(curves.clone(), grid(), vec![1, 2]);
        frames
            .iter()
            .map(|f| t.push(f))
            .last()
            .unwrap()
            .tilt
            .to_degrees()
    };
    let (plain, compensated) = (track(&curves), track(&shifted));
    eprintln!("3° of tilt: plain {plain:.2}°, with the tilt shift {compensated:.2}°");
    assert!(plain > 4.5, "{plain}");
    assert!((compensated - 3.0).abs() < 0.6, "{compensated}");
}

/// Bias reductions on the shipped sessions (docs/sensorless.md), smoke cases. On speckle scanned
/// 15 dB noisier than the calibration the noise tilts the plane (+8.27°, 2026-12-18) and the
/// noise compensation takes most of it out (+2.51°); on the tissue sweep (+2.4 %, +0.77° plain)
/// speckle selection, which acts on the distance fit only, must not make things worse.
#[test]
fn smoke_bias_reductions_on_the_shipped_sessions() {
    use freehand::evaluate::sensorless::{self as evaluate, BiasReduction};
    use freehand::session_dir::SessionDir;
    use freehand::sim::{session, Scenario};
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/scenarios");
    let dir = tempfile::tempdir().unwrap();
    let mut sessions = Vec::new();
    for name in [
        "decorrelation-steps",
        "linear-sweep-tissue",
        "speckle-rotation",
    ] {
        let mut s = Scenario::load(&root.join(format!("{name}.toml"))).unwrap();
        if name == "speckle-rotation" {
            s.probe.snr_db_at_10mm -= 15.0;
            s.probe.snr_db_at_40mm -= 15.0;
        }
        let out = dir.path().join(name);
        session::run(&s, &out).unwrap();
        sessions.push(evaluate::load_session(&SessionDir::new(out)).unwrap());
    }
    let g = PatchGrid::default();
    let curves = evaluate::calibrate_session(&sessions[0], &g).unwrap();
    let run_on = |session: usize, speckle_selection, noise| {
        let e = evaluate::evaluate(
            &sessions[session],
            &curves,
            &g,
            BiasReduction {
                speckle_selection,
                noise,
            },
        );
        let p = &e.parts[0];
        (p.length_error_percent, p.tilt_error_deg)
    };
    let run = |speckle_selection| run_on(1, speckle_selection, false);
    // Speckle scanned 15 dB noisier than the curves were calibrated at (docs/sensorless.md):
    // the noise tilts the plane (uneven in depth: the deep patches are the noisiest) and the
    // compensation takes that out; it over-corrects the length (not asserted: not solved).
    let (noisy_len, noisy_tilt) = run_on(2, false, false);
    let (compensated_len, compensated_tilt) = run_on(2, false, true);
    eprintln!("speckle 15 dB noisier: {noisy_len:+.1}%, {noisy_tilt:+.2}° plain; {compensated_len:+.1}%, {compensated_tilt:+.2}° noise-compensated");
    assert!(
        noisy_tilt.abs() > 3.0,
        "the noise tilts the plane: {noisy_tilt}°"
    );
    assert!(
        compensated_tilt.abs() < noisy_tilt.abs() / 1.5,
        "compensated {compensated_tilt}° (plain {noisy_tilt}°)"
    );
    let (plain_len, plain_tilt) = run(false);
    let (len, tilt) = run(true);
    eprintln!("tissue: {plain_len:+.1}%, {plain_tilt:+.2}° plain; {len:+.1}%, {tilt:+.2}° speckle selection");
    assert!(
        tilt.abs() <= plain_tilt.abs(),
        "tilt {tilt} vs plain {plain_tilt}"
    );
    // The selection never makes things worse (the plain track's length is within a few per
    // cent since the adaptive references; it took −24.5 % to −17.2 % before).
    assert!(
        len.abs() <= plain_len.abs() + 1.0,
        "length {len}% (plain {plain_len}%)"
    );
}

/// A frame tracked with an orientation extrapolated past the sensor's newest sample, then
/// refined: the recent frames re-integrated with the refined orientations come out exactly as
/// if those had been there from the start (every pair's filter and direction redone), and
/// re-integration allocates nothing.
#[test]
fn refined_orientations_re_integrate_the_recent_frames_exactly() {
    use nalgebra::Vector3;
    let mut scanner = Scanner::new(33);
    let curves = scanner.calibrated_curves();
    // 3 mm out and 1.2 mm back, the sensor measuring a slow tilt.
    let mut zs: Vec<f64> = (0..=20).map(|k| 40.0 + k as f64 * 0.15).collect();
    zs.extend((1..=8).map(|k| 43.0 - k as f64 * 0.15));
    let frames: Vec<EnvelopeFrame> = zs
        .iter()
        .enumerate()
        .map(|(k, &z)| scanner.frame(z, 3000 + k as u64))
        .collect();
    let truth = |k: usize| UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.0005 * k as f64);
    // An extrapolation's error: 0.4° about a wandering axis.
    let extrapolated = |k: usize| {
        let axis = Vector3::new((k as f64).sin(), (k as f64).cos(), 0.3);
        truth(k) * UnitQuaternion::from_scaled_axis(axis.normalize() * 0.4f64.to_radians())
    };
    let new = || SensorlessTracker::new(curves.clone(), grid(), vec![1, 2]);
    let (mut right, mut wrong, mut refined) = (new(), new(), new());
    for (k, f) in frames.iter().enumerate() {
        right.push_oriented(f, truth(k));
        wrong.push_oriented(f, extrapolated(k));
        refined.push_oriented(f, extrapolated(k));
        // Each orientation refined two frames later (as the sensor's samples come).
        if k >= 2 {
            assert!(refined.refine(k - 2, truth(k - 2)));
            let info = allocation_counter::measure(|| {
                assert_eq!(refined.reintegrate(), Some(k - 2));
            });
            assert_eq!(info.count_total, 0, "re-integration allocated");
        }
    }
    let n = frames.len();
    assert!(refined.refine(n - 2, truth(n - 2)) && refined.refine(n - 1, truth(n - 1)));
    assert_eq!(refined.reintegrate(), Some(n - 2));
    assert_eq!(refined.reintegrate(), None, "nothing left to re-integrate");
    let elevation = |t: &SensorlessTracker, k| t.state(k).unwrap().elevation_mm;
    for k in 0..n {
        let (a, b) = (right.state(k).unwrap(), refined.state(k).unwrap());
        assert!(
            (a.elevation_mm - b.elevation_mm).abs() < 1e-12
                && (a.tilt - b.tilt).abs() < 1e-12
                && (a.yaw - b.yaw).abs() < 1e-12
                && a.direction == b.direction,
            "frame {k}: {a:?} vs {b:?}"
        );
    }
    let length = |t: &SensorlessTracker| elevation(t, 20) - elevation(t, 0);
    eprintln!(
        "out 3 mm: with the true orientations {:.3} mm, extrapolated {:.3} mm, refined {:.3} mm",
        length(&right),
        length(&wrong),
        length(&refined)
    );
    // Not vacuous: the extrapolated orientations alone track differently (the measured
    // orientation fixes each pair's slopes; the frames are placed by their pair distances,
    // which it does not change).
    let tilt = |t: &SensorlessTracker| t.state(20).unwrap().tilt;
    assert!((tilt(&wrong) - tilt(&right)).abs() > 1e-5);
    // Beyond the kept history a frame cannot be refined.
    assert!(!refined.refine(n + 5, truth(0)));
}

/// With a measured orientation at every frame, every frame's tilt and yaw are the measured
/// rotation's from the first frame, exactly — on a sweep that starts from rest (frames no
/// reference reads) and turns about all three axes by degrees, where adding each pair's small
/// angles errs by their products (0.05° here), and whatever roll the images see.
#[test]
fn measured_orientations_give_the_frames_tilt_and_yaw_exactly() {
    use freehand::orientation::tilt_yaw_roll;
    let mut scanner = Scanner::new(41);
    let curves = scanner.calibrated_curves();
    // Held for 4 frames, then 3 mm out and 1.2 mm back.
    let mut zs: Vec<f64> = vec![40.0; 4];
    zs.extend((1..=20).map(|k| 40.0 + k as f64 * 0.15));
    zs.extend((1..=8).map(|k| 43.0 - k as f64 * 0.15));
    let measured = |k: usize| {
        let t = k as f64 / 10.0;
        UnitQuaternion::from_euler_angles(
            (1.5 * t).to_radians(),
            (-2.0 * t + 0.5 * t * t).to_radians(),
            (3.0 * (0.7 * t).sin()).to_radians(),
        )
    };
    let mut tracker = SensorlessTracker::new(curves, grid(), vec![1, 2]);
    let mut added = [0.0f64; 2];
    let mut worst_added = 0.0f64;
    for (k, &z) in zs.iter().enumerate() {
        let state = tracker.push_oriented(&scanner.frame(z, 5000 + k as u64), measured(k));
        let [tilt, yaw, _] = tilt_yaw_roll(&(measured(0).inverse() * measured(k)));
        assert!(
            (state.tilt - tilt).abs() < 1e-9 && (state.yaw - yaw).abs() < 1e-9,
            "frame {k}: tilt {} yaw {} against the measured {tilt} {yaw} (rad)",
            state.tilt,
            state.yaw
        );
        // What adding the frame-to-frame angles would give.
        if k > 0 {
            let [dt, dy, _] = tilt_yaw_roll(&(measured(k - 1).inverse() * measured(k)));
            added = [added[0] + dt, added[1] + dy];
            worst_added = worst_added.max((added[0] - tilt).abs().max((added[1] - yaw).abs()));
        }
    }
    // Not vacuous: the small angles added would be off by hundredths of a degree.
    assert!(
        worst_added.to_degrees() > 0.02,
        "added angles off by {}°",
        worst_added.to_degrees()
    );
}

/// With a measured orientation the images' own yaw (`image_yaw`, the check of the sensor's
/// heading) is what the images alone say, as if no sensor were there: the same references,
/// each weighted by the images' own accumulated variance — not the sensor's, which is the same
/// through every reference and would favour the short baselines whose errors add up (on the
/// cart's full geometry the magnetic repair then followed a yaw 0.03° worse than the images').
#[test]
fn the_images_own_yaw_is_the_same_with_a_sensor_as_without() {
    let mut scanner = Scanner::new(43);
    let curves = scanner.calibrated_curves();
    let zs: Vec<f64> = (0..30).map(|k| 40.0 + k as f64 * 0.12).collect();
    // The sensor's heading wandering off by degrees (a magnetic disturbance) and tilting.
    let measured = |k: usize| {
        let t = k as f64 / 10.0;
        UnitQuaternion::from_euler_angles((0.8 * t).to_radians(), (3.0 * t * t).to_radians(), 0.0)
    };
    let mut alone = SensorlessTracker::new(curves.clone(), grid(), vec![1, 2, 3]);
    let mut oriented = SensorlessTracker::new(curves, grid(), vec![1, 2, 3]);
    let mut spread = 0.0f64;
    for (k, &z) in zs.iter().enumerate() {
        let frame = scanner.frame(z, 7000 + k as u64);
        let a = alone.push(&frame);
        let o = oriented.push_oriented(&frame, measured(k));
        assert!(
            (a.yaw - o.image_yaw).abs() < 1e-9 && (a.yaw_var - o.image_yaw_var).abs() < 1e-15,
            "frame {k}: the images alone {} ± {}, with the sensor {} ± {} (rad)",
            a.yaw,
            a.yaw_var.sqrt(),
            o.image_yaw,
            o.image_yaw_var.sqrt()
        );
        spread = spread.max((o.yaw - o.image_yaw).abs());
    }
    // Not vacuous: the sensor's yaw is far from the images'.
    assert!(spread.to_degrees() > 5.0, "{}°", spread.to_degrees());
}

/// The direction's diagnostics: each frame says whether the probe moved (a step beyond twice its
/// uncertainty) and how strongly the distances to the older references favour the direction
/// believed. A pause mid-sweep is stillness — not a reversal.
#[test]
fn each_frame_reports_motion_and_the_evidence_for_its_direction() {
    let mut scanner = Scanner::new(5);
    let curves = scanner.calibrated_curves();
    let mut tracker = SensorlessTracker::new(curves, grid(), vec![1, 2]);
    // 2.25 mm out in 0.15 mm steps, 8 frames held still, 1.5 mm more.
    let mut zs: Vec<f64> = (0..=15).map(|k| 40.0 + k as f64 * 0.15).collect();
    zs.extend(std::iter::repeat_n(*zs.last().unwrap(), 8));
    zs.extend((1..=10).map(|k| 42.25 + k as f64 * 0.15));
    let frames: Vec<_> = zs
        .iter()
        .enumerate()
        .map(|(k, &z)| tracker.push(&scanner.frame(z, 3000 + k as u64)))
        .collect();
    let moving: Vec<bool> = frames.iter().map(|f| f.moving).collect();
    eprintln!("moving: {moving:?}");
    eprintln!(
        "evidence: {:?}",
        frames
            .iter()
            .map(|f| (f.direction_evidence * 10.0).round() / 10.0)
            .collect::<Vec<_>>()
    );
    eprintln!(
        "elevation over the pause: {:?}",
        frames[15..=24]
            .iter()
            .map(|f| (f.elevation_mm * 1000.0).round() / 1000.0)
            .collect::<Vec<_>>()
    );
    // Moving frames say so (from the fourth: the evidence is a turn's against frames more
    // than "near" the turn — 0.175 mm, more than a step here — before it); the held frames
    // are still.
    // (A frame's evidence comes from its recent history: the first held frame still has
    // moving ones behind it, and the first frames after the hold only held ones.)
    assert!(moving[3..=15].iter().all(|&m| m), "{moving:?}");
    assert!(
        moving[17..=23].iter().filter(|&&m| m).count() <= 1,
        "{moving:?}"
    );
    let after = moving[26..].iter().filter(|&&m| m).count();
    assert!(after * 5 >= moving[26..].len() * 4, "{moving:?}");
    // The held frames stay where they are: no creep.
    let held: Vec<f64> = frames[16..=23].iter().map(|f| f.elevation_mm).collect();
    let creep = held.iter().copied().fold(f64::MIN, f64::max)
        - held.iter().copied().fold(f64::MAX, f64::min);
    // (A frame may be placed a little behind the one before, as a trembling hand is: the
    // held frames drift by about a micrometre a frame.)
    assert!(creep < 0.015, "the held frames moved {creep} mm: {held:?}");
    // The step's range: moving at 0.15 mm a frame the references reach the curves' window.
    // (Held for 8 frames it stays so: the speed is measured over references that reach back
    // to before the hold.)
    use freehand::sensorless::StepRange;
    assert!(frames[4..=15]
        .iter()
        .all(|f| f.step_range == StepRange::Within));
    // No reversal believed across the pause, and the moving frames' evidence favours forward.
    assert!(frames.iter().all(|f| f.direction == frames[1].direction));
    let evidence: Vec<f64> = frames[3..=15]
        .iter()
        .map(|f| f.direction_evidence)
        .collect();
    assert!(evidence.iter().all(|&e| e > 0.0), "{evidence:?}");
}

/// A slice of the robustness study (config/studies/sensorless.toml, docs/sensorless.md): the
/// shipped grid loads with the axes, and a few of its cells — a hand at 3 mm/s ± 30 %
/// that pauses, over tissue and speckle, straight and turning back — run through the study with
/// curves from the shipped decorrelation-steps session. The whole study is a command
/// (`freehand evaluate sensorless-study`); this says the machinery and the tracker hold on a
/// corner of it.
#[test]
fn a_slice_of_the_robustness_study() {
    use freehand::evaluate::sensorless as evaluate;
    use freehand::evaluate::study::{run_study, summarise, PhantomKind, Report, StudyGrid};
    use freehand::session_dir::SessionDir;
    use freehand::sim::{session, Scenario};
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config");
    let mut grid = StudyGrid::load(&root.join("studies/sensorless.toml")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let steps = Scenario::load(&root.join("scenarios/decorrelation-steps.toml")).unwrap();
    session::run(&steps, dir.path()).unwrap();
    let steps = evaluate::load_session(&SessionDir::new(dir.path())).unwrap();
    let curves = evaluate::calibrate_session(&steps, &PatchGrid::default()).unwrap();

    // Seeds nobody developed on (the tracker's constants were chosen on 500-595; the study's
    // figures are from 100000- and 200000-; these were first run when this slice was written).
    grid.seeds = 3;
    grid.first_seed = 910_000;
    grid.axes.speed_mm_s = vec![3.0];
    grid.axes.speed_variation = vec![0.3];
    grid.axes.pauses = vec![1];
    grid.axes.length_mm = vec![5.0];
    grid.axes.direction_changes = vec![0, 1];
    let sweeps = grid.sweeps();
    assert_eq!(sweeps.len(), 12);
    let results = run_study(&sweeps, &curves, &PatchGrid::default(), 2, &|_| {}).unwrap();
    let report = Report::new(&grid, results);
    eprint!("{}", report.table());
    let all = &report.overall;
    assert_eq!((all.sweeps, all.true_turns), (12, 6));
    // The monotonic sweeps are one part each, those that turn back two.
    assert_eq!(all.parts, 18);
    // Issue 12's goals, each asserted where the tracker meets it on these seeds:
    // no false reversal on a monotonic sweep — met;
    assert_eq!(all.false_reversals_monotonic, 0, "{all:?}");
    // every turn found within 3 frames — met here (6 of 6; and on the grids of
    // docs/sensorless.md since the sixth change). Seed 910004 turns back 0.16 mm and is held
    // for a second: the turn is found against the hold's anchor when the probe moves again,
    // which the scoring counts since a held probe goes neither on nor back (before that
    // scoring it counted as missed, 28 frames after the furthest point, with both parts'
    // lengths right).
    assert_eq!(all.missed_reversals, 0, "{all:?}");
    assert!(all.worst_length_error_percent < 15.0, "{all:?}");
    let of_phantom = |kind: PhantomKind| {
        summarise(
            report
                .sweeps
                .iter()
                .filter(|r| report.cells[r.cell].0.phantom == kind),
        )
    };
    let tissue = of_phantom(PhantomKind::Tissue);
    assert_eq!(tissue.sweeps, 6);
    // tissue length median ≤ 5 %, p90 ≤ 10 % — met (4.0 %, 6.0 %);
    assert!(tissue.median_length_error_percent <= 5.0, "{tissue:?}");
    assert!(tissue.p90_length_error_percent <= 10.0, "{tissue:?}");
    // tissue tilt median ≤ 1° — met (0.66°);
    assert!(tissue.median_tilt_error_deg <= 1.0, "{tissue:?}");
    // speckle length median ≤ 3 %, p90 ≤ 6 % — met since the contrast factor (0.7 %, 2.5 %;
    // 2.5 % / 4.9 % on the 432 unseen sweeps of docs/sensorless.md; before: 4.8 % here).
    let speckle = of_phantom(PhantomKind::Speckle);
    assert_eq!(speckle.sweeps, 6);
    assert!(speckle.median_length_error_percent <= 3.0, "{speckle:?}");
    assert!(speckle.p90_length_error_percent <= 6.0, "{speckle:?}");
    // speckle tilt median ≤ 0.3° (issue 5's goal on its one speckle session) — not met: 0.49°
    // here, 0.54–0.57° on the 432-sweep unseen grids (docs/sensorless.md). Bounded so that a
    // worse tracker fails, not asserted as met.
    assert!(speckle.median_tilt_error_deg <= 0.75, "{speckle:?}");
    assert!(all.median_tilt_error_deg < 1.0, "{all:?}");

    // Regression cases, not goals on unseen seeds (each found on a grid named below).
    let regression = |seed: u64, phantom, speed, variation, length, turns: usize| {
        let mut one = grid.clone();
        one.seeds = 1;
        one.first_seed = seed;
        one.axes.speed_mm_s = vec![speed];
        one.axes.speed_variation = vec![variation];
        one.axes.length_mm = vec![length];
        one.axes.phantom = vec![phantom];
        one.axes.direction_changes = vec![turns];
        let sweeps = one.sweeps();
        assert_eq!(sweeps.len(), 1);
        let r = run_study(&sweeps, &curves, &PatchGrid::default(), 1, &|_| {}).unwrap();
        let r = r.into_iter().next().unwrap();
        assert_eq!(r.true_turns.len(), turns, "{r:?}");
        assert_eq!((r.false_reversals, r.missed_reversals), (0, 0), "{r:?}");
        for p in &r.parts {
            assert!(p.length_error_percent.abs() < 10.0, "{r:?}");
        }
        r
    };
    // From the development grid (600000–): out 5 mm at 6 mm/s, back 0.15 mm, held 0.9 s, then
    // back 3 mm. While the ring still held the frames from before the hold, its references
    // read the floor's tremor as 0.04–0.16 mm steps, so the hold was not seen as one until
    // those frames were gone and no anchor was kept: the return was integrated forward
    // (−200 %). Held now also when the track stays put.
    let r = regression(600_164, PhantomKind::Speckle, 6.0, 0.5, 5.0, 1);
    assert!(
        r.turn_hold_ends[0] > r.true_turns[0] + 20,
        "held at the turn: {r:?}"
    );
    // From the validation grid 700000–: 5 mm at 6 mm/s without a turn, held 0.9 s mid-sweep.
    // One frame of the hold was placed 0.088 mm on (a misread pair, at 0.012 mm a frame), the
    // frames after it came back to the held place, and the retreat rule took that for a turn
    // (withdrawn a frame later: two false reversals). The step into the furthest point now
    // counts only up to twice the speed before it, plus 0.02 mm.
    regression(700_230, PhantomKind::Speckle, 6.0, 0.0, 5.0, 0);
    // From the grid 900000– (rendered after the sixth change): 25 mm at 10 mm/s ±50 %, held 1 s mid-sweep, no turn. The
    // far references (read long at the curves' top) and the near ones placed the held frames
    // 0.1 mm apart; a turn at the highest fitted better by 24.4 (two false reversals). A
    // candidate turn's track must now go on moving the other way.
    regression(900_071, PhantomKind::Tissue, 10.0, 0.5, 25.0, 0);
    // From the grid 500000–: 5 mm at 1 mm/s ±30 %, held, out 0.27 mm and back. Coming back
    // through the hold's place, the references chosen were the held frames: read "near", they
    // stalled the return 0.2 mm short, and the stalled track was taken for going on (−183 %,
    // −202 %). References now come from the current leg.
    regression(500_160, PhantomKind::Tissue, 1.0, 0.3, 5.0, 2);
}

/// The shipped study grids parse, with the sizes their headers state: the whole grid at the
/// small geometry, and the full-geometry subset whose figures docs/sensorless.md reports.
#[test]
fn shipped_study_grids_parse() {
    use freehand::evaluate::study::StudyGrid;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/studies");
    for (file, geometry, cells, sweeps) in [
        ("sensorless.toml", (32, 2600), 432, 2160),
        ("sensorless-full.toml", (127, 3818), 24, 48),
    ] {
        let grid = StudyGrid::load(&root.join(file)).unwrap();
        assert_eq!((grid.probe.vectors, grid.probe.samples), geometry, "{file}");
        assert_eq!(grid.cells().len(), cells, "{file}");
        assert_eq!(grid.sweeps().len(), sweeps, "{file}");
    }
}

/// A probe held, then moving off slower than the references can tell at first: its first
/// moving frames read "near" against every reference and are placed as if still held; once
/// later frames are far enough from them to see them, they are placed anew in hindsight (a
/// revision), and the hold stays where it was.
#[test]
fn frames_placed_unseen_at_a_start_are_placed_again_once_later_frames_see_them() {
    let mut scanner = Scanner::new(33);
    let curves = scanner.calibrated_curves();
    // Held for 6 frames, then speeding up to 0.1 mm a frame.
    let mut zs = vec![20.0; 6];
    let mut z = 20.0;
    for k in 1..=14 {
        z += 0.1 * (k as f64 / 4.0).min(1.0);
        zs.push(z);
    }
    let mut tracker = SensorlessTracker::new(curves, grid(), vec![1, 2]);
    let (mut pushed, mut last) = (Vec::new(), Vec::new());
    for (k, &z) in zs.iter().enumerate() {
        let state = tracker.push(&scanner.frame(z, 3000 + k as u64));
        pushed.push(state.elevation_mm);
        last.push(state);
        tracker.apply_revision(&mut last);
    }
    let last: Vec<f64> = last.iter().map(|s| s.elevation_mm).collect();
    assert!(last != pushed, "no frame was placed anew");
    let error = |placed: &[f64], i: usize| (placed[i] - placed[0]) - (zs[i] - zs[0]);
    for i in 1..6 {
        assert!(
            error(&last, i).abs() < 0.03,
            "held frame {i}: {}",
            error(&last, i)
        );
    }
    // The first moving frames (0.025, 0.075 and 0.15 mm from the hold).
    let worst = |placed: &[f64]| (6..9).map(|i| error(placed, i).abs()).fold(0.0, f64::max);
    eprintln!(
        "moving off: worst error of the first three moving frames {:.3} mm as pushed, {:.3} mm \
         as revised",
        worst(&pushed),
        worst(&last)
    );
    // As pushed 0.13 mm (placed at the hold); revised 0.050–0.059 mm on scanner seeds 33–36.
    assert!(worst(&last) < 0.08, "{}", worst(&last));
}

/// With a measured tilt the curves' tilt shift (`BandCurve::tilt_shift_mm`) is taken out of each
/// patch's distance before the RANSAC filter (issue 13: the rotation-decorrelation compensation
/// uses the measured tilt). Curves whose every band reads `SHIFT_MM` further per unit of the
/// pair's depth slope c move each pair's filtered offset by −c · `SHIFT_MM` against the same
/// curves without it; planted in the curves and not in the frames, so the offsets move by it
/// and by nothing else, and without the compensation they would not move at all.
#[test]
fn a_measured_tilt_takes_the_curves_tilt_shift_out_of_the_distances() {
    const SHIFT_MM: f64 = 10.0;
    const TILT_PER_FRAME_DEG: f64 = 0.3;
    let mut scanner = Scanner::new(43);
    let plain = scanner.calibrated_curves();
    let mut shifted = plain.clone();
    for band in &mut shifted.bands {
        band.tilt_shift_mm = Some(SHIFT_MM);
    }
    let measured = |k: usize| {
        UnitQuaternion::from_euler_angles((TILT_PER_FRAME_DEG * k as f64).to_radians(), 0.0, 0.0)
    };
    let mut without = SensorlessTracker::new(plain, grid(), vec![1, 2]);
    let mut with = SensorlessTracker::new(shifted, grid(), vec![1, 2]);
    let mut compared = 0;
    for k in 0..16 {
        let frame = scanner.frame(40.0 + k as f64 * 0.15, 6000 + k as u64);
        without.push_oriented(&frame, measured(k));
        with.push_oriented(&frame, measured(k));
        for a in without.references() {
            let Some(b) = with.references().iter().find(|b| b.back == a.back) else {
                continue;
            };
            if a.measured_relative.is_none() || b.measured_relative.is_none() {
                continue;
            }
            let c = (TILT_PER_FRAME_DEG * a.back as f64).to_radians().tan();
            let moved = b.offset_mm - a.offset_mm;
            // The sweep moves out, so the pair's slope has the measured tilt's sign.
            assert!(
                (moved + c * SHIFT_MM).abs() < 1e-6,
                "frame {k}, {} back: the offset moved {moved} mm, not {} mm",
                a.back,
                -c * SHIFT_MM
            );
            assert_eq!(a.outliers, b.outliers, "frame {k}, {} back", a.back);
            compared += 1;
        }
    }
    assert!(compared >= 20, "{compared} pairs compared");
}
