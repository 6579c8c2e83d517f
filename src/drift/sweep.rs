//! Sweep boundaries, from the tracked motion: the probe moving starts a sweep, stillness for
//! longer than a configured time ends it; an explicit start or end request (the daemon's) overrides
//! both — a sweep started by request ends only by request.
//!
//! Speed is the elevational displacement over a sliding time window (robust to the tracker's
//! frame-to-frame jitter, which a frame-to-frame difference would read as motion). Streaming,
//! allocation-free after construction (the window is a ring of fixed capacity).

use std::collections::VecDeque;

/// When the probe counts as moving or still.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SweepConfig {
    /// Speed above which the probe moves (mm/s of elevation).
    pub moving_mm_s: f64,
    /// Stillness longer than this ends a sweep (s).
    pub still_for_s: f64,
    /// The window the speed is measured over (s).
    pub window_s: f64,
}

impl Default for SweepConfig {
    fn default() -> Self {
        SweepConfig {
            moving_mm_s: 0.5,
            still_for_s: 1.0,
            window_s: 0.3,
        }
    }
}

/// A boundary at the frame just pushed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SweepEvent {
    /// A sweep starts at this frame.
    Started,
    /// The sweep ended: its last frame is the last moving one before the stillness.
    Ended { last_frame: u64 },
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum State {
    Idle,
    /// In a sweep started by motion; `still_since` the time of the first still frame.
    Sweeping {
        still_since: Option<f64>,
        last_moving: u64,
    },
    /// In a sweep started by request: only a request ends it.
    Requested,
}

/// The sweep-boundary detector. See the module documentation.
pub struct SweepBoundaries {
    config: SweepConfig,
    window: VecDeque<(f64, f64)>,
    state: State,
    frame: u64,
    speed_mm_s: Option<f64>,
}

impl SweepBoundaries {
    pub fn new(config: SweepConfig) -> SweepBoundaries {
        SweepBoundaries {
            config,
            // Frame rates up to 1 kHz over the window.
            window: VecDeque::with_capacity((config.window_s * 1000.0).ceil() as usize + 2),
            state: State::Idle,
            frame: 0,
            speed_mm_s: None,
        }
    }

    /// As new (a reset), its buffer kept.
    pub fn restart(&mut self) {
        self.window.clear();
        self.state = State::Idle;
        self.frame = 0;
        self.speed_mm_s = None;
    }

    /// The elevational speed over the window at the last frame (mm/s, unsigned); `None` until
    /// the window spans half its length.
    pub fn speed_mm_s(&self) -> Option<f64> {
        self.speed_mm_s
    }

    /// Frames pushed so far (the next frame's number in [`SweepEvent::Ended`]).
    pub fn frames(&self) -> u64 {
        self.frame
    }

    /// True while a sweep is on.
    pub fn in_sweep(&self) -> bool {
        self.state != State::Idle
    }

    /// The next frame, at `time_s`, with its accumulated elevation (mm).
    pub fn push(&mut self, time_s: f64, elevation_mm: f64) -> Option<SweepEvent> {
        let frame = self.frame;
        self.frame += 1;
        while self
            .window
            .front()
            .is_some_and(|&(t, _)| time_s - t > self.config.window_s)
        {
            self.window.pop_front();
        }
        if self.window.len() == self.window.capacity() {
            self.window.pop_front();
        }
        self.window.push_back((time_s, elevation_mm));
        let (t0, z0) = *self.window.front().expect("just pushed");
        // Until the window spans half its length, jitter over a frame or two would read as speed.
        let span = time_s - t0;
        self.speed_mm_s =
            (span >= 0.5 * self.config.window_s).then(|| ((elevation_mm - z0) / span).abs());
        let moving = self.speed_mm_s.is_some_and(|v| v > self.config.moving_mm_s);
        match self.state {
            State::Requested => None,
            State::Idle if moving => {
                self.state = State::Sweeping {
                    still_since: None,
                    last_moving: frame,
                };
                Some(SweepEvent::Started)
            }
            State::Idle => None,
            State::Sweeping { .. } if moving => {
                self.state = State::Sweeping {
                    still_since: None,
                    last_moving: frame,
                };
                None
            }
            State::Sweeping {
                still_since,
                last_moving,
            } => {
                let since = still_since.unwrap_or(time_s);
                if time_s - since >= self.config.still_for_s {
                    self.state = State::Idle;
                    Some(SweepEvent::Ended {
                        last_frame: last_moving,
                    })
                } else {
                    self.state = State::Sweeping {
                        still_since: Some(since),
                        last_moving,
                    };
                    None
                }
            }
        }
    }

