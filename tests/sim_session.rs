//! Simulated sessions: shipped scenarios parse, the same seed gives the same bytes, and the
//! sensor streams reproduce the configured noise, latency and calibration.

use freehand::capture::rf::{RfReader, RfRecord};
use freehand::capture::serial;
use freehand::capture::tracker;
use freehand::digitiser::RfFrame;
use freehand::sim::session::{self, SESSION_T0_NS};
use freehand::sim::Scenario;
use freehand::xbus::Event;
use nalgebra::{UnitQuaternion, Vector3};
use std::path::Path;

fn tiny(text: &str) -> Scenario {
    let mut s = Scenario::parse(text, Path::new("test.toml")).unwrap();
    s.probe.vectors = 12;
    s.probe.samples = 900;
    s
}

const WOBBLE: &str = r#"
name = "wobble"
seed = 9
[phantom]
density_per_mm3 = 40
[trajectory]
kind = "wobble"
duration_s = 4.0
amplitude_deg = [15.0, 12.0, 20.0]
amplitude_mm = [1.0, 1.0, 1.0]
frequency_hz = 0.3
"#;

/// The scenario files of `dir` (under the crate's root), by file name.
fn scenario_files(dir: &str) -> Vec<std::path::PathBuf> {
    let mut files: Vec<_> = std::fs::read_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join(dir))
        .unwrap()
        .map(|entry| entry.unwrap().path())
        .filter(|path| path.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.sort();
    files
}

#[test]
fn shipped_scenarios_parse() {
    for dir in ["config/scenarios", "config/scenarios/full"] {
        let files = scenario_files(dir);
        for path in &files {
            let s = Scenario::load(path).unwrap_or_else(|e| panic!("{e}"));
            assert!(s.frames() >= 30, "{}", path.display());
        }
        assert_eq!(files.len(), 9, "{dir}");
    }
    let e = Scenario::parse(
        "name = \"x\"\nseed = 1\n[phantom]\n[trajectory]\nkind = \"spin\"\n",
        Path::new("bad.toml"),
    )
    .unwrap_err();
    assert!(
        e.to_string()
            .starts_with("bad.toml: key `trajectory.kind`: unknown variant `spin`"),
        "{e}"
    );
}

/// `config/scenarios/full/paper/` is the paper's data sets at the cart's geometry
/// (docs/drift-correction.md, "At the cart's full geometry"): each file the small one with only
/// the probe's size and the name changed, so a change to one set reaches the other.
#[test]
fn the_full_geometry_paper_sets_are_the_small_ones_at_the_carts_size() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/scenarios");
    let names: Vec<_> = scenario_files("config/scenarios/paper")
        .iter()
        .map(|path| path.file_name().unwrap().to_owned())
        .collect();
    assert_eq!(names.len(), 12);
    assert_eq!(
        scenario_files("config/scenarios/full/paper").len(),
        names.len(),
        "one full-geometry file for each small one"
    );
    for name in names {
        let small = Scenario::load(&root.join("paper").join(&name)).unwrap();
        let full_path = root.join("full/paper").join(&name);
        let full = Scenario::load(&full_path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            (full.probe.vectors, full.probe.samples),
            (127, 3818),
            "{full_path:?}"
        );
        assert_eq!(full.name, format!("{}-full", small.name));
        let mut as_full = small.clone();
        as_full.name.clone_from(&full.name);
        as_full.probe.vectors = full.probe.vectors;
        as_full.probe.samples = full.probe.samples;
        assert_eq!(
            as_full, full,
            "{full_path:?} differs from its small scenario"
        );
    }
}

