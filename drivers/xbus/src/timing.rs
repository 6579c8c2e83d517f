//! Sample timing: the device's 16-bit sample counter unwrapped, checked against its neighbours,
//! dropped samples counted, and the acquisition time of each sample estimated on the host clock.
//!
//! Neighbour check. The Xbus checksum is an 8-bit sum: two bit flips that cancel in the sum pass
//! it — any two flips of bit 7 do — so a corrupted counter could put a sample at the wrong time,
//! and two flipped sign bits turn a quaternion into another unit quaternion. So each sample is held
//! until the next arrives (the aligner needs the sample after a frame to interpolate anyway): it is
//! released only if it is consistent with the last released sample and with the next one — the
//! counter steps forward, no faster than the elapsed host time allows, and the value moves no
//! further than [`Continuity`] allows for that time. When a pair is not consistent, the
//! last released sample tells which of the two is wrong.
//!
//! Acquisition time. The arrival time of a sample is when its last byte reached the host. Before it
//! goes into the clock model it is moved back by the message's time on the wire (10 bits per byte
//! at the line's baud rate), so that the model's lower envelope sits on the device's send time. The
//! remaining constant (the device's internal latency) is what the temporal calibration measures.

use freehand_clock::{ClockModel, HostTime};
use serde::Serialize;

/// When a sample was taken.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct SampleTime {
    /// Device sample counter, unwrapped past 65535; restarts with each connection epoch.
    pub counter: u64,
    /// Host monotonic time at which the message's last byte arrived.
    pub arrival: HostTime,
    /// Estimated acquisition time on the host clock (clock model).
    pub acquired: HostTime,
}

/// Host-time slack allowed between a counter step and the elapsed arrival time: USB adapters
/// deliver in bursts (FTDI: 16 ms) and hosts schedule readers late.
const SLACK_NS: f64 = 50e6;
/// After this many consecutive rejections the counter is believed (the device restarted it).
const RESYNC_AFTER: u32 = 3;

/// How far apart two consecutive samples' values may be.
pub trait Continuity {
    /// The distance between two values (for orientations, the rotation angle in degrees).
    fn distance(&self, other: &Self) -> f64;
    /// The largest distance a real signal covers in `seconds`.
    fn allowed(seconds: f64) -> f64;
}

#[derive(Clone, Copy, Debug)]
struct Reference<T> {
    raw: Option<u16>,
    counter: u64,
    arrival: HostTime,
    item: T,
}

#[derive(Clone, Copy, Debug)]
struct Held<T> {
    raw: Option<u16>,
    arrival: HostTime,
    frame_len: usize,
    item: T,
}

/// Per-connection sample timing. See the module documentation. `T` is what travels with a
/// sample while it is held (the decoded packet).
#[derive(Clone, Debug)]
pub struct SampleTimer<T> {
    period_ns: f64,
    wire_ns_per_byte: f64,
    clock: ClockModel,
    released: Option<Reference<T>>,
    held: Option<Held<T>>,
    rejected_in_row: u32,
    dropped: u64,
    rejected: u64,
    /// The last counter whose pair went into the clock model (the sample after a released one
    /// goes in early: see `release`).
    pushed: Option<u64>,
}

impl<T: Copy + Continuity> SampleTimer<T> {
    /// `period_ns`: the configured output period; `window`: pairs the clock model keeps.
    pub fn new(period_ns: f64, window: usize) -> SampleTimer<T> {
        SampleTimer {
            period_ns,
            wire_ns_per_byte: 0.0,
            clock: ClockModel::new(period_ns, window),
            released: None,
            held: None,
            rejected_in_row: 0,
            dropped: 0,
            rejected: 0,
            pushed: None,
        }
    }

