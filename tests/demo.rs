//! `freehand demo` from an empty work directory, as README.md tells a new user to run it: the
//! calibration sessions rendered and calibrated, the paper's direction-change-3 played live
//! through both emulators into the daemon and read back over iceoryx2. What README.md says of it
//! must hold: the turn is found, the final revision is a few per cent short out and back, and
//! Figure 6 is written.

mod common;
use common::{freehand, run_ok};

/// One row of the demo's table: (part, method, length error %, tilt error °).
fn rows(stdout: &str) -> Vec<(String, String, f64, f64)> {
    stdout
        .lines()
        .filter(|l| l.starts_with("forward") || l.starts_with("reverse"))
        .map(|l| {
            let c: Vec<&str> = l.split_whitespace().collect();
            // part, frames, method, length, true, error %, tilt, true tilt, tilt error, yaw
            assert_eq!(c.len(), 10, "a table row: {l}");
            let number = |i: usize| c[i].parse::<f64>().unwrap_or_else(|_| panic!("{l}"));
            (c[0].to_owned(), c[2].to_owned(), number(5), number(8))
        })
        .collect()
}

#[test]
fn the_demo_runs_from_an_empty_work_directory_and_finds_the_turn() {
    let work = tempfile::tempdir().unwrap();
    let out = run_ok(freehand().arg("demo").arg("--work").arg(work.path()));
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}");

    // The calibration the demo made from its sessions: R_SB within 1° of the simulated
    // sensor's (3°, −8°, 175°; the calibration goals' CLI bound).
    let line = stdout
        .lines()
        .find(|l| l.contains("MT9-B calibration"))
        .expect("the calibration is made and printed");
    let angles: Vec<f64> = line
        .split_once("tilt/yaw/roll ")
        .and_then(|(_, rest)| rest.split_once(' '))
        .map(|(a, _)| {
            a.split('/')
                .map(|x| x.trim_end_matches('°').parse().unwrap())
        })
        .expect("tilt/yaw/roll in the calibration line")
        .collect();
    for (got, truth) in angles.iter().zip([3.0, -8.0, 175.0]) {
        assert!((got - truth).abs() < 1.0, "R_SB {angles:?}");
    }

    // Every frame's first pose and final revision came back over iceoryx2.
    let counts = stdout
        .lines()
        .find(|l| l.contains("frames committed"))
        .expect("the counts");
    let n: Vec<u64> = counts
        .split_whitespace()
        .filter_map(|w| w.parse().ok())
        .collect();
    assert_eq!(n.len(), 3, "{counts}");
    assert!(n[0] >= 50 && n[1] == n[0] && n[2] == n[0], "{counts}");

    // README.md: the final revision reads about −6 % out and −4 % back, a few tenths from run
    // to run; a missed turn reads about −195 % back. Bounds: 10 %, above the orientation-only
    // correction's worst on the paper's data sets (8.2 %, docs/drift-correction.md; its goal is
    // a 5 % median), and the tilt goal (all ≤ 0.1°).
    let rows = rows(&stdout);
    for part in ["forward", "reverse"] {
        let (_, _, length, tilt) = rows
            .iter()
            .find(|(p, m, _, _)| p == part && m == "orientation")
            .unwrap_or_else(|| panic!("no {part} part for the final revision: {rows:?}"));
        assert!(
            length.abs() <= 10.0,
            "{part}: final revision {length:+.1} % long"
        );
        assert!(tilt.abs() <= 0.1, "{part}: final tilt error {tilt:+.2}°");
    }

    let figure = work.path().join("figure6-paper-direction-change-3.svg");
    let svg = std::fs::read_to_string(&figure).expect("Figure 6 is written");
    assert!(
        svg.starts_with("<svg") || svg.starts_with("<?xml"),
        "{figure:?}"
    );
}
