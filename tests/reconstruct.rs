//! `freehand reconstruct` and `freehand evaluate reconstruction`: a session's volume equals the
//! volume of its exported sequence (transforms stored, composed over the file's graph, or the
//! probe calibration given as PLUS keeps it); SimpleITK and pynrrd open the volume with the
//! origin, spacing and direction of the frames' box; drift-corrected volumes are closer to the
//! truth's than the images' alone; refusals name what is wrong.

mod common;

use common::{freehand, run_err, run_ok};
use freehand::capture::sequence::Sequence;
use std::path::{Path, PathBuf};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn render(scenario: &str, out: &Path) {
    run_ok(
        freehand()
            .args(["sim", "run"])
            .arg(root().join(format!("config/scenarios/{scenario}.toml")))
            .arg("--out")
            .arg(out),
    );
}

/// Reconstructs `input` into `out` with nearest-voxel interpolation and latest compounding
/// (every voxel the last frame reached holds its pixels' mean there), plus `extra` arguments.
fn reconstruct(input: &Path, out: &Path, extra: &[&str]) -> serde_json::Value {
    let o = run_ok(
        freehand()
            .arg("reconstruct")
            .arg(input)
            .arg("--out")
            .arg(out)
            .args([
                "--interpolation",
                "nearest",
                "--compounding",
                "latest",
                "--json",
            ])
            .args(extra),
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn a_session_and_its_sequence_files_make_the_same_volume_and_simpleitk_places_it() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| -> PathBuf { dir.path().join(name) };
    let session = p("sweep");
    render("speckle-rotation", &session);

    let from_session = reconstruct(&session, &p("session.mha"), &["--method", "truth"]);
    assert_eq!(from_session["placed_by"], "truth");
    let s = &from_session["summary"];
    assert_eq!(s["pixels_outside"], 0, "{from_session}");
    assert!(s["frames"].as_u64().unwrap() > 10, "{from_session}");

    // The export without --poses holds ImageToProbe and ProbeToReference: ImageToReference is
    // composed; with --poses truth it is stored.
    run_ok(
        freehand()
            .arg("export")
            .arg(&session)
            .arg("--out")
            .arg(p("composed.igs.mha")),
    );
    run_ok(
        freehand()
            .arg("export")
            .arg(&session)
            .arg("--out")
            .arg(p("stored.igs.mha"))
            .args(["--poses", "truth"]),
    );
    // As PLUS records: no ImageToProbe in the file, the probe calibration in the configuration.
    let mut seq = Sequence::read(&p("composed.igs.mha")).unwrap();
    let image_to_probe = seq.frames[0]
        .get("ImageToProbeTransform")
        .unwrap()
        .to_string();
    for f in &mut seq.frames {
        f.fields.retain(|k, _| !k.starts_with("ImageToProbe"));
    }
    seq.write(&p("plus.igs.mha"), false).unwrap();

    let expected = std::fs::read(p("session.mha")).unwrap();
    for (input, extra) in [
        ("composed.igs.mha", vec![]),
        ("stored.igs.mha", vec![]),
        (
            "plus.igs.mha",
            vec!["--image-to-probe", image_to_probe.as_str()],
        ),
    ] {
        let out = p(&format!("{input}.mha"));
        let v = reconstruct(&p(input), &out, &extra);
        assert_eq!(v["dims"], from_session["dims"], "{input}: {v}");
        assert_eq!(v["frames_left_out"], 0, "{input}: {v}");
        assert!(
            std::fs::read(&out).unwrap() == expected,
            "{input}: a different volume from the session's"
        );
    }
    // Without the probe calibration the PLUS-style file cannot place its pixels.
    let e = run_err(
        freehand()
            .arg("reconstruct")
            .arg(p("plus.igs.mha"))
            .arg("--out")
            .arg(p("x.mha")),
    );
    assert!(e.contains("ImageToReference"), "{e}");

    // SimpleITK and pynrrd: the box of the frames (computed in Python from the sequence's own
    // transforms), and the last frame's pixels in their voxels.
    reconstruct(&p("stored.igs.mha"), &p("volume.nrrd"), &[]);
    common::run_python(
        "read_volume.py",
        &[
            p("stored.igs.mha").as_os_str(),
            p("stored.igs.mha.mha").as_os_str(),
            p("volume.nrrd").as_os_str(),
            "0.2".as_ref(),
        ],
    );

    // Hole filling only adds voxels; a clip rectangle shrinks the box.
    let filled = reconstruct(
        &session,
        &p("filled.mha"),
        &["--method", "truth", "--fill-holes"],
    );
    assert_eq!(filled["dims"], from_session["dims"]);
    assert_eq!(
        filled["summary"]["voxels_reached"],
        from_session["summary"]["voxels_reached"]
    );
    let clipped = reconstruct(
        &session,
        &p("clipped.mha"),
        &["--method", "truth", "--clip", "2", "10", "20", "40"],
    );
    let (d, c) = (&from_session["dims"], &clipped["dims"]);
    assert!((0..3).all(|a| c[a].as_u64() <= d[a].as_u64()), "{c} vs {d}");
    assert_eq!(
        clipped["summary"]["pixels_pasted"].as_u64().unwrap(),
        s["frames"].as_u64().unwrap() * 20 * 40
    );

    // Refusals name the input, the option and what was expected.
    let refusals: [(Vec<&str>, PathBuf, &str); 6] = [
        (vec![], session.clone(), "--method"),
        (
            vec!["--method", "truth"],
            p("stored.igs.mha"),
            "not --method truth",
        ),
        (
            vec!["--image-to-probe", "1 0 0"],
            p("plus.igs.mha"),
            "expected 16 finite numbers",
        ),
        (vec!["--method", "magic"], session.clone(), "--method magic"),
        (
            vec!["--method", "truth", "--clip", "0", "0", "9999", "1"],
            session.clone(),
            "clip rectangle",
        ),
        (
            vec!["--method", "truth", "--spacing", "0"],
            session.clone(),
            "spacing 0",
        ),
    ];
    for (args, input, says) in refusals {
        let e = run_err(
            freehand()
                .arg("reconstruct")
                .arg(&input)
                .arg("--out")
                .arg(p("refused.mha"))
                .args(&args),
        );
        assert!(e.contains(says), "{args:?}: {e}");
    }
    let e = run_err(
        freehand()
            .arg("reconstruct")
            .arg(&session)
            .args(["--method", "truth", "--out"])
            .arg(p("volume.png")),
    );
    assert!(
        e.contains("volume.png") && e.contains(".mha or .nrrd"),
        "{e}"
    );
}

#[test]
fn drift_corrected_volumes_are_closer_to_the_truth_than_the_images_alone() {
    let dir = tempfile::tempdir().unwrap();
    let (steps, curves) = (dir.path().join("steps"), dir.path().join("curves.json"));
    render("decorrelation-steps", &steps);
    common::calibrate_curves(&steps, &curves);
    let sweeps: Vec<PathBuf> = ["linear-sweep-tissue", "direction-change-tissue"]
        .iter()
        .map(|s| {
            let out = dir.path().join(s);
            render(s, &out);
            out
        })
        .collect();
    let out = run_ok(
        freehand()
            .args(["evaluate", "reconstruction"])
            .args(&sweeps)
            .args(["--true-calibration", "--json", "--curves"])
            .arg(&curves)
            .arg("--volumes")
            .arg(dir.path().join("volumes")),
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // The volumes compared, on the truth's grid: the same header (size, origin, spacing).
    for sweep in &sweeps {
        let d = dir.path().join("volumes").join(sweep.file_name().unwrap());
        let header = |m: &str| {
            let bytes = std::fs::read(d.join(format!("{m}.mha"))).unwrap();
            let end = bytes.windows(6).position(|w| w == b"LOCAL\n").unwrap();
            (
                String::from_utf8_lossy(&bytes[..end]).into_owned(),
                bytes.len(),
            )
        };
        let truth = header("truth");
        for m in ["sensorless", "orientation_filtered", "six_dof"] {
            assert_eq!(header(m), truth, "{}: {m}", d.display());
        }
    }
    // The reslices (Figure 7): depth down, elevation across, as big as the truth's grid.
    for session in v["sessions"].as_array().unwrap() {
        let name = Path::new(session["session"].as_str().unwrap())
            .file_name()
            .unwrap();
        let file = dir
            .path()
            .join("volumes")
            .join(name)
            .join("truth-reslice.png");
        let decoder = png::Decoder::new(std::fs::File::open(&file).unwrap());
        let info = decoder.read_info().unwrap().info().clone();
        let dims = &session["dims"];
        assert_eq!(
            (info.width as u64, info.height as u64),
            (dims[2].as_u64().unwrap(), dims[1].as_u64().unwrap()),
            "{}",
            file.display()
        );
        // Figure 7 composed: the truth's reslice and each method's, side by side, 4 white
        // columns apart; its first panel is the truth's.
        let (w, h, truth) = common::read_grey_png(&file);
        let (fw, fh, figure) = common::read_grey_png(&file.with_file_name("figure7.png"));
        let panels = 1 + session["methods"].as_array().unwrap().len();
        assert_eq!((fw, fh), (panels * w + (panels - 1) * 4, h));
        for y in 0..h {
            assert_eq!(&figure[y * fw..y * fw + w], &truth[y * w..(y + 1) * w]);
            assert!(figure[y * fw + w..y * fw + w + 4].iter().all(|&p| p == 255));
        }
    }
    for session in v["sessions"].as_array().unwrap() {
        let ncc = |method: &str| {
            session["methods"]
                .as_array()
                .unwrap()
                .iter()
                .find(|m| m["method"] == method)
                .and_then(|m| m["ncc"].as_f64())
                .unwrap_or_else(|| panic!("{method}: {session}"))
        };
        let images = ncc("sensorless");
        // The MT9-B's corrections, batch and as the daemon publishes them, bring the volume
        // closer to the truth's than the images' own (measured 2026-12-18, fourth change:
        // 0.920 / 0.915 against 0.903, 0.974 / 0.969 against 0.963; the images' own got closer
        // — 0.835 and 0.952 before — and the corrections no longer take out a third of the
        // rest, as they did then). (The 6-DOF fit is not closer on the direction change:
        // docs/reconstruction.md.)
        for corrected in ["orientation_filtered", "orientation_incremental"] {
            assert!(
                ncc(corrected) > images + 0.005,
                "{corrected} {} against sensorless {images}: {session}",
                ncc(corrected)
            );
        }
        assert!(
            session["methods"][0]["shared_voxels"].as_u64().unwrap()
                > session["truth_voxels"].as_u64().unwrap() / 2,
            "{session}"
        );
    }
}
