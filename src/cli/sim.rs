//! `freehand sim run`: a scenario rendered into a session directory; `freehand sim beam`: the
//! probe's beam.

use clap::Subcommand;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Subcommand)]
pub enum SimCommand {
    /// Render a scenario into a session directory (captures, ground truth, metadata).
    Run {
        scenario: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// The probe's beam (from a scenario's [probe], or the cart's): two-way FWHMs and the speckle
    /// decorrelation distance at ρ_I = 0.5, per depth.
    Beam {
        scenario: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

pub fn run(command: SimCommand) -> anyhow::Result<()> {
    match command {
        SimCommand::Run { scenario, out } => {
            let s = freehand::sim::Scenario::load(&scenario)?;
            let t = Instant::now();
            let summary = freehand::sim::session::run(&s, &out)?;
            eprintln!(
                "{}: {} frames, {} MT9-B samples, {} tracker samples in {} ({:.1} s)",
                s.name,
                summary.frames,
                summary.sensor_samples,
                summary.tracker_samples,
                out.display(),
                t.elapsed().as_secs_f64()
            );
            Ok(())
        }
        SimCommand::Beam { scenario, json } => {
            let probe = match scenario {
                Some(path) => freehand::sim::Scenario::load(&path)?.probe,
                None => freehand::sim::ProbeModel::default(),
            };
            let beam = probe.beam();
            let rows: Vec<serde_json::Value> = [5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0]
                .into_iter()
                .map(|depth| {
                    // The first shift where ρ_I falls to 0.5, interpolated (0.001 mm steps).
                    let half = (1..=3000)
                        .map(|i| i as f64 * 1e-3)
                        .find(|&d| beam.intensity_correlation(d, depth) <= 0.5);
                    serde_json::json!({
                        "depth_mm": depth,
                        "elevational_fwhm_mm": beam.elevational_fwhm_mm(depth),
                        "lateral_fwhm_mm": beam.lateral_fwhm_mm(depth),
                        "half_correlation_mm": half,
                    })
                })
                .collect();
            if json {
                println!("{}", serde_json::Value::from(rows));
            } else {
                println!(
                    "depth (mm)  elevational FWHM (mm)  lateral FWHM (mm)  d at rho_I = 0.5 (mm)"
                );
                for r in &rows {
                    println!(
                        "{:>10.0}  {:>21.3}  {:>17.3}  {:>21.3}",
                        r["depth_mm"].as_f64().unwrap_or(0.0),
                        r["elevational_fwhm_mm"].as_f64().unwrap_or(0.0),
                        r["lateral_fwhm_mm"].as_f64().unwrap_or(0.0),
                        r["half_correlation_mm"].as_f64().unwrap_or(f64::NAN)
                    );
                }
            }
            Ok(())
        }
    }
}
