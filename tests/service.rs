//! The daemon as a systemd service: the shipped unit verifies and is hardened to an exposure of
//! 2.5 or lower (`systemd-analyze`, which `.ci/run` installs when missing), and the daemon speaks
//! the notify protocol as systemd would see it: READY=1 with a status line once its publishers
//! are up (the sensor and the digitiser still absent), WATCHDOG=1 fed by its stages, STOPPING=1
//! on SIGTERM, then a clean exit.

mod common;

use common::freehand;
use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

fn systemd_analyze(args: &[&str], unit: &Path) -> std::process::Output {
    Command::new("systemd-analyze")
        .args(args)
        .arg(unit)
        .output()
        .expect("systemd-analyze: install systemd (`apt-get install systemd`, as .ci/run does)")
}

#[test]
fn the_shipped_unit_verifies_and_its_exposure_is_at_most_2_5() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let shipped = root.join("systemd/freehand.service");
    // `verify` checks that ExecStart's binary exists: the built one stands in for the installed.
    let text = std::fs::read_to_string(&shipped).unwrap();
    assert!(text.contains("ExecStart=/usr/local/bin/freehand "));
    let dir = tempfile::tempdir().unwrap();
    let unit = dir.path().join("freehand.service");
    std::fs::write(
        &unit,
        text.replace("/usr/local/bin/freehand", env!("CARGO_BIN_EXE_freehand")),
    )
    .unwrap();
    let verify = systemd_analyze(&["verify"], &unit);
    let said = String::from_utf8_lossy(&verify.stderr);
    assert!(verify.status.success() && said.trim().is_empty(), "{said}");

    let (exposure, out) = exposure(&shipped);
    eprintln!("exposure {exposure}");
    assert!(exposure <= 2.5, "exposure {exposure}:\n{out}");
}

/// The exposure `systemd-analyze security --offline=true` gives a unit file.
fn exposure(unit: &Path) -> (f64, String) {
    let security = systemd_analyze(&["security", "--offline=true"], unit);
    let out = String::from_utf8_lossy(&security.stdout).into_owned();
    let level = out
        .lines()
        .find_map(|l| l.split("Overall exposure level for ").nth(1))
        .and_then(|rest| rest.split(':').nth(1))
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no exposure level in:\n{out}"));
    (level, out)
}

#[test]
fn the_openigtlink_drop_in_opens_the_loopback_network_only() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let unit = std::fs::read_to_string(root.join("systemd/freehand.service")).unwrap();
    let drop_in = std::fs::read_to_string(root.join("systemd/igtl.conf")).unwrap();
    // Without the drop-in, no network at all.
    assert!(unit.contains("PrivateNetwork=yes") && unit.contains("IPAddressDeny=any"));
    // With it (its [Service] lines after the unit's, as systemd applies a drop-in).
    let settings: String = drop_in
        .lines()
        .filter(|l| !l.starts_with('#') && !l.starts_with('[') && !l.trim().is_empty())
        .map(|l| format!("{l}\n"))
        .collect();
    assert!(settings.contains("PrivateNetwork=no"));
    assert!(settings.contains("IPAddressAllow=localhost"));
    let at = unit.find("[Install]").expect("an [Install] section");
    let merged = format!("{}{settings}\n{}", &unit[..at], &unit[at..])
        .replace("/usr/local/bin/freehand", env!("CARGO_BIN_EXE_freehand"));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("freehand.service");
    std::fs::write(&path, merged).unwrap();
    let verify = systemd_analyze(&["verify"], &path);
    let said = String::from_utf8_lossy(&verify.stderr);
    assert!(verify.status.success() && said.trim().is_empty(), "{said}");
    let (shipped, _) = exposure(&root.join("systemd/freehand.service"));
    let (opened, out) = exposure(&path);
    eprintln!("exposure {shipped} shipped, {opened} with the OpenIGTLink drop-in");
    assert!(opened <= 3.0, "exposure {opened}:\n{out}");
    // The network is what opened: the private-network and address-family findings.
    assert!(
        out.lines()
            .any(|l| l.contains("PrivateNetwork=") && l.trim_start().starts_with('✗')),
        "{out}"
    );
}

#[test]
fn the_daemon_tells_systemd_it_is_ready_alive_and_stopping() {
    let dir = tempfile::tempdir().unwrap();
    let work = dir.path();
    let socket_path = work.join("notify");
    let socket = UnixDatagram::bind(&socket_path).unwrap();
    socket
        .set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    // Neither the sensor nor the digitiser is there: the daemon waits for both, and is ready.
    let config = work.join("freehand.toml");
    std::fs::write(
        &config,
        format!(
            "[sensor]\nport = {:?}\n[digitiser]\nring = {:?}\n[publish]\nprefix = \"freehand-service-{}\"\n",
            work.join("no-sensor"),
            work.join("no-ring"),
            std::process::id()
        ),
    )
    .unwrap();
    // systemd sets WATCHDOG_PID to the service's pid: the shell's, which exec keeps.
    let daemon_exe = freehand().get_program().to_owned();
    let mut daemon = Command::new("sh")
        .arg("-c")
        .arg(r#"WATCHDOG_PID=$$ exec "$0" --config "$1" run"#)
        .arg(&daemon_exe)
        .arg(&config)
        .env("NOTIFY_SOCKET", &socket_path)
        .env("WATCHDOG_USEC", "1000000")
        .spawn()
        .unwrap();
    let mut messages: Vec<String> = Vec::new();
    let receive_for = |d: Duration, messages: &mut Vec<String>| {
        let until = Instant::now() + d;
        let mut buf = [0u8; 4096];
        while Instant::now() < until {
            if let Ok(n) = socket.recv(&mut buf) {
                messages.push(String::from_utf8_lossy(&buf[..n]).into_owned());
            }
        }
    };
    receive_for(Duration::from_secs(4), &mut messages);
    let ready = messages
        .iter()
        .position(|m| m.lines().any(|l| l == "READY=1"))
        .unwrap_or_else(|| panic!("no READY=1 in {messages:?}"));
    assert!(
        messages[ready].contains("STATUS=sensor waiting, digitiser waiting; 0 frames tracked"),
        "{}",
        messages[ready]
    );
    // Half the watchdog's second: a ping every 0.5 s after the first look at the stages.
    let pings = messages[ready..]
        .iter()
        .filter(|m| m.lines().any(|l| l == "WATCHDOG=1"))
        .count();
    assert!(pings >= 4, "{pings} pings in {messages:?}");
    let status = Command::new("kill")
        .args(["-TERM", &daemon.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    receive_for(Duration::from_secs(2), &mut messages);
    assert!(
        messages
            .iter()
            .any(|m| m.lines().any(|l| l == "STOPPING=1")),
        "no STOPPING=1 in {messages:?}"
    );
    let exit = daemon.wait().unwrap();
    assert!(exit.success(), "{exit}");
}
