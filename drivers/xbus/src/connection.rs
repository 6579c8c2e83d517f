//! The connection policy, sans-IO: which baud rates to try and in what order, when a rate is
//! wrong, and how long to wait before reconnecting.
//!
//! The port adapter ([`crate::port`], feature `port`) opens and reads; this module decides. It
//! looks only at what the session has heard, so every decision can be tested in virtual time:
//! - an attempt at a rate is wrong when, under autodetection, nothing intelligible came back —
//!   more than [`GARBAGE_BEFORE_NEXT_BAUD`] bytes without a frame (a device streaming at another
//!   rate sends garbage), or the handshake failed at its first step without one frame heard;
//! - the rate of the last connection that reached measurement is tried first next time;
//! - after a round of attempts the policy waits, doubling from `reconnect_min` to
//!   `reconnect_max`, and starts again at `reconnect_min` after a connection that streamed at
//!   least [`STABLE_SAMPLES`] samples: a device that comes back after a replug is reconnected
//!   quickly, and one that flaps (drops again within a few samples) is retried ever more slowly.

use crate::session::{Session, Step};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::time::Duration;

/// Baud rates tried by autodetection, most likely first.
pub const AUTODETECT_BAUDS: [u32; 8] = [
    115_200, 460_800, 230_400, 921_600, 57_600, 38_400, 19_200, 9_600,
];

/// Bytes of garbage, with no valid frame among them, after which autodetection moves on.
pub const GARBAGE_BEFORE_NEXT_BAUD: usize = 600;

/// Samples a connection must have streamed (1 s at 100 Hz) for its loss to restart the backoff.
pub const STABLE_SAMPLES: u64 = 100;

/// Baud rate: fixed, or found by trying [`AUTODETECT_BAUDS`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Baud {
    Auto,
    Fixed(u32),
}

/// Stop bits: MTi/MTx devices made before 2008 need two.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum StopBits {
    One,
    Two,
}

/// Where and how to open the port.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PortSettings {
    pub path: PathBuf,
    pub baud: Baud,
    pub stop_bits: StopBits,
    /// First and longest wait between reconnection attempts.
    pub reconnect_min: Duration,
    pub reconnect_max: Duration,
}

impl PortSettings {
    pub fn new(path: impl Into<PathBuf>) -> PortSettings {
        PortSettings {
            path: path.into(),
            baud: Baud::Auto,
            stop_bits: StopBits::One,
            reconnect_min: Duration::from_millis(100),
            reconnect_max: Duration::from_millis(500),
        }
    }
}

/// Why a connection attempt ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Ended {
    /// The driver was asked to stop.
    Shutdown,
    /// Nothing intelligible was heard at this baud rate: try the next.
    WrongBaud,
    /// The line closed or the session failed.
    Lost,
}

/// What to do after an attempt.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Next {
    /// Try the next rate of this round at once.
    NextBaud,
    /// End the round: wait [`ConnectionPolicy::backoff`], then start a new one.
    Wait,
    Stop,
}

/// One connection attempt at one rate: what has been heard since it opened.
#[derive(Clone, Copy, Debug)]
pub struct Attempt {
    pub baud: u32,
    frames_at_open: u64,
    samples_at_open: u64,
    bytes_heard: usize,
}

impl Attempt {
    /// Bytes arrived on this attempt's line.
    pub fn received(&mut self, bytes: usize) {
        self.bytes_heard += bytes;
    }
}

/// The policy's state across attempts. See the module documentation.
#[derive(Clone, Debug)]
pub struct ConnectionPolicy {
    baud: Baud,
    reconnect_min: Duration,
    reconnect_max: Duration,
    backoff: Duration,
    last_good_baud: Option<u32>,
}

impl ConnectionPolicy {
    pub fn new(settings: &PortSettings) -> ConnectionPolicy {
        ConnectionPolicy {
            baud: settings.baud,
            reconnect_min: settings.reconnect_min,
            reconnect_max: settings.reconnect_max,
            backoff: settings.reconnect_min,
            last_good_baud: None,
        }
    }

    /// The rates to try in the next round, in order.
    pub fn bauds(&self) -> Vec<u32> {
        match self.baud {
            Baud::Fixed(b) => vec![b],
            Baud::Auto => {
                let mut v: Vec<u32> = self.last_good_baud.into_iter().collect();
                v.extend(
                    AUTODETECT_BAUDS
                        .iter()
                        .filter(|&&b| Some(b) != self.last_good_baud),
                );
                v
            }
        }
    }

