//! The emulated MT9-B: a sans-IO virtual device ([`VirtualMt9b`]), the line between it and the
//! host with its faults ([`LineFaults`]), and a pseudo-terminal adapter that serves it to any
//! program that opens a serial port ([`spawn`]).
//!
//! The adapter publishes the pty under a stable symlink, as udev's `/dev/serial/by-id` does, so an
//! unplug (the pty closes, the link disappears) followed by a replug (a new pty behind the same
//! link) looks to the driver like the real thing. It also reads the baud rate the host set on its
//! end of the pty: when it differs from the device's, both directions turn to garbage, as a UART at
//! the wrong rate does, which is what baud autodetection has to cope with.

mod device;
mod link;
mod motion;

pub use device::{DeviceSpec, EmittedSample, SampleObserver, StoredSettings, VirtualMt9b};
pub use link::{LinkTiming, NoObserver, VirtualLink};
pub use motion::{ErrorState, OrientationScript, ProbeWobble, SensorErrors};

use freehand_clock::HostTime;
use rand::{Rng, SeedableRng};
use serialport::{SerialPort, TTYPort};
use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// Byte-level faults on the line from the device to the host, deterministic from a seed.
pub struct LineFaults {
    /// Probability that a byte has one bit flipped.
    pub corrupt_rate: f64,
    /// Probability that a byte is lost.
    pub drop_rate: f64,
    rng: rand_pcg::Pcg64,
}

impl LineFaults {
    pub fn new(corrupt_rate: f64, drop_rate: f64, seed: u64) -> LineFaults {
        LineFaults {
            corrupt_rate,
            drop_rate,
            rng: rand_pcg::Pcg64::seed_from_u64(seed),
        }
    }

    /// Applies the faults to `bytes` in place.
    pub fn apply(&mut self, bytes: &mut Vec<u8>) {
        if self.corrupt_rate <= 0.0 && self.drop_rate <= 0.0 {
            return;
        }
        let (corrupt, drop) = (self.corrupt_rate, self.drop_rate);
        let rng = &mut self.rng;
        bytes.retain_mut(|b| {
            if drop > 0.0 && rng.gen_bool(drop.min(1.0)) {
                return false;
            }
            if corrupt > 0.0 && rng.gen_bool(corrupt.min(1.0)) {
                *b ^= 1 << rng.gen_range(0..8);
            }
            true
        });
    }

    /// What a UART at the wrong baud rate makes of bytes: garbage.
    pub fn garble(&mut self, bytes: &mut [u8]) {
        self.rng.fill(bytes);
    }
}

/// How the pty emulator runs.
pub struct EmulatorOptions {
    /// Stable path (a symlink to the current pty) to give the driver.
    pub link: PathBuf,
    pub spec: DeviceSpec,
    pub script: Box<dyn OrientationScript>,
    pub corrupt_rate: f64,
    pub drop_rate: f64,
    pub fault_seed: u64,
    /// USB-serial latency timer: bytes are delivered in bursts at most this far apart
    /// (FTDI's default is 16 ms). Zero delivers at once.
    pub usb_latency: Duration,
    /// Scheduled stalls: every `stall_every`, the device sends nothing for `stall_for`.
    pub stall_every: Option<Duration>,
    pub stall_for: Duration,
    /// Scheduled unplugs: every `unplug_every`, the device is gone for `unplug_for`.
    pub unplug_every: Option<Duration>,
    pub unplug_for: Duration,
    /// Called for every sample the device sends (ground truth).
    pub on_sample: Option<SampleObserver>,
    /// Host time of the orientation script's time 0 (default: when the emulator starts), shared
    /// with another emulator to play one session on one timeline.
    pub origin: Option<HostTime>,
}

impl EmulatorOptions {
    /// A fault-free MT9-B with the default wobble and sensor errors behind `link`.
    pub fn new(link: impl Into<PathBuf>) -> EmulatorOptions {
        EmulatorOptions {
            link: link.into(),
            spec: DeviceSpec::default(),
            script: Box::new(ProbeWobble::default()),
            corrupt_rate: 0.0,
            drop_rate: 0.0,
            fault_seed: 1,
            usb_latency: Duration::from_millis(16),
            stall_every: None,
            stall_for: Duration::from_millis(500),
            unplug_every: None,
            unplug_for: Duration::from_secs(1),
            on_sample: None,
            origin: None,
        }
    }
}