    /// A new connection at `baud` (0 if unknown): the device counter restarts, the clock is fitted
    /// anew. A sample still held cannot be confirmed and counts as dropped.
    pub fn restart(&mut self, baud: u32) {
        if baud > 0 {
            self.wire_ns_per_byte = 10.0e9 / baud as f64;
        }
        if self.held.take().is_some() {
            self.dropped += 1;
        }
        self.clock.reset();
        self.pushed = None;
        self.released = None;
        self.rejected_in_row = 0;
    }

    /// Samples lost between released ones (counter gaps), over every connection.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Samples rejected because their counter contradicted their neighbours.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Device clock rate error in ppm, once the window is long enough to fit it.
    pub fn rate_error_ppm(&self) -> Option<f64> {
        if !self.clock.rate_known() {
            return None;
        }
        self.clock.fit().map(|f| f.rate_error_ppm(self.period_ns))
    }

    /// The unwrapped counter step from `from` to `to`, if it is plausible: at least one, and no
    /// more than the elapsed arrival time allows. Frames are delivered in order but may be held
    /// back (USB bursts, a false frame start the decoder waits out), so arrivals can bunch up but
    /// a counter cannot run ahead of time by more than the slack.
    fn step(
        &self,
        from_raw: Option<u16>,
        from_at: HostTime,
        to_raw: Option<u16>,
        to_at: HostTime,
    ) -> Option<u64> {
        let elapsed = to_at.signed_nanos_since(from_at).max(0) as f64;
        let expected = elapsed / self.period_ns;
        let step = match (from_raw, to_raw) {
            (Some(a), Some(b)) => {
                let modular = b.wrapping_sub(a) as f64;
                // The step congruent to the counter's (mod 65536) that is closest to the elapsed
                // time: a stall longer than a counter wrap still counts right.
                modular + 65536.0 * ((expected - modular) / 65536.0).round().max(0.0)
            }
            _ => expected.round().max(1.0),
        };
        (step >= 1.0 && step * self.period_ns <= elapsed + SLACK_NS).then_some(step as u64)
    }

    /// The counter step between two samples if they are consistent (see the module documentation).
    fn consistent(
        &self,
        a: (Option<u16>, HostTime, &T),
        b: (Option<u16>, HostTime, &T),
    ) -> Option<u64> {
        let step = self.step(a.0, a.1, b.0, b.1)?;
        let seconds = step as f64 * self.period_ns * 1e-9;
        (a.2.distance(b.2) <= T::allowed(seconds)).then_some(step)
    }

    /// Takes a sample with device counter `raw` (if the output carries one) whose message of
    /// `frame_len` bytes finished arriving at `arrival`; returns the previous sample once this
    /// one confirms it.
    pub fn on_sample(
        &mut self,
        raw: Option<u16>,
        arrival: HostTime,
        frame_len: usize,
        item: T,
    ) -> Option<(SampleTime, T)> {
        let new = Held {
            raw,
            arrival,
            frame_len,
            item,
        };
        let fits_released = |t: &Self| {
            t.released.is_none_or(|r| {
                t.consistent((r.raw, r.arrival, &r.item), (raw, arrival, &item))
                    .is_some()
            })
        };
        let Some(held) = self.held.take() else {
            let fits = fits_released(self);
            if fits || self.believe_after_rejection() {
                self.held = Some(new);
            }
            return None;
        };
        if self
            .consistent((held.raw, held.arrival, &held.item), (raw, arrival, &item))
            .is_some()
        {
            self.rejected_in_row = 0;
            self.held = Some(new);
            return Some(self.release(held));
        }
        // One of the two is wrong: the one the last released sample does not lead to.
        let new_fits = fits_released(self);
        self.rejected += 1;
        if new_fits {
            self.held = Some(new);
        } else {
            self.held = Some(held);
            if self.believe_after_rejection() {
                self.held = Some(new);
            }
        }
        None
    }