#[test]
fn same_seed_same_bytes() {
    let mut s = tiny(WOBBLE);
    s.trajectory = freehand::sim::trajectory::TrajectorySpec::Periodic {
        duration_s: 0.5,
        frequency_hz: 1.0,
        axial_mm: 1.0,
        tilt_deg: 2.0,
    };
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    session::run(&s, &a).unwrap();
    session::run(&s, &b).unwrap();
    let files = [
        "rf.cap",
        "sensor.cap",
        "tracker.cap",
        "session.json",
        "truth/frames.csv",
        "truth/sensor.csv",
        "truth/tracker.csv",
    ];
    for f in files {
        assert!(
            std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(),
            "{f} differs"
        );
    }
    // The bytes themselves against a digest kept in the repository: a change in what the
    // simulator writes for this seed (physics, noise, file layout) shows here, not only a change
    // between two runs. When the change is meant, FREEHAND_UPDATE_DIGEST=1 rewrites the file.
    let digest: String = files
        .iter()
        .map(|f| {
            let crc = crc32fast::hash(&std::fs::read(a.join(f)).unwrap());
            format!("{crc:08x}  {f}\n")
        })
        .collect();
    let stored = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/same-seed-session.crc32");
    if std::env::var_os("FREEHAND_UPDATE_DIGEST").is_some() {
        std::fs::write(&stored, &digest).unwrap();
    }
    let expected = std::fs::read_to_string(&stored).unwrap_or_default();
    assert_eq!(
        digest,
        expected,
        "the simulator's output for this seed is not what {} holds: if the change is meant, \
         rerun with FREEHAND_UPDATE_DIGEST=1 and commit the file",
        stored.display()
    );
    s.seed += 1;
    let c = dir.path().join("c");
    session::run(&s, &c).unwrap();
    assert!(std::fs::read(a.join("rf.cap")).unwrap() != std::fs::read(c.join("rf.cap")).unwrap());
    // The RF capture holds every frame with its truth time.
    let mut reader = RfReader::open(&a.join("rf.cap")).unwrap();
    let mut frame = RfFrame::new(*reader.geometry());
    let mut n = 0;
    while let Some(r) = reader.next(&mut frame) {
        assert_eq!(r.unwrap(), RfRecord::Frame);
        assert_eq!(frame.frame_number, n);
        n += 1;
    }
    assert_eq!(n as usize, s.frames());
}

