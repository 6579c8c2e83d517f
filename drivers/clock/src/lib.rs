//! Host time and device clock models, shared by freehand's drivers.
//!
//! This crate owns two things:
//! - [`HostTime`]: an instant on the host's `CLOCK_MONOTONIC`, in integer nanoseconds. It is the one
//!   timeline every stream is put on; other processes on the cart (the digitiser's producer, the
//!   subscribers) read the same clock, so the raw nanosecond value is meaningful across processes.
//! - [`ClockModel`]: maps a device's tick counter onto host time from `(ticks, arrival)` pairs.

mod model;

pub use model::{ClockFit, ClockModel};

use serde::{Deserialize, Serialize};
use std::fmt;
use std::ops::{Add, Sub};
use std::time::Duration;

/// An instant on the host's `CLOCK_MONOTONIC`, in nanoseconds since its (boot-time) origin.
///
/// A distinct type, not a bare integer, so that a device tick count or a duration cannot be passed
/// where a host instant is meant.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct HostTime(u64);

impl HostTime {
    /// The current host monotonic time.
    pub fn now() -> HostTime {
        // CLOCK_MONOTONIC cannot fail on Linux for a valid clock id; if it ever did, the origin
        // is the only safe answer that keeps time monotonic-looking for callers.
        let ts = nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC)
            .unwrap_or_else(|_| nix::sys::time::TimeSpec::new(0, 0));
        HostTime(ts.tv_sec() as u64 * 1_000_000_000 + ts.tv_nsec() as u64)
    }

    pub const fn from_nanos(ns: u64) -> HostTime {
        HostTime(ns)
    }

    pub const fn as_nanos(self) -> u64 {
        self.0
    }

    /// Seconds since the clock's origin, for reports.
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-9
    }

    /// `self - earlier`, or zero when `earlier` is later.
    pub fn saturating_duration_since(self, earlier: HostTime) -> Duration {
        Duration::from_nanos(self.0.saturating_sub(earlier.0))
    }

    /// Signed difference `self - other` in nanoseconds.
    pub fn signed_nanos_since(self, other: HostTime) -> i64 {
        self.0 as i64 - other.0 as i64
    }

    /// Shifts by a signed number of nanoseconds, saturating at the origin.
    pub fn offset_nanos(self, ns: i64) -> HostTime {
        HostTime(self.0.saturating_add_signed(ns))
    }
}

impl Add<Duration> for HostTime {
    type Output = HostTime;
    fn add(self, d: Duration) -> HostTime {
        HostTime(self.0.saturating_add(d.as_nanos() as u64))
    }
}

impl Sub<Duration> for HostTime {
    type Output = HostTime;
    fn sub(self, d: Duration) -> HostTime {
        HostTime(self.0.saturating_sub(d.as_nanos() as u64))
    }
}

impl fmt::Display for HostTime {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}.{:09}s",
            self.0 / 1_000_000_000,
            self.0 % 1_000_000_000
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn now_is_monotonic_and_arithmetic_saturates() {
        let a = HostTime::now();
        let b = HostTime::now();
        assert!(b >= a);
        let t = HostTime::from_nanos(5);
        assert_eq!((t - Duration::from_nanos(10)).as_nanos(), 0);
        assert_eq!(t.offset_nanos(-10).as_nanos(), 0);
        assert_eq!(t.offset_nanos(10).as_nanos(), 15);
        assert_eq!(
            HostTime::from_nanos(1_500_000_000).to_string(),
            "1.500000000s"
        );
    }
}
