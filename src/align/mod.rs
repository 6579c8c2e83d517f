//! The aligner: a pose stream's samples (the MT9-B's orientations, or a tracker's poses) on the
//! host clock, looked up at each RF frame's acquisition time.
//!
//! A stream's samples are shifted by its temporal-calibration offset (added to the stream's
//! timestamps, DESIGN.md) and kept in a ring of fixed capacity. At a frame's time the aligner
//! interpolates between the two samples around it (SLERP for rotations). When the sample after
//! the frame has not arrived yet, the caller may wait for it — but only until a deadline
//! (`max_wait` after the frame's time): then the newest samples are extrapolated and flagged, so
//! the frame path never stalls on a late or unplugged sensor. A stream silent for longer than
//! `missing_after` is missing: no value, flagged. An extrapolated frame is looked up again once
//! its window has come ([`Aligner::refined`]): its later revisions use the interpolated value.
//!
//! Sans-IO and allocation-free after construction: the caller pushes samples and asks for frames
//! with the current time; it decides how to wait.

use freehand_clock::HostTime;
use nalgebra::{Isometry3, UnitQuaternion};
use std::collections::VecDeque;
use std::time::Duration;

/// A value that can be interpolated between two samples (u in [0, 1]) and extrapolated past
/// them (u > 1).
pub trait Interpolate: Copy {
    fn interpolate(&self, to: &Self, u: f64) -> Self;

    /// A fit through `(time s, value)` samples around a time, evaluated at `t` among them, that
    /// averages their noise and keeps the motion's curvature; `None` where the type has none
    /// (the aligner interpolates instead).
    fn local_fit<I>(_samples: I, _t: f64) -> Option<Self>
    where
        I: Iterator<Item = (f64, Self)> + Clone,
    {
        None
    }

    /// A straight line through `(time s, value)` samples, evaluated at `t` past them: a curve
    /// would carry its noise further when extrapolated. `None` where the type has none.
    fn line_fit<I>(_samples: I, _t: f64) -> Option<Self>
    where
        I: Iterator<Item = (f64, Self)> + Clone,
    {
        None
    }
}

impl Interpolate for UnitQuaternion<f64> {
    fn local_fit<I>(samples: I, t: f64) -> Option<Self>
    where
        I: Iterator<Item = (f64, Self)> + Clone,
    {
        crate::orientation::local_quadratic_fit(samples, t)
    }

    fn line_fit<I>(samples: I, t: f64) -> Option<Self>
    where
        I: Iterator<Item = (f64, Self)> + Clone,
    {
        crate::orientation::local_linear_fit(samples, t)
    }

    fn interpolate(&self, to: &Self, u: f64) -> Self {
        // Along the shorter arc: q and −q are the same rotation.
        let to = if self.coords.dot(&to.coords) < 0.0 {
            UnitQuaternion::new_unchecked(-to.into_inner())
        } else {
            *to
        };
        let delta = self.rotation_to(&to);
        *self * UnitQuaternion::from_scaled_axis(delta.scaled_axis() * u)
    }
}

impl Interpolate for Isometry3<f64> {
    fn interpolate(&self, to: &Self, u: f64) -> Self {
        let t = self.translation.vector + (to.translation.vector - self.translation.vector) * u;
        Isometry3::from_parts(t.into(), self.rotation.interpolate(&to.rotation, u))
    }
}

/// Past the newest sample, the samples this far back from it are fitted and extrapolated
/// (see `Aligner::beyond`).
pub const EXTRAPOLATION_SPAN: Duration = Duration::from_millis(250);

/// How the aligner waits and when a stream counts as missing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AlignConfig {
    /// The stream's temporal-calibration offset, added to its timestamps.
    pub offset: Duration,
    /// The sign of `offset` (a `Duration` is not negative).
    pub offset_negative: bool,
    /// How long after a frame's time the sample after it may still be waited for (one sample
    /// period plus the USB-serial latency), beyond the stream's own lag. Zero: never wait (the
    /// orientation at a frame whose next sample has not come is extrapolated at once).
    pub max_wait: Duration,
    /// Extrapolate at most this far past the last sample; beyond, the stream is missing.
    pub missing_after: Duration,
    /// Half-width of the window of samples fitted around a frame's time (zero: interpolate
    /// between the two samples around it). A frame waits for the window's last sample too.
    pub smoothing: Duration,
    /// Samples kept.
    pub capacity: usize,
}