#[test]
fn sensor_streams_reproduce_noise_latency_and_calibration() {
    let s = tiny(WOBBLE);
    let dir = tempfile::tempdir().unwrap();
    let summary = session::run(&s, dir.path()).unwrap();
    assert!(summary.sensor_samples > 390, "{summary:?}");

    // The MT9-B: replay the recorded serial stream through the driver's session.
    let mut samples = Vec::new();
    serial::replay(
        &dir.path().join("sensor.cap"),
        false,
        |e| {
            if let Event::Sample(x) = e {
                samples.push(x)
            }
        },
        |d| panic!("{d}"),
    )
    .unwrap();
    assert!(samples.len() > 380, "{}", samples.len());
    // Stamps: each replayed sample's estimated acquisition time against the time the simulator
    // took it (truth/sensor.csv, by counter; one connection here), after the clock model's first
    // second. docs/simulator.md: within 0.1 ms — the link's 0.1 ms steps — (measured: worst
    // 0.058 ms, mean +0.021 ms, sd 0.010 ms; before the clock model fitted the device's drift
    // from the first second, mean −0.79 ms, sd 0.28 ms, worst 1.28 ms).
    let truth: std::collections::HashMap<u64, u64> =
        freehand::session_dir::SessionDir::new(dir.path())
            .read_truth_sensor()
            .unwrap()
            .into_iter()
            .map(|t| (t.counter, t.acquired_ns))
            .collect();
    let mut stamp_errors_ms: Vec<f64> = samples
        .iter()
        .filter(|x| x.epoch == 1)
        .filter_map(|x| {
            let t = *truth.get(&x.time.counter)?;
            (t >= SESSION_T0_NS + 1_000_000_000)
                .then(|| (x.time.acquired.as_nanos() as f64 - t as f64) / 1e6)
        })
        .collect();
    assert!(
        stamp_errors_ms.len() > 250,
        "{} samples matched",
        stamp_errors_ms.len()
    );
    stamp_errors_ms.sort_by(|a, b| a.abs().total_cmp(&b.abs()));
    let median = stamp_errors_ms[stamp_errors_ms.len() / 2].abs();
    let worst = stamp_errors_ms.last().unwrap().abs();
    let mean = stamp_errors_ms.iter().sum::<f64>() / stamp_errors_ms.len() as f64;
    let sd = (stamp_errors_ms
        .iter()
        .map(|e| (e - mean).powi(2))
        .sum::<f64>()
        / stamp_errors_ms.len() as f64)
        .sqrt();
    eprintln!("replayed stamps: median |error| {median:.4} ms, worst {worst:.4} ms, mean {mean:+.4} ms, sd {sd:.4} ms");
    assert!(
        worst <= 0.1 && mean.abs() <= 0.05 && sd <= 0.05,
        "stamp errors: mean {mean} ms, sd {sd} ms, worst {worst} ms"
    );
    let o = s.sensor.global_from_phantom();
    let r_sb = s.sensor.r_sb();
    let t_of = |ns: u64| (ns as f64 - SESSION_T0_NS as f64) * 1e-9;
    let inside: Vec<_> = samples
        .iter()
        .filter(|x| (0.1..3.9).contains(&t_of(x.time.acquired.as_nanos())))
        .collect();
    // Latency: the lag at which the sensor's B-scan orientation R_GS·R_SB best matches O·R(t − L).
    let mismatch = |lag_ms: f64| {
        inside
            .iter()
            .map(|x| {
                let t = t_of(x.time.acquired.as_nanos()) - lag_ms * 1e-3;
                (x.q_gs * r_sb).angle_to(&(o * s.pose(t).rotation)).powi(2)
            })
            .sum::<f64>()
    };
    let best = (0..=40)
        .map(|l| l as f64)
        .min_by(|a, b| mismatch(*a).total_cmp(&mismatch(*b)))
        .unwrap();
    assert!(
        (best - s.sensor.latency_ms).abs() <= 3.0,
        "latency {best} ms, configured {} ms",
        s.sensor.latency_ms
    );
    // Noise: sample to sample, the error about the truth at that lag changes by the configured
    // white noise (√2 · √3 · σ RMS; the orientation-dependent part and the heading walk move
    // little in 10 ms); about the truth it is that and the orientation-dependent error
    // (√(3σ² + tilt² + heading²) over all orientations; the wobble visits a few of them, so
    // within a factor of 3).
    let errors: Vec<Vector3<f64>> = inside
        .iter()
        .map(|x| {
            let t = t_of(x.time.acquired.as_nanos()) - best * 1e-3;
            ((o * s.pose(t).rotation).inverse() * (x.q_gs * r_sb)).scaled_axis()
        })
        .collect();
    let rms = |v: &mut dyn Iterator<Item = f64>| {
        let (sum, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
        (sum / n as f64).sqrt().to_degrees()
    };
    let step = rms(&mut errors.windows(2).map(|w| (w[1] - w[0]).norm())) / 2f64.sqrt();
    let expected = s.sensor.noise_deg * 3f64.sqrt();
    assert!(
        (step - expected).abs() < 0.25 * expected,
        "sample-to-sample error change {step:.3}° / √2, configured noise {expected:.3}°"
    );
    let about_truth = rms(&mut errors.iter().map(|e| e.norm()));
    eprintln!(
        "MT9-B error: sample to sample {step:.3}° / √2, about the truth {about_truth:.3}° RMS"
    );
    let [tilt, heading] = s.sensor.static_accuracy_deg;
    let expected = (3.0 * s.sensor.noise_deg.powi(2) + tilt * tilt + heading * heading).sqrt();
    assert!(
        (expected / 3.0..3.0 * expected).contains(&about_truth),
        "orientation error RMS {about_truth:.3}°, configured {expected:.3}°"
    );
    // Calibration: the mean of R_GS⁻¹ · O · R(t − L) recovers R_SB, up to the mean of the
    // orientation-dependent error over the orientations visited (a few tenths of a degree).
    let mut sum = nalgebra::Vector4::zeros();
    for x in &inside {
        let t = t_of(x.time.acquired.as_nanos()) - best * 1e-3;
        let est = x.q_gs.inverse() * o * s.pose(t).rotation;
        let q = est.into_inner().coords;
        sum += if q.dot(&r_sb.into_inner().coords) < 0.0 {
            -q
        } else {
            q
        };
    }
    let mean = UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(sum));
    let off = mean.angle_to(&r_sb).to_degrees();
    let allowed = 0.2 + 2.0 * tilt.hypot(heading);
    assert!(
        off < allowed,
        "calibration recovered within {off:.3}° (allowed {allowed:.2}°)"
    );

    // The tracker: its error (reported − truth at the configured latency) is the volumetric part,
    // nearly constant over a session a few millimetres wide, plus the jitter, new each sample.
    let (poses, damaged) = tracker::read_all(&dir.path().join("tracker.cap")).unwrap();
    assert!(damaged.is_empty());
    let latency = s.tracker.latency_ms * 1e-3;
    let errors: Vec<(Vector3<f64>, Vector3<f64>)> = poses
        .iter()
        .map(|p| {
            let truth = s.pose(t_of(p.at.as_nanos()) - latency);
            (
                p.pose.translation.vector - truth.translation.vector,
                (p.pose.rotation * truth.rotation.inverse()).scaled_axis(),
            )
        })
        .collect();
    let n = errors.len() as f64;
    let bias_mm = errors.iter().map(|e| e.0).sum::<Vector3<f64>>() / n;
    let bias_rad = errors.iter().map(|e| e.1).sum::<Vector3<f64>>() / n;
    let rms = |v: &mut dyn Iterator<Item = Vector3<f64>>| {
        let (sq, k) = v.fold((0.0, 0.0), |(sq, k), x| (sq + x.norm_squared(), k + 1.0));
        (sq / k).sqrt()
    };
    let jitter_mm = rms(&mut errors.iter().map(|e| e.0 - bias_mm));
    let jitter_deg = rms(&mut errors.iter().map(|e| e.1 - bias_rad)).to_degrees();
    // Sample to sample the error changes by the jitter alone (√2 of it: two draws).
    let step_mm = rms(&mut errors.windows(2).map(|w| w[1].0 - w[0].0)) / 2f64.sqrt();
    eprintln!(
        "tracker: bias {:.3} mm {:.3}°, jitter {jitter_mm:.4} mm {jitter_deg:.4}°, \
         sample to sample {step_mm:.4} mm",
        bias_mm.norm(),
        bias_rad.norm().to_degrees()
    );
    for (what, got, configured) in [
        ("position jitter", jitter_mm, s.tracker.jitter_mm),
        ("rotation jitter", jitter_deg, s.tracker.jitter_deg),
        ("sample-to-sample change", step_mm, s.tracker.jitter_mm),
    ] {
        assert!(
            (got - configured).abs() < 0.15 * configured,
            "tracker {what} {got:.4}, configured {configured}"
        );
    }
    // The volumetric part is there (a draw of RMS 0.25 mm: not zero, not far beyond it).
    assert!(
        (0.01..3.0 * s.tracker.position_rms_mm).contains(&bias_mm.norm()),
        "tracker bias {:.3} mm",
        bias_mm.norm()
    );
}