    /// An attempt at `baud` starts with the session as it is now (just opened).
    pub fn attempt(&self, baud: u32, session: &Session) -> Attempt {
        Attempt {
            baud,
            frames_at_open: session.stats().decoder.frames,
            samples_at_open: session.stats().samples,
            bytes_heard: 0,
        }
    }

    /// Whether the attempt is over, from what its session has heard; call after every input.
    pub fn check(&mut self, attempt: &Attempt, session: &Session) -> Option<Ended> {
        let heard = session.stats().decoder.frames > attempt.frames_at_open;
        let auto = self.baud == Baud::Auto;
        if session.has_failed() {
            let at_first_step = session.awaiting().is_none_or(|s| s == Step::EnterConfig);
            return Some(if !heard && at_first_step && auto {
                Ended::WrongBaud
            } else {
                Ended::Lost
            });
        }
        if session.is_measuring() {
            self.last_good_baud = Some(attempt.baud);
        }
        // A device streaming at another rate sends garbage: no need to wait out the
        // handshake's timeouts to know.
        if auto && !heard && attempt.bytes_heard > GARBAGE_BEFORE_NEXT_BAUD {
            return Some(Ended::WrongBaud);
        }
        None
    }

    /// `attempt` ended: what to do next.
    pub fn ended(&mut self, ended: Ended, attempt: &Attempt, session: &Session) -> Next {
        match ended {
            Ended::Shutdown => Next::Stop,
            Ended::WrongBaud => Next::NextBaud,
            Ended::Lost => {
                // A device that streamed on this connection comes back quickly after a replug;
                // samples of earlier connections say nothing about this one.
                if session.stats().samples - attempt.samples_at_open >= STABLE_SAMPLES {
                    self.backoff = self.reconnect_min;
                }
                Next::Wait
            }
        }
    }

    /// The port could not be opened: wait before the next round.
    pub fn open_failed(&mut self) -> Next {
        Next::Wait
    }