/// Why the emulator could not start.
#[derive(Debug, thiserror::Error)]
pub enum EmulatorError {
    #[error("cannot create a pseudo-terminal: {0}")]
    Pty(#[from] serialport::Error),
    #[error("cannot create the link {path}: {source}")]
    Link {
        path: PathBuf,
        source: std::io::Error,
    },
}

enum Command {
    Unplug(Duration),
    Stall(Duration),
    CorruptRate(f64),
}

struct Control {
    stop: AtomicBool,
    commands: Mutex<VecDeque<Command>>,
    pty: Mutex<String>,
}

/// A running pty emulator. Dropping it stops the device and removes the link.
pub struct EmulatorHandle {
    control: Arc<Control>,
    link: PathBuf,
    thread: Option<JoinHandle<()>>,
}

impl EmulatorHandle {
    /// The stable path to open.
    pub fn link(&self) -> &Path {
        &self.link
    }

    /// The pty currently behind the link.
    pub fn pty_path(&self) -> String {
        self.control
            .pty
            .lock()
            .map(|p| p.clone())
            .unwrap_or_default()
    }

    /// Unplug the device now, for `duration`.
    pub fn unplug(&self, duration: Duration) {
        self.command(Command::Unplug(duration));
    }

    /// The device sends nothing for `duration` (its samples are lost).
    pub fn stall(&self, duration: Duration) {
        self.command(Command::Stall(duration));
    }

    pub fn set_corrupt_rate(&self, rate: f64) {
        self.command(Command::CorruptRate(rate));
    }

    fn command(&self, c: Command) {
        if let Ok(mut q) = self.control.commands.lock() {
            q.push_back(c);
        }
    }