/// The tracker streams from before the first frame to past the last, as the MT9-B does and a
/// real cart's sensors do, so the first and last frames have samples on both sides (the drift
/// evaluation fits a parabola through ± 1.5 frame intervals of them): until 2026-12-24 it started
/// at the first frame, and frame 0's pose came from one side alone.
#[test]
fn the_tracker_streams_before_the_first_frame_and_past_the_last() {
    let s = tiny(WOBBLE);
    let dir = tempfile::tempdir().unwrap();
    session::run(&s, dir.path()).unwrap();
    let dir = freehand::session_dir::SessionDir::new(dir.path());
    let frames = dir.read_truth_frames().unwrap();
    let samples = dir.read_truth_tracker().unwrap();
    let seconds = |ns: u64| ns as f64 * 1e-9;
    let first_frame = seconds(frames[0].acquired_ns);
    let last_frame = seconds(frames.last().unwrap().acquired_ns);
    let first = seconds(samples[0].true_ns);
    let last = seconds(samples.last().unwrap().true_ns);
    assert!(
        first <= first_frame - 0.5 && last >= last_frame + 0.2,
        "tracker from {:.3} s to {:.3} s of the frames' {first_frame:.3}–{last_frame:.3} s",
        first,
        last
    );
    // Evenly, at its rate, with no gap where the frames begin.
    let period = 1.0 / s.tracker.rate_hz;
    for w in samples.windows(2) {
        let step = seconds(w[1].true_ns) - seconds(w[0].true_ns);
        assert!((step - period).abs() < 1e-6, "a step of {step} s");
    }
}
