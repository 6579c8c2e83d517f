//! `freehand demo`: the chain on simulated hardware — an emulated MT9-B through the driver (an
//! unplug, line noise, a magnetic disturbance) and an emulated digitiser through the ring to the
//! envelope stage — narrated on stdout.

use super::secs;
use anyhow::anyhow;
use clap::Args;
use freehand::config::Config;
use freehand::daemon::rf_stage::RfStageThread;
use freehand::daemon::{runtime, SensorDriver};
use freehand::digitiser::emulator::{self as digitiser_emulator, TestPattern};
use freehand::digitiser::{Geometry, RingWriter};
use freehand::shutdown::Shutdown;
use freehand::xbus::emulator::{self, EmulatorOptions, SensorErrors};
use freehand::xbus::{Event, Sample};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Args)]
pub struct DemoArgs {
    /// How long to run.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
}

pub fn run(config: &Config, args: DemoArgs) -> anyhow::Result<()> {
    let seconds = secs(args.seconds);
    let link = std::env::temp_dir().join(format!("freehand-demo-mt9b-{}", std::process::id()));
    let mut options = EmulatorOptions::new(&link);
    options.corrupt_rate = 1e-4;
    options.spec.errors = SensorErrors {
        magnetic_peak_deg: 8.0,
        magnetic_at_s: 7.0,
        magnetic_width_s: 1.0,
        ..SensorErrors::default()
    };
    let emulator = emulator::spawn(options)?;
    let unplug_at = Duration::from_secs(4);
    println!(
        "freehand demo: emulated MT9-B on {} (link {})",
        emulator.pty_path(),
        link.display()
    );
    println!(
        "  unplug at {:.0} s for 1 s, 1e-4 of the bytes corrupted, magnetic disturbance near 7 s",
        unplug_at.as_secs_f64()
    );
    let mut c = config.clone();
    c.sensor.port = link.clone();
    // The digitiser: the synthetic pattern at 30 frames/s into a ring, read by the RF stage.
    let ring = std::env::temp_dir().join(format!("freehand-demo-rf-{}", std::process::id()));
    // The demo's end stops the sensor driver; the digitiser and the RF stage stop after it.
    let shutdown = Shutdown::on_signals()?.with_limit(Some(seconds))?;
    let stop_digitiser = Arc::new(AtomicBool::new(false));
    let geometry = Geometry::linear_probe();
    let mut writer = RingWriter::create(&ring, geometry, 32)?;
    println!(
        "  digitiser: {} × {} RF frames at 30 frames/s into {}",
        geometry.vectors,
        geometry.samples,
        ring.display()
    );
    let digitiser = {
        let stop = stop_digitiser.clone();
        std::thread::spawn(move || {
            digitiser_emulator::run(
                &mut writer,
                &mut TestPattern::new(geometry, 30.0),
                Some(30.0),
                None,
                &stop,
            )
        })
    };
    let rf_stage = RfStageThread::spawn(&ring, &c.envelope)?;
    let rt = runtime()?;
    rt.block_on(async {
        let SensorDriver {
            mut events,
            stats,
            task,
        } = SensorDriver::start(&c, None, &shutdown);
        let start = Instant::now();
        let mut last_print = Instant::now() - Duration::from_secs(1);
        let mut unplugged = false;
        let mut latest: Option<Sample> = None;
        while let Some(e) = events.recv().await {
            if !unplugged && start.elapsed() >= unplug_at {
                emulator.unplug(Duration::from_secs(1));
                unplugged = true;
            }
            match e {
                Event::Sample(s) => latest = Some(s),
                Event::Identified(d) => println!("  identified {} {:08X}, firmware {}.{}.{}", d.product_code, d.device_id, d.firmware.0, d.firmware.1, d.firmware.2),
                Event::Measuring(c) => println!("  measuring: period {} (1/115200 s), output mode 0x{:04X}, settings 0x{:08X}", c.period, c.output_mode.0, c.output_settings.0),
                Event::Gap(g) => println!("  gap of {:.2} s in the stream, {} samples missed", g.duration().as_secs_f64(), g.missed_samples),
                Event::Failed(f) => println!("  session: {f}; reconnecting"),
                Event::DeviceError(code) => println!("  device error {code}"),
            }
            if last_print.elapsed() >= Duration::from_millis(500) {
                last_print = Instant::now();
                if let Some(s) = latest {
                    let (roll, pitch, yaw) = s.q_gs.euler_angles();
                    let st = *stats.borrow();
                    let rf = rf_stage.latest();
                    println!(
                        "  t {:5.1} s  #{:<5} roll {:6.1}°  pitch {:6.1}°  yaw {:6.1}°  | samples {} dropped {} checksum errors {} gaps {} clock {:+.0} ppm | RF frames {} lost {} envelope {:.2} ms latency {:.0} µs",
                        start.elapsed().as_secs_f64(),
                        s.time.counter,
                        roll.to_degrees(),
                        pitch.to_degrees(),
                        yaw.to_degrees(),
                        st.session.samples,
                        st.session.dropped_samples,
                        st.session.decoder.checksum_errors,
                        st.session.gaps,
                        st.clock_rate_error_ppm.unwrap_or(0.0),
                        rf.frames,
                        rf.lost,
                        rf.envelope_ms,
                        rf.latency_us,
                    );
                }
            }
        }
        let session = task.await?;
        stop_digitiser.store(true, Ordering::SeqCst);
        let committed = digitiser
            .join()
            .map_err(|_| anyhow!("the digitiser emulator panicked"))?;
        let rf = rf_stage.finish()?;
        let _ = std::fs::remove_file(&ring);
        let s = session.stats();
        println!(
            "done: MT9-B {} samples, {} dropped, {} rejected by the neighbour check, {} checksum errors, {} garbage bytes, {} gaps, {} connections",
            s.samples, s.dropped_samples, s.rejected_counters, s.decoder.checksum_errors, s.decoder.garbage_bytes, s.gaps, s.connections
        );
        println!(
            "      RF {} frames committed, {} enveloped, {} lost, envelope {:.2} ms/frame, commit → envelope {:.0} µs (worst {:.0} µs)",
            committed.frames, rf.frames, rf.lost, rf.envelope_ms, rf.latency_us, rf.latency_max_us
        );
        Ok(())
    })
}
