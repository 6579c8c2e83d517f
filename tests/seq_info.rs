//! `freehand seq info` on every sequence file kind the project writes, and on files written by
//! the programs the cart's users have (SimpleITK, pynrrd); header mutations never panic the
//! reader.

mod common;

use common::{freehand, run_ok};
use std::path::Path;

fn info(file: &Path) -> serde_json::Value {
    let out = run_ok(freehand().args(["seq", "info", "--json"]).arg(file));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn every_kind_the_project_writes_reads_back_the_same() {
    let dir = tempfile::tempdir().unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let session = dir.path().join("steps");
    run_ok(
        freehand()
            .args(["sim", "run"])
            .arg(root.join("config/scenarios/decorrelation-steps.toml"))
            .arg("--out")
            .arg(&session),
    );
    let mut seen = Vec::new();
    for (name, compress) in [
        ("v.igs.mha", false),
        ("vz.igs.mha", true),
        ("v.mhd", false),
        ("vz.mhd", true),
        ("v.seq.nrrd", false),
        ("vz.igs.nrrd", true),
    ] {
        let out = dir.path().join(name);
        let mut cmd = freehand();
        cmd.arg("export")
            .arg(&session)
            .arg("--out")
            .arg(&out)
            .arg("--tracker-out")
            .arg(dir.path().join(format!("tracker-{name}")));
        if compress {
            cmd.arg("--compress");
        }
        run_ok(&mut cmd);
        let mut v = info(&out);
        assert_eq!(v["frames"], 121, "{name}: {v}");
        assert_eq!(v["dim_size"][2], 121, "{name}: {v}");
        assert_eq!(v["element_type"], "MET_UCHAR", "{name}: {v}");
        assert_eq!(v["orientation"], "MF", "{name}: {v}");
        assert!(
            (v["mean_rate_hz"].as_f64().unwrap() - 30.0).abs() < 0.5,
            "{name}: {v}"
        );
        assert_eq!(
            v["transforms"]["ProbeToReference"]["ok"], 121,
            "{name}: {v}"
        );
        for field in ["Timestamp", "ImageStatus"] {
            assert!(
                v["fields"].as_array().unwrap().iter().any(|f| f == field),
                "{name}: {v}"
            );
        }
        let tracker = info(&dir.path().join(format!("tracker-{name}")));
        assert_eq!(tracker["dim_size"][0], 0, "tracker-only: {tracker}");
        assert!(
            tracker["transforms"]["ProbeToTracker"]["ok"]
                .as_u64()
                .unwrap()
                > 121
        );
        v["file"] = serde_json::Value::Null;
        seen.push((name, v));
    }
    // The same summary from every kind (spacing aside: NRRD keeps it as direction vectors).
    for (name, v) in &seen[1..] {
        let (mut a, mut b) = (seen[0].1.clone(), v.clone());
        a["spacing"] = serde_json::Value::Null;
        b["spacing"] = serde_json::Value::Null;
        assert_eq!(a, b, "{name} differs from {}", seen[0].0);
    }
}

#[test]
fn files_written_by_simpleitk_and_pynrrd_are_read() {
    let dir = tempfile::tempdir().unwrap();
    let written = common::run_python("write_sequences.py", &[dir.path().as_os_str()]);
    // The colour video is held as its luma (BT.601): pixel i of the stack is i mod 251 in red,
    // half that in green, 255 minus it in blue.
    for name in ["sitk-rgb.mha", "pynrrd-rgb.nrrd"] {
        let rgb = freehand::capture::sequence::Sequence::read(&dir.path().join(name)).unwrap();
        for (i, &p) in rgb.pixels.iter().enumerate().take(600) {
            let v = (i % 251) as f64;
            let luma = (0.299 * v + 0.587 * (v / 2.0).floor() + 0.114 * (255.0 - v)).round();
            assert_eq!(p as f64, luma, "{name}: pixel {i}");
        }
    }
    for name in written.lines() {
        let v = info(&dir.path().join(name));
        assert_eq!(v["frames"], 5, "{name}: {v}");
        assert_eq!(v["dim_size"], serde_json::json!([12, 20, 5]), "{name}: {v}");
        let element = if name.contains("16") {
            "MET_USHORT"
        } else {
            "MET_UCHAR"
        };
        assert_eq!(v["element_type"], element, "{name}: {v}");
        if name.starts_with("sitk") {
            let s = v["spacing"].as_array().unwrap();
            assert!((s[0].as_f64().unwrap() - 0.3).abs() < 1e-9, "{name}: {v}");
            assert!((s[1].as_f64().unwrap() - 0.1).abs() < 1e-9, "{name}: {v}");
        }
        assert!(
            v["transforms"].as_object().unwrap().is_empty(),
            "{name}: {v}"
        );
        assert!(v["time_span_s"].is_null(), "{name}: {v}");
    }
}

#[test]
fn a_corrected_sweep_exported_opens_in_simpleitk_and_pynrrd() {
    let dir = tempfile::tempdir().unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let (steps, sweep) = (dir.path().join("steps"), dir.path().join("sweep"));
    for (scenario, out) in [
        ("decorrelation-steps", &steps),
        ("speckle-rotation", &sweep),
    ] {
        run_ok(
            freehand()
                .args(["sim", "run"])
                .arg(root.join(format!("config/scenarios/{scenario}.toml")))
                .arg("--out")
                .arg(out),
        );
    }
    let curves = dir.path().join("curves.json");
    common::calibrate_curves(&steps, &curves);
    let (mha, nrrd) = (dir.path().join("c.igs.mha"), dir.path().join("c.seq.nrrd"));
    for out in [&mha, &nrrd] {
        run_ok(
            freehand()
                .arg("export")
                .arg(&sweep)
                .arg("--out")
                .arg(out)
                .args(["--poses", "orientation", "--true-calibration", "--curves"])
                .arg(&curves),
        );
    }
    // What freehand says it wrote: each frame's ImageToReference, a rigid pose times the
    // pixel scaling (its columns as long as the spacing).
    let seq = freehand::capture::sequence::Sequence::read(&mha).unwrap();
    let g = seq.image.clone().unwrap();
    let mut matrices = Vec::new();
    for k in 0..seq.frames.len() {
        let m = seq.transform(k, "ImageToReference").unwrap().unwrap();
        let r = m.fixed_view::<3, 3>(0, 0);
        assert!(
            (r.column(0).norm() - g.spacing[0]).abs() < 1e-9,
            "frame {k}: {m}"
        );
        assert!(
            (r.column(1).norm() - g.spacing[1]).abs() < 1e-9,
            "frame {k}: {m}"
        );
        assert!(r.column(0).dot(&r.column(1)).abs() < 1e-9, "frame {k}: {m}");
        matrices.push(m.transpose().iter().copied().collect::<Vec<f64>>());
    }
    let expected = dir.path().join("expected.json");
    std::fs::write(
        &expected,
        serde_json::json!({
            "dim_size": [g.width, g.height, seq.frames.len()],
            "spacing": g.spacing,
            "method": "orientation",
            "image_to_reference": matrices,
        })
        .to_string(),
    )
    .unwrap();
    common::run_python(
        "read_corrected.py",
        &[mha.as_os_str(), nrrd.as_os_str(), expected.as_os_str()],
    );
}