impl AlignConfig {
    /// `offset_s`: the temporal calibration's offset of this stream, seconds.
    pub fn new(offset_s: f64, max_wait: Duration, missing_after: Duration) -> AlignConfig {
        AlignConfig {
            offset: Duration::from_secs_f64(offset_s.abs()),
            offset_negative: offset_s < 0.0,
            max_wait,
            missing_after,
            smoothing: Duration::ZERO,
            capacity: 256,
        }
    }

    fn shifted(&self, t: HostTime) -> HostTime {
        let ns = self.offset.as_nanos() as i64;
        t.offset_nanos(if self.offset_negative { -ns } else { ns })
    }
}

/// A stream's value at a frame's time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Aligned<T> {
    /// Between two samples.
    Interpolated(T),
    /// Past the last sample (it had not arrived by the deadline), or before the first.
    Extrapolated(T),
    /// No sample within `missing_after` of the frame.
    Missing,
}

impl<T: Copy> Aligned<T> {
    pub fn value(&self) -> Option<T> {
        match *self {
            Aligned::Interpolated(v) | Aligned::Extrapolated(v) => Some(v),
            Aligned::Missing => None,
        }
    }
}

/// What to do with a frame now.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Decision<T> {
    Ready(Aligned<T>),
    /// The sample after the frame may still come: ask again at this time at the latest.
    WaitUntil(HostTime),
}

/// The aligner of one stream. See the module documentation.
pub struct Aligner<T> {
    config: AlignConfig,
    /// (time on the frames' timeline, value), in time order.
    samples: VecDeque<(HostTime, T)>,
    out_of_order: u64,
}

impl<T: Interpolate> Aligner<T> {
    pub fn new(config: AlignConfig) -> Aligner<T> {
        let capacity = config.capacity.max(2);
        Aligner {
            config,
            samples: VecDeque::with_capacity(capacity),
            out_of_order: 0,
        }
    }

    /// A sample acquired at `acquired` (the stream's own host-clock estimate).
    pub fn push(&mut self, acquired: HostTime, value: T) {
        let t = self.config.shifted(acquired);
        if self.samples.back().is_some_and(|&(last, _)| t <= last) {
            // A restarted device clock can step back; the older samples no longer describe it.
            if self.samples.back().is_some_and(|&(last, _)| t < last) {
                self.out_of_order += 1;
                self.samples.clear();
            } else {
                return;
            }
        }
        if self.samples.len() == self.samples.capacity() {
            self.samples.pop_front();
        }
        self.samples.push_back((t, value));
    }

    /// The newest sample's time on the frames' timeline.
    pub fn newest(&self) -> Option<HostTime> {
        self.samples.back().map(|&(t, _)| t)
    }

    /// Samples that went back in time (each cleared the ring).
    pub fn out_of_order(&self) -> u64 {
        self.out_of_order
    }

    /// Forgets every sample (a reset).
    pub fn clear(&mut self) {
        self.samples.clear();
    }

    /// The stream at `frame` (a frame's acquisition time), given the time `now`.
    pub fn align(&self, frame: HostTime, now: HostTime) -> Decision<T> {
        let after = self.samples.partition_point(|&(t, _)| t <= frame);
        let missing_after = self.config.missing_after.as_nanos() as i64;
        let smoothing = self.config.smoothing;
        // The sample after the frame's window was taken `−offset` later on the stream's own
        // clock (a lagging stream has a negative offset): it arrives that much later too.
        let lag = if self.config.offset_negative {
            self.config.offset
        } else {
            Duration::ZERO
        };
        let window_end = frame + smoothing;
        let complete = self.samples.back().is_some_and(|&(t, _)| t >= window_end);
        // No wait at all (the lowest latency: the orientation is extrapolated) when max_wait is 0.
        let waits = !self.config.max_wait.is_zero();
        let deadline = window_end + self.config.max_wait + lag;
        if waits && !complete && now < deadline && !self.samples.is_empty() {
            return Decision::WaitUntil(deadline);
        }
        match (
            after.checked_sub(1).map(|i| self.samples[i]),
            self.samples.get(after),
        ) {
            (Some(_), Some(_)) => Decision::Ready(Aligned::Interpolated(self.around(frame, after))),
            (Some((ta, a)), None) => {
                if frame.signed_nanos_since(ta) > missing_after {
                    return Decision::Ready(Aligned::Missing);
                }
                Decision::Ready(Aligned::Extrapolated(self.beyond(frame, after, a)))
            }
            (None, Some(&(tb, b))) if tb.signed_nanos_since(frame) <= missing_after => {
                Decision::Ready(Aligned::Extrapolated(b))
            }
            (None, _) => Decision::Ready(Aligned::Missing),
        }
    }

