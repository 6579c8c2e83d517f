//! Helpers shared by the tests that run the `freehand` binary.

#![allow(dead_code)]

use std::process::{Command, Output};

/// The `freehand` binary built for this test run.
pub fn freehand() -> Command {
    Command::new(env!("CARGO_BIN_EXE_freehand"))
}

/// Runs a `freehand` command to completion; fails the test (with its stderr) if it fails.
pub fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Runs a `freehand` command that must fail; returns its stderr.
pub fn run_err(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    assert!(!out.status.success(), "expected a failure");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// One JSON value per line (NDJSON output).
pub fn json_lines(stdout: &[u8]) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// The Python of the virtual environment that `.ci/run` makes (`.venv`, with
/// python/requirements.txt), made here the same way when it is missing.
pub fn python() -> std::path::PathBuf {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let venv = root.join(".venv");
    let python = venv.join("bin/python");
    static MADE: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one_at_a_time = MADE.lock().unwrap();
    let ready = |p: &std::path::Path| {
        Command::new(p)
            .args(["-c", "import iceoryx2, SimpleITK, nrrd"])
            .output()
            .is_ok_and(|o| o.status.success())
    };
    if !ready(&python) {
        let ok = Command::new("python3")
            .args(["-m", "venv"])
            .arg(&venv)
            .status()
            .is_ok_and(|s| s.success())
            && Command::new(&python)
                .args(["-m", "pip", "install", "-q", "-r"])
                .arg(root.join("python/requirements.txt"))
                .status()
                .is_ok_and(|s| s.success());
        assert!(
            ok && ready(&python),
            "could not make the Python environment {} (python3 -m venv .venv && .venv/bin/pip install -r python/requirements.txt)",
            venv.display()
        );
    }
    python
}

/// A calibration file with a simulated session's true R_SB and sensor offset (and the tracker's,
/// when `tracker`): for tests of what comes after calibration (the calibration commands are tested
/// in tests/calibration_cli.rs; the demo runs them).
pub fn truth_calibration(
    session: &freehand::session_dir::SessionDir,
    out: &std::path::Path,
    tracker: bool,
) {
    use freehand::calibrate::file::{CalibrationFile, SpatialSection, TemporalSection};
    let truth = session.read_metadata().unwrap().truth;
    CalibrationFile {
        spatial: Some(SpatialSection {
            r_sb: truth.r_sb,
            tilt_yaw_roll_deg: [0.0; 3],
            sd_tilt_yaw_roll_deg: [0.0; 3],
            residual_rms_deg: 0.0,
            condition: 1.0,
            images_used: 0,
            images_rejected: 0,
        }),
        temporal: Some(TemporalSection {
            sensor_offset_s: -(truth.sensor_latency_ms - truth.frame_commit_delay_ms) * 1e-3,
            quality: 1.0,
            tracker_offset_s: tracker
                .then(|| -(truth.tracker_latency_ms - truth.frame_commit_delay_ms) * 1e-3),
        }),
        ..CalibrationFile::default()
    }
    .save(out)
    .unwrap();
}

/// A `freehand sensor emulate` process; killed on drop.
pub struct Emulator(pub std::process::Child);

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// An emulated MT9-B at `link`.
pub fn emulate(link: &std::path::Path) -> Emulator {
    emulate_with(link, &[])
}

/// An emulated MT9-B at `link` with extra `freehand sensor emulate` arguments.
pub fn emulate_with(link: &std::path::Path, extra: &[&std::ffi::OsStr]) -> Emulator {
    let mut child = freehand()
        .args(["sensor", "emulate", "--link"])
        .arg(link)
        .args(extra)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    use std::io::BufRead;
    let mut pty = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut pty)
        .unwrap();
    assert!(pty.starts_with("/dev/pts/"), "{pty}");
    Emulator(child)
}

/// The TOML file at `path` with the value at the dotted `key` (e.g. "trajectory.duration_s") set
/// to `value`, as text. Fails when the key is not in the file: a changed file fails the test
/// instead of leaving it silently unedited.
pub fn toml_with(path: &std::path::Path, key: &str, value: impl Into<toml::Value>) -> String {
    toml_with_all(path, [(key, value.into())])
}

/// [`toml_with`] for several keys.
pub fn toml_with_all<'k>(
    path: &std::path::Path,
    values: impl IntoIterator<Item = (&'k str, toml::Value)>,
) -> String {
    let text = std::fs::read_to_string(path).unwrap();
    let mut doc: toml::Table = text.parse().unwrap();
    for (key, value) in values {
        let (parents, last) = match key.rsplit_once('.') {
            Some((p, l)) => (p.split('.').collect::<Vec<_>>(), l),
            None => (Vec::new(), key),
        };
        let mut table = &mut doc;
        for p in parents {
            table = table
                .get_mut(p)
                .and_then(|v| v.as_table_mut())
                .unwrap_or_else(|| panic!("{}: no table [{p}]", path.display()));
        }
        let slot = table
            .get_mut(last)
            .unwrap_or_else(|| panic!("{}: no key {key}", path.display()));
        *slot = value;
    }
    toml::to_string(&doc).unwrap()
}

/// `freehand sensorless calibrate STEPS --out CURVES`: decorrelation curves from a session of
/// known steps.
/// Runs `tests/python/SCRIPT` with `args` in the tests' Python; fails the test with its output
/// when it fails; returns (and shows) what it printed.
pub fn run_python(script: &str, args: &[&std::ffi::OsStr]) -> String {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = Command::new(python())
        .arg(root.join("tests/python").join(script))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{script}: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    eprintln!("{}", stdout.trim());
    stdout
}

pub fn calibrate_curves(steps: &std::path::Path, curves: &std::path::Path) {
    run_ok(
        freehand()
            .args(["sensorless", "calibrate"])
            .arg(steps)
            .arg("--out")
            .arg(curves),
    );
}

/// An 8-bit grey PNG: width, height and its pixels, row by row.
pub fn read_grey_png(file: &std::path::Path) -> (usize, usize, Vec<u8>) {
    read_png(file, png::ColorType::Grayscale)
}

/// An 8-bit RGB PNG: width, height, 3 bytes a pixel.
pub fn read_rgb_png(file: &std::path::Path) -> (usize, usize, Vec<u8>) {
    read_png(file, png::ColorType::Rgb)
}

fn read_png(file: &std::path::Path, colour: png::ColorType) -> (usize, usize, Vec<u8>) {
    let open = std::fs::File::open(file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
    let mut reader = png::Decoder::new(open).read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let frame = reader.next_frame(&mut buf).unwrap();
    assert_eq!(frame.color_type, colour, "{}", file.display());
    buf.truncate(frame.buffer_size());
    (frame.width as usize, frame.height as usize, buf)
}