    /// True while the emulator thread runs.
    pub fn is_running(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }
}

impl Drop for EmulatorHandle {
    fn drop(&mut self) {
        self.control.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let _ = std::fs::remove_file(&self.link);
    }
}

/// The device's end of a plugged-in pty. The host's end is closed at once: the host opens it by
/// path (with its own exclusive lock). While no host has it open, reads on the master fail (EIO)
/// and what the device sends is lost, as on a cable with nobody listening.
struct Plug {
    master: TTYPort,
}

impl Plug {
    fn open(link: &Path) -> Result<(Plug, String), EmulatorError> {
        let (master, slave) = TTYPort::pair()?;
        let name = slave.name().unwrap_or_default();
        drop(slave);
        let tmp = link.with_extension("new");
        let _ = std::fs::remove_file(&tmp);
        std::os::unix::fs::symlink(&name, &tmp)
            .and_then(|_| std::fs::rename(&tmp, link))
            .map_err(|source| EmulatorError::Link {
                path: link.to_path_buf(),
                source,
            })?;
        Ok((Plug { master }, name))
    }
}

/// Starts the emulator on a new pty behind `options.link` and returns at once.
pub fn spawn(mut options: EmulatorOptions) -> Result<EmulatorHandle, EmulatorError> {
    let (plug, name) = Plug::open(&options.link)?;
    let control = Arc::new(Control {
        stop: AtomicBool::new(false),
        commands: Mutex::new(VecDeque::new()),
        pty: Mutex::new(name),
    });
    let link = options.link.clone();
    let ctl = control.clone();
    let spec = std::mem::take(&mut options.spec);
    let script = std::mem::replace(&mut options.script, Box::new(ProbeWobble::default()));
    let mut device = VirtualMt9b::new(spec, script, options.origin.unwrap_or_else(HostTime::now));
    if let Some(f) = options.on_sample.take() {
        device.on_sample(f);
    }
    let thread = std::thread::Builder::new()
        .name("mt9b-emulator".into())
        .spawn(move || run(options, device, plug, ctl))
        .expect("spawn the emulator thread");
    Ok(EmulatorHandle {
        control,
        link,
        thread: Some(thread),
    })
}

fn run(options: EmulatorOptions, mut device: VirtualMt9b, plug: Plug, control: Arc<Control>) {
    let mut faults = LineFaults::new(options.corrupt_rate, options.drop_rate, options.fault_seed);
    let mut plug = Some(plug);
    let mut unplugged_until: Option<HostTime> = None;
    let mut stalled_until: Option<HostTime> = None;
    let start = HostTime::now();
    let mut next_stall = options.stall_every.map(|d| start + d);
    let mut next_unplug = options.unplug_every.map(|d| start + d);
    let mut pending: Vec<u8> = Vec::with_capacity(4096);
    let mut fresh: Vec<u8> = Vec::with_capacity(4096);
    let mut flush_at: Option<HostTime> = None;
    let mut buf = [0u8; 1024];
    device.power_on(start);

    while !control.stop.load(Ordering::Relaxed) {
        let now = HostTime::now();
        let mut commands: Vec<Command> = control
            .commands
            .lock()
            .map(|mut q| q.drain(..).collect())
            .unwrap_or_default();
        if next_unplug.is_some_and(|t| now >= t) {
            commands.push(Command::Unplug(options.unplug_for));
            next_unplug = options.unplug_every.map(|d| now + d);
        }
        if next_stall.is_some_and(|t| now >= t) {
            commands.push(Command::Stall(options.stall_for));
            next_stall = options.stall_every.map(|d| now + d);
        }
        for c in commands {
            match c {
                Command::Unplug(d) => {
                    tracing::info!(duration = ?d, "emulated MT9-B unplugged");
                    device.power_off();
                    plug = None;
                    pending.clear();
                    flush_at = None;
                    let _ = std::fs::remove_file(&options.link);
                    unplugged_until = Some(now + d);
                }
                Command::Stall(d) => stalled_until = Some(now + d),
                Command::CorruptRate(r) => faults.corrupt_rate = r,
            }
        }
        if let Some(until) = unplugged_until {
            if now < until {
                std::thread::sleep(Duration::from_millis(2));
                continue;
            }
            match Plug::open(&options.link) {
                Ok((p, name)) => {
                    tracing::info!(pty = %name, "emulated MT9-B plugged in");
                    if let Ok(mut n) = control.pty.lock() {
                        *n = name;
                    }
                    plug = Some(p);
                    unplugged_until = None;
                    device.power_on(now);
                }
                Err(e) => {
                    tracing::error!(%e, "emulated MT9-B cannot be plugged in again");
                    std::thread::sleep(Duration::from_millis(100));
                    continue;
                }
            }
        }
        let Some(p) = plug.as_mut() else { break };

        // Wait for host bytes until the device or the USB flush has something to do.
        let mut wait = Duration::from_millis(5);
        for t in [device.poll_timeout(), flush_at].into_iter().flatten() {
            wait = wait.min(t.saturating_duration_since(now));
        }
        let _ = p.master.set_timeout(wait.max(Duration::from_micros(200)));
        let n = match p.master.read(&mut buf) {
            Ok(n) => n,
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::TimedOut | ErrorKind::WouldBlock | ErrorKind::Interrupted
                ) =>
            {
                0
            }
            Err(_) => {
                // No host has the pty open (EIO): wait for one.
                std::thread::sleep(Duration::from_millis(1));
                0
            }
        };
        let now = HostTime::now();
        let baud_matches = p.master.baud_rate().map_or(true, |b| b == device.baud());
        if n > 0 {
            let input = &mut buf[..n];
            if !baud_matches {
                faults.garble(input);
            }
            device.handle_received(input, now);
        }
        device.handle_timeout(now);
        device.poll_transmit(&mut fresh);
        if stalled_until.is_some_and(|t| now < t) {
            fresh.clear();
        }
        faults.apply(&mut fresh);
        if !baud_matches {
            faults.garble(&mut fresh);
        }
        if !fresh.is_empty() {
            pending.append(&mut fresh);
            flush_at.get_or_insert(now + options.usb_latency);
        }
        if flush_at.is_some_and(|t| now >= t) {
            let _ = p.master.set_timeout(Duration::from_millis(5));
            // A host that does not read lets the pty fill up: the bytes are lost, as on a
            // device whose output nobody reads.
            let _ = p.master.write_all(&pending);
            pending.clear();
            flush_at = None;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faults_corrupt_and_drop_at_their_rates() {
        let mut f = LineFaults::new(0.01, 0.02, 3);
        let original = vec![0x55u8; 100_000];
        let mut bytes = original.clone();
        f.apply(&mut bytes);
        let dropped = original.len() - bytes.len();
        let corrupted = bytes.iter().filter(|&&b| b != 0x55).count();
        assert!((1700..2300).contains(&dropped), "{dropped}");
        assert!((800..1200).contains(&corrupted), "{corrupted}");
        // Every corruption is a single bit.
        assert!(bytes.iter().all(|b| (b ^ 0x55).count_ones() <= 1));
    }
}