    /// The stream at `frame` as it will stay: the fit over the whole window around it, once its
    /// last sample has come (`None` before, and for a frame outside the samples). A frame whose
    /// orientation was extrapolated gets this later, for its revisions.
    pub fn refined(&self, frame: HostTime) -> Option<T> {
        let after = self.samples.partition_point(|&(t, _)| t <= frame);
        let complete = self
            .samples
            .back()
            .is_some_and(|&(t, _)| t >= frame + self.config.smoothing);
        (after > 0 && after < self.samples.len() && complete).then(|| self.around(frame, after))
    }

    /// Between samples `after − 1` and `after`: the local fit over the window, or SLERP.
    fn around(&self, frame: HostTime, after: usize) -> T {
        let h = self.config.smoothing.as_nanos() as i64;
        let window = self
            .samples
            .iter()
            .filter(|(t, _)| t.signed_nanos_since(frame).abs() <= h)
            .map(|&(t, v)| (t.signed_nanos_since(frame) as f64 * 1e-9, v));
        let fitted = (h > 0 && window.clone().nth(1).is_some())
            .then(|| T::local_fit(window, 0.0))
            .flatten();
        fitted.unwrap_or_else(|| {
            let (ta, a) = self.samples[after - 1];
            let (tb, b) = self.samples[after];
            let u = frame.signed_nanos_since(ta) as f64 / tb.signed_nanos_since(ta) as f64;
            a.interpolate(&b, u)
        })
    }

