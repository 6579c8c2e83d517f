//! The OpenIGTLink server with the Python package pyigtl as its client (tests/python/igtl_client.py):
//! a replayed session's every frame arrives as TRANSFORM ImageToReference, TRANSFORM
//! ImageToSensorless and IMAGE Image_Reference, with valid CRC-64s; the transforms equal the
//! poses published over iceoryx2 at the same time (to float32 precision); each image is the
//! frame's B-mode as the sequence export writes it, placed by the same matrix; STATUS comes once
//! a second; a client that never reads holds up nothing.

mod common;
use common::{freehand, json_lines, run_ok, truth_calibration};
use freehand::publish::payload::from_wire;
use freehand::session_dir::SessionDir;
use nalgebra::Matrix4;
use serde_json::Value;
use std::path::Path;
use std::process::{Command, Stdio};

fn matrix(v: &Value) -> Matrix4<f64> {
    let rows: Vec<Vec<f64>> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        })
        .collect();
    Matrix4::from_fn(|i, j| rows[i][j])
}

fn wire(v: &Value, which: &str) -> nalgebra::Isometry3<f64> {
    let a = |key: &str| -> Vec<f64> {
        v[format!("{which}_{key}")]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let (t, q) = (a("translation_mm"), a("rotation_wxyz"));
    from_wire([t[0], t[1], t[2]], [q[0], q[1], q[2], q[3]])
}

#[test]
fn pyigtl_receives_every_frame_of_a_replayed_session_as_the_daemon_publishes_it() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let work = dir.path();
    let sweep = work.join("sweep");
    let steps = work.join("steps");
    for (scenario, out) in [
        ("config/scenarios/speckle-rotation.toml", &sweep),
        ("config/scenarios/decorrelation-steps.toml", &steps),
    ] {
        run_ok(
            freehand()
                .args(["sim", "run"])
                .arg(root.join(scenario))
                .arg("--out")
                .arg(out),
        );
    }
    let curves = work.join("curves.json");
    common::calibrate_curves(&steps, &curves);
    let calibration = work.join("calibration.toml");
    truth_calibration(&SessionDir::new(&sweep), &calibration, false);
    let sequence = work.join("sweep.igs.mha");
    run_ok(
        freehand()
            .arg("export")
            .arg(&sweep)
            .arg("--out")
            .arg(&sequence),
    );
    let prefix = format!("freehand-igtl-{}", std::process::id());
    let port = 20000 + std::process::id() % 20000;
    let config = work.join("freehand.toml");
    std::fs::write(
        &config,
        format!(
            "[sensor]\ncalibration = {calibration:?}\n[tracking]\ncurves = {curves:?}\n[publish]\nprefix = {prefix:?}\n[igtl]\nenabled = true\naddress = \"127.0.0.1:{port}\"\n"
        ),
    )
    .unwrap();

    let poses = freehand()
        .args(["subscribe", "pose", "--prefix", &prefix, "--seconds", "12"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let client = Command::new(common::python())
        .arg(root.join("tests/python/igtl_client.py"))
        .arg(port.to_string())
        .arg(&sequence)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let replay = run_ok(
        freehand()
            .arg("--config")
            .arg(&config)
            .arg("replay")
            .arg(&sweep)
            .args(["--realtime", "--start-in", "3"]),
    );
    let log = String::from_utf8_lossy(&replay.stderr);
    let client = client.wait_with_output().unwrap();
    assert!(
        client.status.success(),
        "igtl_client.py: {}",
        String::from_utf8_lossy(&client.stderr)
    );
    let got: Value = serde_json::from_slice(&client.stdout).unwrap();
    let poses = json_lines(&poses.wait_with_output().unwrap().stdout);
    let mut first: Vec<&Value> = poses
        .iter()
        .filter(|p| p["revision"].as_u64() == Some(0))
        .collect();
    first.sort_by_key(|p| p["acquired_ns"].as_u64().unwrap());
    let frames = SessionDir::new(&sweep)
        .read_metadata()
        .unwrap()
        .summary
        .frames;
    assert_eq!(
        first.len(),
        frames,
        "every frame's first pose over iceoryx2"
    );

    let transforms = got["transforms"]["ImageToReference"].as_array().unwrap();
    let sensorless = got["transforms"]["ImageToSensorless"].as_array().unwrap();
    let images = got["images"].as_array().unwrap();
    eprintln!(
        "pyigtl: {} TRANSFORM ImageToReference, {} ImageToSensorless, {} IMAGE, {} STATUS, {} CRC failures, header versions {}; pyigtl's client latest: {}",
        transforms.len(),
        sensorless.len(),
        images.len(),
        got["statuses"].as_array().unwrap().len(),
        got["crc_failures"],
        got["header_versions"],
        got["pyigtl_client"]
    );
    assert_eq!(got["crc_failures"], 0);
    assert_eq!(got["header_versions"], serde_json::json!([2]));
    assert_eq!(transforms.len(), frames);
    assert_eq!(sensorless.len(), frames);
    assert_eq!(images.len(), frames);
    let statuses = got["statuses"].as_array().unwrap();
    assert!(statuses.len() >= 2, "{statuses:?}");
    assert_eq!(statuses[0]["code"], 1, "{statuses:?}");
    for device in ["ImageToReference", "ImageToSensorless", "Image_Reference"] {
        assert!(
            got["pyigtl_client"].get(device).is_some(),
            "pyigtl's client: {}",
            got["pyigtl_client"]
        );
    }
    // The envelope's sampling with the default configuration, as the replay used.
    let envelope = freehand::signal::EnvelopeDetector::new(
        SessionDir::new(&sweep).read_metadata().unwrap().geometry,
        &freehand::signal::EnvelopeConfig::default(),
    )
    .unwrap()
    .output_geometry();
    assert_eq!(
        images[0]["size"],
        serde_json::json!([envelope.samples, envelope.vectors])
    );
    let image_to_probe = envelope.image_to_probe();
    let mut worst: f64 = 0.0;
    for (k, p) in first.iter().enumerate() {
        let corrected = wire(p, "corrected").to_homogeneous() * image_to_probe;
        let own = wire(p, "sensorless").to_homogeneous() * image_to_probe;
        let t = matrix(&transforms[k]);
        let s = matrix(&sensorless[k]);
        let i = matrix(&images[k]["matrix"]);
        // float32 on the wire: 1e-6 relative of the largest entry (translations of tens of mm).
        let tolerance = 1e-6 * corrected.amax().max(1.0) * 4.0;
        worst = worst.max((t - corrected).amax());
        assert!(
            (t - corrected).amax() < tolerance,
            "frame {k}: {t} vs {corrected}"
        );
        assert!((s - own).amax() < tolerance, "frame {k}: {s} vs {own}");
        // The image's header carries the same matrix (its origin from the centre).
        assert!(
            (i - t).amax() < 1e-4,
            "frame {k}: image {i} vs transform {t}"
        );
        assert_eq!(images[k]["coordinates"], "ras");
        assert!(
            images[k]["max_pixel_difference"]
                .as_i64()
                .is_some_and(|d| d <= 1),
            "frame {k}: {}",
            images[k]
        );
    }
    eprintln!("largest TRANSFORM difference from the published pose: {worst:.2e}");
    // The client that never read held up no other (every frame reached the raw client above);
    // what it lost, if its socket's buffers filled, is counted in the log (the bounded queue
    // itself: the unit test in src/daemon/igtl_server.rs).
    let clients: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("OpenIGTLink client closed"))
        .collect();
    eprintln!("{}", clients.join("\n"));
    assert_eq!(clients.len(), 3, "{log}");
    assert!(
        log.contains("images_skipped=0 poses_skipped=0 images_unpaired=0 poses_without_image=0"),
        "{log}"
    );
}