    /// A request to start a sweep at the next frame (ends the current one first, if any: its
    /// last frame is the last pushed). Returns the end of the current sweep, if there was one.
    pub fn request_start(&mut self) -> Option<SweepEvent> {
        let ended = self.request_end();
        self.state = State::Requested;
        ended
    }

    /// A request to end the current sweep at the last pushed frame.
    pub fn request_end(&mut self) -> Option<SweepEvent> {
        let was = self.state;
        self.state = State::Idle;
        (was != State::Idle && self.frame > 0).then(|| SweepEvent::Ended {
            last_frame: self.frame - 1,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 30 frames/s: still for 1 s, a 2 s sweep at 5 mm/s, still for 2 s, a 1 s sweep back, with
    /// 0.02 mm of tracker jitter.
    fn track() -> Vec<(f64, f64)> {
        let mut z = 0.0;
        (0..210)
            .map(|k| {
                let t = k as f64 / 30.0;
                let v = match t {
                    t if (1.0..3.0).contains(&t) => 5.0,
                    t if (5.0..6.0).contains(&t) => -5.0,
                    _ => 0.0,
                };
                z += v / 30.0;
                (t, z + 0.02 * (k as f64 * 2.1).sin())
            })
            .collect()
    }

    #[test]
    fn motion_starts_a_sweep_and_stillness_ends_it() {
        let mut b = SweepBoundaries::new(SweepConfig::default());
        let events: Vec<(usize, SweepEvent)> = track()
            .iter()
            .enumerate()
            .filter_map(|(k, &(t, z))| b.push(t, z).map(|e| (k, e)))
            .collect();
        assert_eq!(events.len(), 3, "{events:?}");
        // Started within the first 0.3 s of motion (frame 30 is at 1 s).
        assert_eq!(events[0].1, SweepEvent::Started);
        assert!((30..40).contains(&events[0].0), "{events:?}");
        // Ended 1 s into the stillness, the last moving frame near 3 s (frame 90).
        match events[1] {
            (k, SweepEvent::Ended { last_frame }) => {
                assert!((85..100).contains(&last_frame), "{events:?}");
                assert!((120..135).contains(&k), "{events:?}");
            }
            e => panic!("{e:?}"),
        }
        assert_eq!(events[2].1, SweepEvent::Started);
        assert!((150..160).contains(&events[2].0), "{events:?}");
        assert!(
            b.in_sweep(),
            "the last sweep's stillness is shorter than 1 s"
        );
    }

    #[test]
    fn a_requested_sweep_ignores_stillness_and_ends_by_request() {
        let mut b = SweepBoundaries::new(SweepConfig::default());
        assert_eq!(b.request_start(), None);
        for k in 0..90 {
            assert_eq!(b.push(k as f64 / 30.0, 0.0), None, "still, but requested");
        }
        assert!(b.in_sweep());
        assert_eq!(b.request_end(), Some(SweepEvent::Ended { last_frame: 89 }));
        assert!(!b.in_sweep());
        assert_eq!(b.request_end(), None);
    }

    #[test]
    fn pushing_allocates_nothing() {
        let mut b = SweepBoundaries::new(SweepConfig::default());
        let track = track();
        let info = allocation_counter::measure(|| {
            for &(t, z) in &track {
                b.push(t, z);
            }
        });
        assert_eq!(info.count_total, 0);
    }
}
