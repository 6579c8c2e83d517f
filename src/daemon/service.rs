//! The daemon as a systemd service: readiness, a status line and the watchdog, over systemd's
//! notify protocol (`sd-notify`; no libsystemd). Outside systemd (no `NOTIFY_SOCKET`) every call
//! does nothing.
//!
//! The watchdog is fed from the pipeline's liveness, not from a timer: each frame-path stage
//! (rf, track, publish) counts the turns of its loop, which turns at least every 100 ms even
//! with nothing to do, and `WATCHDOG=1` goes out only when every one of them has turned since
//! the last ping. A stuck stage therefore stops the pings, and systemd restarts the daemon after
//! `WatchdogSec`. The finish thread is left out: it runs at `SCHED_IDLE` and may rightly wait
//! for seconds on a saturated machine, and a stuck finish thread delays no frame (closed sweeps
//! are then finished on the tracking stage).

use std::time::Duration;

/// The frame-path stages' turn counters as last seen, and what systemd asked for.
pub struct Service {
    watchdog: Option<Duration>,
    last_turns: Option<[u64; 3]>,
}

/// The frame-path stages, in the order of [`Service::check`]'s turn counts.
pub const STAGES: [&str; 3] = ["rf", "track", "publish"];

impl Service {
    /// Reads what systemd set (`WATCHDOG_USEC` for this process), leaving the environment as is.
    pub fn from_environment() -> Service {
        let mut usec = 0;
        let watchdog =
            sd_notify::watchdog_enabled(false, &mut usec).then(|| Duration::from_micros(usec));
        Service {
            watchdog,
            last_turns: None,
        }
    }

    /// How often to check the pipeline and ping: half the watchdog's timeout (systemd's advice),
    /// or `None` without a watchdog.
    pub fn ping_interval(&self) -> Option<Duration> {
        self.watchdog.map(|w| w / 2)
    }

    /// READY=1: configuration, calibration and curves loaded, the publishers up (the sensor and
    /// the digitiser may still be connecting: their state is in the status line).
    pub fn ready(&self, status: &str) {
        notify(&[
            sd_notify::NotifyState::Ready,
            sd_notify::NotifyState::Status(status),
        ]);
    }

    /// STATUS=: the live state, one line.
    pub fn status(&self, status: &str) {
        notify(&[sd_notify::NotifyState::Status(status)]);
    }

    /// STOPPING=1.
    pub fn stopping(&self) {
        notify(&[sd_notify::NotifyState::Stopping]);
    }

    /// Given the frame-path stages' turn counts now: WATCHDOG=1 when every stage has turned
    /// since the last check (the first check only records them). Returns the stages that did
    /// not turn.
    pub fn check(&mut self, turns: [u64; 3]) -> Vec<&'static str> {
        let stuck = stuck_stages(self.last_turns, turns);
        self.last_turns = Some(turns);
        if stuck.is_empty() && self.watchdog.is_some() {
            notify(&[sd_notify::NotifyState::Watchdog]);
        }
        stuck
    }
}

/// The stages whose turn count has not moved from `last` to `now` (none on the first look).
fn stuck_stages(last: Option<[u64; 3]>, now: [u64; 3]) -> Vec<&'static str> {
    match last {
        None => Vec::new(),
        Some(last) => STAGES
            .iter()
            .zip(last.iter().zip(&now))
            .filter(|(_, (a, b))| a == b)
            .map(|(s, _)| *s)
            .collect(),
    }
}

fn notify(states: &[sd_notify::NotifyState]) {
    if let Err(e) = sd_notify::notify(false, states) {
        tracing::warn!(error = %e, "systemd notification not sent");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stage_that_does_not_turn_is_named_and_stops_the_ping() {
        assert!(stuck_stages(None, [0, 0, 0]).is_empty());
        assert!(stuck_stages(Some([1, 2, 3]), [2, 3, 4]).is_empty());
        assert_eq!(stuck_stages(Some([1, 2, 3]), [2, 2, 4]), ["track"]);
        assert_eq!(stuck_stages(Some([1, 2, 3]), [1, 2, 3]), STAGES);
    }
}
