//! A virtual serial link: a [`VirtualMt9b`] and a host [`Session`] joined in virtual time, both
//! sans-IO, with the line's timing (bytes paced at the baud rate, USB-serial bursts) and faults.
//!
//! One loop for every place that runs the device against the driver without a port: the
//! simulator's serial captures, and the session's tests. Each step of virtual time: the device
//! does what is due and puts its bytes on the line; at a USB burst the bytes that have reached the
//! adapter go to the session (through the line's faults); a due session timer fires; what the
//! session sends reaches the device at once (the host's direction is not paced: it only carries
//! short requests). Every link event goes to the observer, as on a live port.

use super::{LineFaults, VirtualMt9b};
use crate::session::{Event, LinkEvent, LinkObserver, Session};
use freehand_clock::HostTime;
use rand::{Rng, SeedableRng};
use std::collections::VecDeque;
use std::time::Duration;

/// The timing of a virtual link.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinkTiming {
    /// Virtual time advances in steps of this length.
    pub step: Duration,
    /// A USB burst follows the previous one after an interval drawn uniformly from
    /// `[lo, hi)` µs (`lo` exactly when `hi <= lo`).
    pub burst_interval_us: (u64, u64),
    /// Bytes take 10 bits each at this rate on the device's line; `None` delivers them at once.
    pub paced_baud: Option<u32>,
}

impl LinkTiming {
    /// 1 ms steps, a burst every 4 ms, no wire time: fast and simple, for protocol tests.
    pub fn coarse() -> LinkTiming {
        LinkTiming {
            step: Duration::from_millis(1),
            burst_interval_us: (4000, 4000),
            paced_baud: None,
        }
    }

    /// 0.1 ms steps, the line paced at `baud`, bursts every 3.5–4.5 ms: close enough to a real
    /// FTDI adapter that the host's clock model sees the device's drift (bursts locked to the
    /// sample period would hide it, which no real link does).
    pub fn realistic(baud: u32) -> LinkTiming {
        LinkTiming {
            step: Duration::from_micros(100),
            burst_interval_us: (3500, 4500),
            paced_baud: Some(baud),
        }
    }
}

/// An observer that ignores every event.
pub struct NoObserver;

impl LinkObserver for NoObserver {
    fn observe(&mut self, _: &LinkEvent<'_>) {}
}

/// The device, the session and the line between them. See the module documentation.
pub struct VirtualLink {
    pub device: VirtualMt9b,
    pub session: Session,
    pub faults: LineFaults,
    timing: LinkTiming,
    now: HostTime,
    bursts: rand_pcg::Pcg64,
    next_burst: HostTime,
    /// Bytes on the device's line with the time their last bit reaches the adapter.
    line: VecDeque<(u64, u8)>,
    line_free_ns: u64,
    wire: Vec<u8>,
    to_device: Vec<u8>,
}

impl VirtualLink {
    /// Opens the session's end at `at` (the `Opened` event goes to `observer`); the device is as
    /// the caller made it (power it on before or after). `seed` draws the burst intervals.
    pub fn open(
        device: VirtualMt9b,
        session: Session,
        faults: LineFaults,
        timing: LinkTiming,
        at: HostTime,
        seed: u64,
        observer: &mut dyn LinkObserver,
    ) -> VirtualLink {
        let mut link = VirtualLink {
            device,
            session,
            faults,
            timing,
            now: at,
            bursts: rand_pcg::Pcg64::seed_from_u64(seed),
            // The first burst in the middle of the interval.
            next_burst: at
                + Duration::from_micros(
                    (timing.burst_interval_us.0
                        + timing.burst_interval_us.1.max(timing.burst_interval_us.0))
                        / 2,
                ),
            line: VecDeque::new(),
            line_free_ns: 0,
            wire: Vec::with_capacity(4096),
            to_device: Vec::with_capacity(256),
        };
        let baud = link.device.baud();
        link.feed(LinkEvent::Opened { at, baud }, observer);
        link
    }

    /// The link's virtual time.
    pub fn now(&self) -> HostTime {
        self.now
    }

    /// Runs the link until `end`; the session's events go to `on_event`.
    pub fn run_until(
        &mut self,
        end: HostTime,
        observer: &mut dyn LinkObserver,
        mut on_event: impl FnMut(Event),
    ) {
        let byte_ns = self
            .timing
            .paced_baud
            .map(|b| 10 * 1_000_000_000 / b as u64);
        while self.now < end {
            self.now = self.now + self.timing.step;
            let now = self.now;
            self.device.handle_timeout(now);
            self.device.poll_transmit(&mut self.wire);
            for &b in &self.wire {
                let arrives = match byte_ns {
                    Some(ns) => {
                        self.line_free_ns = self.line_free_ns.max(now.as_nanos()) + ns;
                        self.line_free_ns
                    }
                    None => now.as_nanos(),
                };
                self.line.push_back((arrives, b));
            }
            self.wire.clear();
            if now >= self.next_burst {
                let (lo, hi) = self.timing.burst_interval_us;
                let interval = if hi > lo {
                    self.bursts.gen_range(lo..hi)
                } else {
                    lo
                };
                self.next_burst = now + Duration::from_micros(interval);
                while self
                    .line
                    .front()
                    .is_some_and(|&(at, _)| at <= now.as_nanos())
                {
                    self.wire.push(self.line.pop_front().expect("front").1);
                }
                self.faults.apply(&mut self.wire);
                if !self.wire.is_empty() {
                    let bytes = std::mem::take(&mut self.wire);
                    self.feed(
                        LinkEvent::Received {
                            at: now,
                            bytes: &bytes,
                        },
                        observer,
                    );
                    self.wire = bytes;
                    self.wire.clear();
                }
            }
            if self.session.poll_timeout().is_some_and(|t| t <= now) {
                self.feed(LinkEvent::Timer { at: now }, observer);
            }
            if self.session.poll_transmit(&mut self.to_device) {
                observer.observe(&LinkEvent::Sent {
                    at: now,
                    bytes: &self.to_device,
                });
                self.device.handle_received(&self.to_device, now);
                self.to_device.clear();
            }
            while let Some(e) = self.session.poll_event() {
                on_event(e);
            }
        }
    }

    /// Closes the session's end now.
    pub fn close(&mut self, reason: &str, observer: &mut dyn LinkObserver) {
        let at = self.now;
        self.feed(LinkEvent::Closed { at, reason }, observer);
    }

    fn feed(&mut self, event: LinkEvent<'_>, observer: &mut dyn LinkObserver) {
        observer.observe(&event);
        self.session.handle(&event);
    }
}
