//! Sample timing: the device's 16-bit sample counter unwrapped, dropped samples counted, and the
//! acquisition time of each sample estimated on the host clock.
//!
//! The arrival time of a sample is when its last byte reached the host. Before it went through the
//! clock model it is moved back by the message's time on the wire (10 bits per byte at the line's
//! baud rate), so that the model's lower envelope sits on the device's send time. The remaining
//! constant (the device's internal latency) is what the temporal calibration measures.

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

/// Per-connection sample timing. See the module documentation.
#[derive(Clone, Debug)]
pub struct SampleTimer {
    period_ns: f64,
    wire_ns_per_byte: f64,
    clock: ClockModel,
    last: Option<(u16, u64, HostTime)>,
    dropped: u64,
    duplicates: u64,
}

/// What the timer made of one sample.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Timed {
    Sample(SampleTime),
    /// The counter repeated: the same sample again (counted, not emitted).
    Duplicate,
}

impl SampleTimer {
    /// `period_ns`: the configured output period; `window`: pairs the clock model keeps.
    pub fn new(period_ns: f64, window: usize) -> SampleTimer {
        SampleTimer {
            period_ns,
            wire_ns_per_byte: 0.0,
            clock: ClockModel::new(period_ns, window),
            last: None,
            dropped: 0,
            duplicates: 0,
        }
    }

    /// A new connection: the device counter restarts, the clock is fitted anew.
    pub fn restart(&mut self, baud: u32) {
        self.wire_ns_per_byte = if baud > 0 { 10.0e9 / baud as f64 } else { 0.0 };
        self.clock.reset();
        self.last = None;
    }

    /// Samples lost between received ones (counter gaps), over every connection.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    pub fn duplicates(&self) -> u64 {
        self.duplicates
    }

    /// Device clock rate error in ppm, once fitted.
    pub fn rate_error_ppm(&self) -> Option<f64> {
        self.clock.fit().map(|f| f.rate_error_ppm(self.period_ns))
    }

    /// Times a sample with device counter `raw` (if the output carries one) whose message of
    /// `frame_len` bytes finished arriving at `arrival`.
    pub fn on_sample(&mut self, raw: Option<u16>, arrival: HostTime, frame_len: usize) -> Timed {
        let counter = match self.last {
            None => raw.unwrap_or(0) as u64,
            Some((last_raw, last_counter, last_arrival)) => {
                // Samples the elapsed host time says have passed; the unwrapped step is the one
                // congruent to the counter's step (mod 65536) closest to it, so a stall longer
                // than a counter wrap is still counted right.
                let elapsed = arrival.signed_nanos_since(last_arrival).max(0) as f64;
                let expected = (elapsed / self.period_ns).round() as i64;
                let step = match raw {
                    Some(raw) => {
                        let modular = raw.wrapping_sub(last_raw) as i64;
                        let wraps = ((expected - modular) as f64 / 65536.0).round().max(0.0) as i64;
                        modular + 65536 * wraps
                    }
                    None => expected.max(1),
                };
                if step == 0 {
                    self.duplicates += 1;
                    return Timed::Duplicate;
                }
                self.dropped += step as u64 - 1;
                last_counter + step as u64
            }
        };
        let raw_now = raw.unwrap_or(counter as u16);
        self.last = Some((raw_now, counter, arrival));
        let sent = arrival.offset_nanos(-((frame_len as f64 * self.wire_ns_per_byte) as i64));
        let acquired = self.clock.push(counter, sent);
        Timed::Sample(SampleTime {
            counter,
            arrival,
            acquired,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(ms: f64) -> HostTime {
        HostTime::from_nanos((1e9 + ms * 1e6) as u64)
    }

    #[test]
    fn counter_unwraps_past_65535_and_counts_drops() {
        let mut t = SampleTimer::new(10e6, 100);
        t.restart(115_200);
        let mut counters = Vec::new();
        let mut ms = 0.0;
        for raw in [65533u16, 65534, 65535, 0, 1, 4, 5] {
            if raw == 4 {
                ms += 20.0;
            }
            if let Timed::Sample(s) = t.on_sample(Some(raw), at(ms), 23) {
                counters.push(s.counter);
                assert!(s.acquired <= s.arrival);
            }
            ms += 10.0;
        }
        assert_eq!(counters, [65533, 65534, 65535, 65536, 65537, 65540, 65541]);
        assert_eq!(t.dropped(), 2);
        assert_eq!(t.on_sample(Some(5), at(ms), 23), Timed::Duplicate);
        assert_eq!(t.duplicates(), 1);
    }

    #[test]
    fn stall_longer_than_a_wrap_is_counted() {
        let mut t = SampleTimer::new(10e6, 100);
        t.restart(115_200);
        t.on_sample(Some(100), at(0.0), 23);
        // 70000 samples later (700 s), the counter reads (100 + 70000) mod 65536.
        let raw = ((100 + 70_000) % 65_536) as u16;
        match t.on_sample(Some(raw), at(700_000.0), 23) {
            Timed::Sample(s) => assert_eq!(s.counter, 70_100),
            other => panic!("{other:?}"),
        }
        assert_eq!(t.dropped(), 69_999);
    }

    #[test]
    fn wire_time_is_removed_before_the_clock_model() {
        let mut t = SampleTimer::new(10e6, 100);
        t.restart(115_200);
        // 23 bytes at 115200 baud: 1.9965 ms on the wire.
        let Timed::Sample(s) = t.on_sample(Some(0), at(0.0), 23) else {
            panic!()
        };
        let on_wire = s.arrival.signed_nanos_since(s.acquired);
        assert!((on_wire - 1_996_528).abs() < 10, "{on_wire}");
    }
}