    /// Counts a rejection in a row; true (and the reference forgotten) once the counter should be
    /// believed again.
    fn believe_after_rejection(&mut self) -> bool {
        self.rejected_in_row += 1;
        if self.rejected_in_row < RESYNC_AFTER {
            return false;
        }
        tracing::debug!("sample counter resynchronised");
        self.rejected_in_row = 0;
        self.held = None;
        self.clock.reset();
        self.pushed = None;
        // Keep the unwrapped counter going from the elapsed time, so it never steps back.
        if let Some(r) = self.released.as_mut() {
            r.raw = None;
        }
        true
    }

    /// When the sample's message left the device: its arrival less its time on the wire.
    fn sent(&self, h: &Held<T>) -> HostTime {
        h.arrival
            .offset_nanos(-((h.frame_len as f64 * self.wire_ns_per_byte) as i64))
    }

    fn release(&mut self, h: Held<T>) -> (SampleTime, T) {
        let counter = match self.released {
            None => h.raw.unwrap_or(0) as u64,
            Some(r) => {
                let step = self.step(r.raw, r.arrival, h.raw, h.arrival).unwrap_or(1);
                self.dropped += step - 1;
                r.counter + step
            }
        };
        self.released = Some(Reference {
            raw: h.raw,
            counter,
            arrival: h.arrival,
            item: h.item,
        });
        let sent = self.sent(&h);
        if self.pushed.is_none_or(|p| counter > p) {
            self.clock.push(counter, sent);
            self.pushed = Some(counter);
        }
        // The sample that confirmed this one is held now: its pair goes into the model first, so
        // that a burst (the first two samples after a connect arrive together) does not give two
        // samples the same time — the lower envelope needs the later point to place the earlier.
        if let Some(next) = self.held {
            if let Some(step) = self.step(h.raw, h.arrival, next.raw, next.arrival) {
                let next_counter = counter + step;
                if self.pushed.is_none_or(|p| next_counter > p) {
                    self.clock.push(next_counter, self.sent(&next));
                    self.pushed = Some(next_counter);
                }
            }
        }
        let acquired = self.clock.estimate(counter, sent);
        (
            SampleTime {
                counter,
                arrival: h.arrival,
                acquired,
            },
            h.item,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Counters alone: every value is continuous.
    impl Continuity for u16 {
        fn distance(&self, _: &u16) -> f64 {
            0.0
        }
        fn allowed(_: f64) -> f64 {
            0.0
        }
    }

    fn at(ms: f64) -> HostTime {
        HostTime::from_nanos((1e9 + ms * 1e6) as u64)
    }

    /// Feeds (raw, ms) pairs; returns the released (counter, raw) pairs.
    fn run(t: &mut SampleTimer<u16>, samples: &[(u16, f64)]) -> Vec<(u64, u16)> {
        samples
            .iter()
            .filter_map(|&(raw, ms)| t.on_sample(Some(raw), at(ms), 23, raw))
            .map(|(time, raw)| {
                assert!(time.acquired <= time.arrival);
                (time.counter, raw)
            })
            .collect()
    }

    fn timer() -> SampleTimer<u16> {
        let mut t = SampleTimer::new(10e6, 100);
        t.restart(115_200);
        t
    }

    #[test]
    fn counter_unwraps_past_65535_and_counts_drops() {
        let mut t = timer();
        let out = run(
            &mut t,
            &[
                (65533, 0.0),
                (65534, 10.0),
                (65535, 20.0),
                (0, 30.0),
                (1, 40.0),
                (4, 70.0),
                (5, 80.0),
                (6, 90.0),
            ],
        );
        let counters: Vec<u64> = out.iter().map(|c| c.0).collect();
        assert_eq!(counters, [65533, 65534, 65535, 65536, 65537, 65540, 65541]);
        assert_eq!(t.dropped(), 2);
    }

    #[test]
    fn corrupted_counters_are_rejected_by_their_neighbours() {
        let mut t = timer();
        // 13 corrupted upward by 4 (one bit), 17 corrupted to 15, and 21 lost.
        let feed = [
            (10, 0.0),
            (11, 10.0),
            (12, 20.0),
            (17, 30.0),
            (14, 40.0),
            (15, 50.0),
            (16, 60.0),
            (15, 70.0),
            (18, 80.0),
            (19, 90.0),
            (20, 100.0),
            (22, 120.0),
            (23, 130.0),
        ];
        let out = run(&mut t, &feed);
        assert!(
            out.iter().all(|&(counter, raw)| counter == raw as u64),
            "{out:?}"
        );
        assert!(!out.iter().any(|&(c, _)| c == 13 || c == 17));
        assert_eq!(t.rejected(), 2);
        // 13, 17 and 21 were never released.
        assert_eq!(t.dropped(), 3);
    }

    #[test]
    fn a_restarted_counter_is_believed_after_three_rejections() {
        let mut t = timer();
        let mut feed: Vec<(u16, f64)> = (0..5).map(|k| (100 + k, k as f64 * 10.0)).collect();
        feed.extend((0..6).map(|k| (k, 50.0 + k as f64 * 10.0)));
        let out = run(&mut t, &feed);
        let raws: Vec<u16> = out.iter().map(|c| c.1).collect();
        // 100..=103 released; 104, 0 and 1 are lost to the resync; then 2, 3, 4, with the
        // unwrapped counter going on from the elapsed time (2 is 40 ms after 103).
        assert_eq!(raws, [100, 101, 102, 103, 2, 3, 4]);
        let counters: Vec<u64> = out.iter().map(|c| c.0).collect();
        assert_eq!(counters, [100, 101, 102, 103, 107, 108, 109]);
    }

    #[test]
    fn stall_longer_than_a_wrap_is_counted() {
        let mut t = timer();
        let raw = ((100 + 70_000) % 65_536) as u16;
        let out = run(
            &mut t,
            &[
                (99, -10.0),
                (100, 0.0),
                (raw, 700_000.0),
                (raw + 1, 700_010.0),
            ],
        );
        assert_eq!(out.last().unwrap().0, 70_100);
        assert_eq!(t.dropped(), 69_999);
    }

    #[test]
    fn wire_time_is_removed_before_the_clock_model() {
        let mut t = timer();
        t.on_sample(Some(0), at(0.0), 23, 0);
        let (time, _) = t.on_sample(Some(1), at(10.0), 23, 1).unwrap();
        // 23 bytes at 115200 baud: 1.9965 ms on the wire.
        let on_wire = time.arrival.signed_nanos_since(time.acquired);
        assert!((on_wire - 1_996_528).abs() < 10, "{on_wire}");
    }

    /// After a connect the first two samples arrive in one USB burst (a 16 ms latency timer, a
    /// 10 ms period): each still gets its own time, a period apart — the sample after each is in
    /// the clock model before it is placed. (Before: the first two got the same time.) Measured
    /// against the emulator with `sensor stream` and `--unplug-every 3`: 10.0 ms between counters
    /// 0 and 1 after every connect.
    #[test]
    fn samples_of_one_burst_after_a_connect_are_a_period_apart() {
        let mut t = timer();
        let mut times = Vec::new();
        // Sample k leaves at 10k ms, is on the wire 2 ms, and is delivered at the next 16 ms flush.
        let arrivals = [16.0, 16.0, 32.0, 32.0, 48.0, 64.0, 64.0, 80.0];
        for (raw, ms) in arrivals.into_iter().enumerate() {
            let raw = raw as u16;
            if let Some((time, _)) = t.on_sample(Some(raw), at(ms), 23, raw) {
                times.push(time.acquired);
            }
        }
        let steps: Vec<f64> = times
            .windows(2)
            .map(|w| w[1].signed_nanos_since(w[0]) as f64 * 1e-6)
            .collect();
        assert_eq!(steps.len(), 6);
        // The lower envelope settles as the minimum delay shows (here a step of 6 ms once), but
        // no two samples share a time.
        for s in &steps {
            assert!((5.0..=15.0).contains(s), "steps {steps:?} ms");
        }
        assert!((steps[0] - 10.0).abs() < 1e-6, "steps {steps:?} ms");
    }
}
