//! `freehand subscribe pose|status|envelope`: the daemon's iceoryx2 services as NDJSON, as any
//! cart service reads them; `freehand control`: a request to the daemon.

use anyhow::Context;
use clap::{Args, ValueEnum};
use freehand::clock::HostTime;
use freehand::config::Config;
use freehand::publish::{
    self, control, EnvelopeSubscriber, FixedSubscriber, PoseSample, ServiceNames, Status,
};
use freehand::shutdown::Shutdown;
use serde_json::json;
use std::time::Duration;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Stream {
    Pose,
    Status,
    Envelope,
}

#[derive(Args)]
pub struct SubscribeArgs {
    stream: Stream,
    /// Service prefix (default: the configuration's publish.prefix).
    #[arg(long)]
    prefix: Option<String>,
    /// Stop after this many samples.
    #[arg(long)]
    count: Option<u64>,
    /// Stop after this long (s); also how long to wait for the daemon's services to appear.
    #[arg(long)]
    seconds: Option<f64>,
    /// Add each sample's receipt time (`received_ns`, host CLOCK_MONOTONIC) for latency
    /// measurements.
    #[arg(long)]
    timing: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Request {
    StartSweep,
    EndSweep,
    Reset,
    /// Record what the daemon receives into a new directory under [record] dir.
    StartRecording,
    StopRecording,
}

#[derive(Args)]
pub struct ControlArgs {
    request: Request,
    #[arg(long)]
    prefix: Option<String>,
}

fn names(config: &Config, prefix: &Option<String>) -> ServiceNames {
    ServiceNames::new(prefix.as_deref().unwrap_or(&config.publish.prefix))
}

pub fn control(config: &Config, args: ControlArgs) -> anyhow::Result<()> {
    let id = match args.request {
        Request::StartSweep => control::START_SWEEP,
        Request::EndSweep => control::END_SWEEP,
        Request::Reset => control::RESET,
        Request::StartRecording => control::START_RECORDING,
        Request::StopRecording => control::STOP_RECORDING,
    };
    publish::send_control(&names(config, &args.prefix), id)?;
    Ok(())
}

pub fn run(config: &Config, args: SubscribeArgs) -> anyhow::Result<()> {
    let names = names(config, &args.prefix);
    let shutdown = Shutdown::on_signals()?.with_limit(args.seconds.map(super::secs))?;
    let node = publish::node(&format!("freehand-subscribe-{}", std::process::id()))?;
    // The daemon creates the services: wait for them while the time allows.
    let open = |what: &str| -> anyhow::Result<()> {
        if shutdown.is_triggered() {
            anyhow::bail!("{what}: the daemon's service did not appear in time");
        }
        std::thread::sleep(Duration::from_millis(100));
        Ok(())
    };
    let mut left = args.count.unwrap_or(u64::MAX);
    let wait = Duration::from_millis(100);
    let stdout = std::io::stdout();
    let print = |v: serde_json::Value| {
        use std::io::Write;
        let mut out = stdout.lock();
        let _ = writeln!(out, "{v}");
        let _ = out.flush();
    };
    match args.stream {
        Stream::Pose | Stream::Status => {
            let name = if args.stream == Stream::Pose {
                names.pose()
            } else {
                names.status()
            };
            macro_rules! follow {
                ($t:ty) => {{
                    let subscriber = loop {
                        match FixedSubscriber::<$t>::open(&node, name.clone()) {
                            Ok(s) => break s,
                            Err(e) => open(&e.to_string())?,
                        }
                    };
                    while left > 0 && !shutdown.is_triggered() {
                        subscriber
                            .receive(wait, |s| {
                                if left > 0 {
                                    left -= 1;
                                    let received = HostTime::now().as_nanos();
                                    let mut v = serde_json::to_value(s).expect("plain data");
                                    if args.timing {
                                        v["received_ns"] = received.into();
                                    }
                                    print(v);
                                }
                            })
                            .with_context(|| format!("reading {name}"))?;
                    }
                }};
            }
            if args.stream == Stream::Pose {
                follow!(PoseSample)
            } else {
                follow!(Status)
            }
        }
        Stream::Envelope => {
            let subscriber = loop {
                match EnvelopeSubscriber::open(&node, &names) {
                    Ok(s) => break s,
                    Err(e) => open(&e.to_string())?,
                }
            };
            while left > 0 && !shutdown.is_triggered() {
                subscriber.receive(wait, |header, data| {
                    if left > 0 {
                        left -= 1;
                        let (sum, max) = data
                            .iter()
                            .fold((0.0f64, 0.0f32), |(s, m), &v| (s + v as f64, m.max(v)));
                        print(json!({
                            "header": header,
                            "values": data.len(),
                            "mean": sum / data.len().max(1) as f64,
                            "max": max,
                        }));
                    }
                })?;
            }
        }
    }
    Ok(())
}