    /// Past the newest sample `last` (index `after − 1`): a local linear fit over the newest
    /// [`EXTRAPOLATION_SPAN`] of samples, evaluated at the frame's time, or along the last two
    /// samples' motion. The span is long because the line is extrapolated by its own length's
    /// order (the frame's time is ~40 ms past the newest sample in the daemon: the sensor's lag,
    /// the USB-serial latency timer): over 66 ms its slope's noise, carried that far, is 1.5× a
    /// sample's; over 250 ms, 0.5×. A hand sweep's rotation rate changes over seconds, so the
    /// line's lag at a turn stays smaller than that noise. Measured with `align.max_wait_ms = 0`
    /// (first poses' tilt error, live): tests/daemon.rs −0.07/−0.10° over 66 ms, −0.15/−0.16°
    /// over 132 ms, −0.02/−0.02° over 264 ms; the demo's direction change (its worst frame, a
    /// turn) +0.25 to +0.48° and −0.50 to −0.53° over 66 ms, −0.23 to −0.31° and +0.14 to
    /// +0.22° over 264 ms, four runs each.
    fn beyond(&self, frame: HostTime, after: usize, last: T) -> T {
        let newest = self.samples[after - 1].0;
        let span = EXTRAPOLATION_SPAN.as_nanos() as i64;
        let window = self
            .samples
            .iter()
            .rev()
            .take_while(|(t, _)| newest.signed_nanos_since(*t) <= span)
            .map(|&(t, v)| (t.signed_nanos_since(frame) as f64 * 1e-9, v));
        let fitted = window.clone().nth(2).and_then(|_| T::line_fit(window, 0.0));
        fitted.unwrap_or_else(|| match after.checked_sub(2).map(|i| self.samples[i]) {
            Some((tp, p)) if newest > tp => {
                let u = frame.signed_nanos_since(tp) as f64 / newest.signed_nanos_since(tp) as f64;
                p.interpolate(&last, u)
            }
            _ => last,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn at_ms(ms: f64) -> HostTime {
        HostTime::from_nanos(1_000_000_000 + (ms * 1e6) as u64)
    }

    /// A rotation about z at 10°/s, sampled every 10 ms.
    fn q(ms: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), (10.0 * ms / 1000.0f64).to_radians())
    }

    fn aligner(offset_s: f64) -> Aligner<UnitQuaternion<f64>> {
        Aligner::new(AlignConfig::new(
            offset_s,
            Duration::from_millis(26),
            Duration::from_millis(200),
        ))
    }

    fn angle_deg(a: UnitQuaternion<f64>, b: UnitQuaternion<f64>) -> f64 {
        a.angle_to(&b).to_degrees()
    }

    #[test]
    fn interpolates_between_the_samples_around_the_frame_with_the_offset_added() {
        let mut a = aligner(-0.011);
        for k in 0..20 {
            a.push(at_ms(10.0 * k as f64), q(10.0 * k as f64));
        }
        // The sample acquired at 100 ms is at 89 ms on the frames' timeline.
        let Decision::Ready(Aligned::Interpolated(v)) = a.align(at_ms(60.0), at_ms(300.0)) else {
            panic!("expected an interpolation");
        };
        assert!(angle_deg(v, q(71.0)) < 1e-9, "{}", angle_deg(v, q(71.0)));
    }

    #[test]
    fn waits_for_the_next_sample_until_the_deadline_then_extrapolates() {
        // A stream lagging by 11 ms: its sample after the frame is 11 ms later still.
        let mut lagging = aligner(-0.011);
        lagging.push(at_ms(0.0), q(0.0));
        assert_eq!(
            lagging.align(at_ms(0.0), at_ms(0.0)),
            Decision::WaitUntil(at_ms(37.0))
        );
        let mut a = aligner(0.0);
        for k in 0..5 {
            a.push(at_ms(10.0 * k as f64), q(10.0 * k as f64));
        }
        let frame = at_ms(45.0);
        assert_eq!(
            a.align(frame, at_ms(50.0)),
            Decision::WaitUntil(at_ms(71.0))
        );
        let Decision::Ready(Aligned::Extrapolated(v)) = a.align(frame, at_ms(71.0)) else {
            panic!("expected an extrapolation");
        };
        // Along the last two samples' motion.
        assert!(angle_deg(v, q(45.0)) < 1e-9);
        // The sample arrives in time: an interpolation.
        a.push(at_ms(50.0), q(50.0));
        assert!(matches!(
            a.align(frame, at_ms(51.0)),
            Decision::Ready(Aligned::Interpolated(_))
        ));
    }

    #[test]
    fn a_silent_stream_is_missing_and_never_holds_the_frame_past_the_deadline() {
        let mut a = aligner(0.0);
        assert_eq!(
            a.align(at_ms(0.0), at_ms(26.0)),
            Decision::Ready(Aligned::Missing)
        );
        a.push(at_ms(0.0), q(0.0));
        assert_eq!(
            a.align(at_ms(500.0), at_ms(526.0)),
            Decision::Ready(Aligned::Missing)
        );
        // A frame just before the first sample takes it.
        a.clear();
        a.push(at_ms(100.0), q(100.0));
        assert_eq!(
            a.align(at_ms(95.0), at_ms(95.0)),
            Decision::Ready(Aligned::Extrapolated(q(100.0)))
        );
    }

    #[test]
    fn a_smoothing_window_averages_the_noise_and_waits_for_its_last_sample() {
        let mut config =
            AlignConfig::new(0.0, Duration::from_millis(26), Duration::from_millis(200));
        config.smoothing = Duration::from_millis(33);
        let mut smooth = Aligner::new(config);
        let mut plain = aligner(0.0);
        for k in 0..10 {
            smooth.push(at_ms(10.0 * k as f64), noisy(k));
            plain.push(at_ms(10.0 * k as f64), noisy(k));
        }
        // The window of a frame at 75 ms ends at 108 ms: no sample there yet.
        assert_eq!(
            smooth.align(at_ms(75.0), at_ms(90.0)),
            Decision::WaitUntil(at_ms(134.0))
        );
        let value = |d| match d {
            Decision::Ready(Aligned::Interpolated(v)) => v,
            other => panic!("{other:?}"),
        };
        let fitted = value(smooth.align(at_ms(45.0), at_ms(90.0)));
        let interpolated = value(plain.align(at_ms(40.0), at_ms(90.0)));
        assert!(
            angle_deg(fitted, q(45.0)) < 0.1,
            "{}",
            angle_deg(fitted, q(45.0))
        );
        assert!(angle_deg(interpolated, q(40.0)) > 0.29);
    }

    /// The hand's tremor (0.1° at 8.1 Hz, sampled at 100 Hz as the MT9-B is) read through the
    /// daemon's smoothing window (`align.smoothing_ms` = 50): the window's fit is a parabola,
    /// which keeps the tremor at its peaks (0.89 of it); a line over the same window is its
    /// samples' mean there and keeps 0.22 (the frames' orientations would lose the tremor the
    /// images see).
    #[test]
    fn the_smoothing_window_keeps_the_tremor_at_its_peaks() {
        let amplitude = 0.1f64.to_radians();
        let tremor = |ms: f64| {
            let t = ms / 1000.0;
            UnitQuaternion::from_axis_angle(
                &Vector3::x_axis(),
                amplitude * (std::f64::consts::TAU * 8.1 * t).sin(),
            )
        };
        let mut config =
            AlignConfig::new(0.0, Duration::from_millis(26), Duration::from_millis(200));
        config.smoothing = Duration::from_millis(50);
        let mut a = Aligner::new(config);
        for k in 0..100 {
            a.push(at_ms(10.0 * k as f64), tremor(10.0 * k as f64));
        }
        // The peaks after the first and before the last 100 ms (the window's reach).
        for peak in 1..7 {
            let ms = 1000.0 * (0.25 + peak as f64) / 8.1;
            let Decision::Ready(Aligned::Interpolated(v)) = a.align(at_ms(ms), at_ms(1000.0))
            else {
                panic!("frame at {ms} ms not ready");
            };
            let kept = v.scaled_axis().x / amplitude;
            assert!(
                kept > 0.8,
                "peak at {ms:.0} ms: {kept:.2} of the tremor kept"
            );
        }
    }

    /// ±0.3° of alternating noise about the 10°/s rotation.
    fn noisy(k: i32) -> UnitQuaternion<f64> {
        let e = if k % 2 == 0 { 0.3f64 } else { -0.3 }.to_radians();
        q(10.0 * k as f64) * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), e)
    }

    #[test]
    fn a_frame_extrapolated_at_once_is_refined_when_its_window_has_come() {
        let mut config = AlignConfig::new(0.0, Duration::ZERO, Duration::from_millis(200));
        config.smoothing = Duration::from_millis(33);
        let mut a = Aligner::new(config);
        for k in 0..10 {
            a.push(at_ms(10.0 * k as f64), noisy(k));
        }
        let frame = at_ms(100.0);
        // Never waits: extrapolated by the fit over the newest samples, the noise averaged (the
        // last two samples' motion would give 6.3°/s of tilt: 0.9° off here).
        let Decision::Ready(Aligned::Extrapolated(v)) = a.align(frame, at_ms(100.0)) else {
            panic!("expected an extrapolation");
        };
        assert!(angle_deg(v, q(100.0)) < 0.25, "{}", angle_deg(v, q(100.0)));
        assert_eq!(a.refined(frame), None, "its window is not complete");
        for k in 10..14 {
            a.push(at_ms(10.0 * k as f64), noisy(k));
            assert_eq!(a.refined(frame), None);
        }
        a.push(at_ms(140.0), noisy(14));
        let refined = a.refined(frame).expect("the window has come");
        assert!(
            angle_deg(refined, q(100.0)) < 0.1,
            "{}",
            angle_deg(refined, q(100.0))
        );
    }

    #[test]
    fn a_clock_stepping_back_clears_the_ring() {
        let mut a = aligner(0.0);
        for k in 0..5 {
            a.push(at_ms(10.0 * k as f64), q(0.0));
        }
        a.push(at_ms(5.0), q(90.0));
        assert_eq!(a.out_of_order(), 1);
        assert_eq!(
            a.align(at_ms(40.0), at_ms(100.0)),
            Decision::Ready(Aligned::Extrapolated(q(90.0)))
        );
    }

    #[test]
    fn tracker_poses_interpolate_translation_and_rotation() {
        let mut a: Aligner<Isometry3<f64>> = Aligner::new(AlignConfig::new(
            0.0,
            Duration::from_millis(20),
            Duration::from_millis(100),
        ));
        a.push(
            at_ms(0.0),
            Isometry3::from_parts(Vector3::new(0.0, 0.0, 0.0).into(), q(0.0)),
        );
        a.push(
            at_ms(20.0),
            Isometry3::from_parts(Vector3::new(2.0, 0.0, 4.0).into(), q(2000.0)),
        );
        let Decision::Ready(Aligned::Interpolated(p)) = a.align(at_ms(5.0), at_ms(5.0)) else {
            panic!()
        };
        assert!((p.translation.vector - Vector3::new(0.5, 0.0, 1.0)).norm() < 1e-12);
        assert!(angle_deg(p.rotation, q(500.0)) < 1e-9);
    }
}