    /// How long to wait before the next round; each call doubles the next wait, up to
    /// `reconnect_max`.
    pub fn backoff(&mut self) -> Duration {
        let wait = self.backoff;
        self.backoff = (self.backoff * 2).min(self.reconnect_max);
        wait
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session::{LinkEvent, SessionConfig};
    use freehand_clock::HostTime;

    fn settings(baud: Baud) -> PortSettings {
        PortSettings {
            baud,
            ..PortSettings::new("/dev/null")
        }
    }

    fn opened_session() -> (Session, HostTime) {
        let at = HostTime::from_nanos(1_000_000_000);
        let mut session = Session::new(SessionConfig::default());
        session.handle(&LinkEvent::Opened { at, baud: 115_200 });
        (session, at)
    }

    /// Fires the session's timers in virtual time until it fails or `limit` passes.
    fn run_timers(session: &mut Session, from: HostTime, limit: Duration) {
        let end = from + limit;
        while let Some(t) = session.poll_timeout() {
            if t > end || session.has_failed() {
                break;
            }
            session.handle(&LinkEvent::Timer { at: t });
            while session.poll_event().is_some() {}
            session.poll_transmit(&mut Vec::new());
        }
    }

    #[test]
    fn autodetection_tries_every_rate_and_a_fixed_rate_alone() {
        assert_eq!(
            ConnectionPolicy::new(&settings(Baud::Auto)).bauds(),
            AUTODETECT_BAUDS.to_vec()
        );
        assert_eq!(
            ConnectionPolicy::new(&settings(Baud::Fixed(57_600))).bauds(),
            vec![57_600]
        );
    }

    #[test]
    fn garbage_without_a_frame_means_the_wrong_rate_only_under_autodetection() {
        for (baud, expected) in [
            (Baud::Auto, Some(Ended::WrongBaud)),
            (Baud::Fixed(115_200), None),
        ] {
            let mut policy = ConnectionPolicy::new(&settings(baud));
            let (mut session, at) = opened_session();
            let mut attempt = policy.attempt(115_200, &session);
            // Bytes with no preamble: the decoder finds no frame in them.
            let garbage = [0x13u8; 100];
            for k in 0..7 {
                session.handle(&LinkEvent::Received {
                    at: at + Duration::from_millis(k),
                    bytes: &garbage,
                });
                attempt.received(garbage.len());
            }
            assert_eq!(policy.check(&attempt, &session), expected, "{baud:?}");
        }
    }

    #[test]
    fn a_silent_line_is_the_wrong_rate_under_autodetection_and_lost_at_a_fixed_rate() {
        for (baud, expected) in [
            (Baud::Auto, Ended::WrongBaud),
            (Baud::Fixed(115_200), Ended::Lost),
        ] {
            let mut policy = ConnectionPolicy::new(&settings(baud));
            let (mut session, at) = opened_session();
            let attempt = policy.attempt(115_200, &session);
            assert_eq!(policy.check(&attempt, &session), None);
            run_timers(&mut session, at, Duration::from_secs(30));
            assert!(session.has_failed(), "the handshake times out");
            assert_eq!(policy.check(&attempt, &session), Some(expected), "{baud:?}");
        }
    }

    #[test]
    fn backoff_doubles_to_its_limit_and_restarts_after_streaming() {
        let mut s = settings(Baud::Auto);
        s.reconnect_min = Duration::from_millis(100);
        s.reconnect_max = Duration::from_millis(500);
        let mut policy = ConnectionPolicy::new(&s);
        let waits: Vec<u64> = (0..5)
            .map(|_| policy.backoff().as_millis() as u64)
            .collect();
        assert_eq!(waits, [100, 200, 400, 500, 500]);
        // A session that never streamed keeps the long wait.
        let (session, _) = opened_session();
        let attempt = policy.attempt(115_200, &session);
        assert_eq!(policy.ended(Ended::Lost, &attempt, &session), Next::Wait);
        assert_eq!(policy.backoff(), Duration::from_millis(500));
        assert_eq!(
            policy.ended(Ended::WrongBaud, &attempt, &session),
            Next::NextBaud
        );
        assert_eq!(
            policy.ended(Ended::Shutdown, &attempt, &session),
            Next::Stop
        );
    }

    #[cfg(feature = "emulator")]
    #[test]
    fn the_rate_that_reached_measurement_is_tried_first_and_streaming_resets_the_backoff() {
        use crate::emulator::{
            DeviceSpec, LineFaults, LinkTiming, NoObserver, ProbeWobble, StoredSettings,
            VirtualLink, VirtualMt9b,
        };
        let at = HostTime::from_nanos(1_000_000_000);
        let spec = DeviceSpec {
            settings: StoredSettings {
                baud_code: crate::message::baud_code(460_800).expect("a rate"),
                ..StoredSettings::default()
            },
            ..DeviceSpec::default()
        };
        let mut device = VirtualMt9b::new(spec, Box::new(ProbeWobble::default()), at);
        device.power_on(at);
        let mut policy = ConnectionPolicy::new(&settings(Baud::Auto));
        for _ in 0..3 {
            policy.backoff();
        }
        let session = Session::new(SessionConfig::default());
        let mut link = VirtualLink::open(
            device,
            session,
            LineFaults::new(0.0, 0.0, 1),
            LinkTiming::coarse(),
            at,
            1,
            &mut NoObserver,
        );
        let attempt = policy.attempt(460_800, &link.session);
        link.run_until(at + Duration::from_secs(2), &mut NoObserver, |_| {});
        assert!(link.session.is_measuring());
        assert_eq!(policy.check(&attempt, &link.session), None);
        assert_eq!(policy.bauds()[0], 460_800);
        assert_eq!(policy.bauds().len(), AUTODETECT_BAUDS.len());
        // The device falls silent: the session sees the stall, the attempt is lost (not a wrong
        // rate: frames were heard), and the reconnection comes quickly.
        link.device.power_off();
        link.run_until(at + Duration::from_secs(6), &mut NoObserver, |_| {});
        assert_eq!(policy.check(&attempt, &link.session), Some(Ended::Lost));
        assert_eq!(
            policy.ended(Ended::Lost, &attempt, &link.session),
            Next::Wait
        );
        assert_eq!(policy.backoff(), Duration::from_millis(100));
        // The next connections stream nothing (a flapping device): the session's earlier
        // samples do not keep the wait at its minimum.
        for expected in [200, 400, 500] {
            let again = policy.attempt(460_800, &link.session);
            assert_eq!(policy.ended(Ended::Lost, &again, &link.session), Next::Wait);
            assert_eq!(policy.backoff(), Duration::from_millis(expected));
        }
    }
}
