//! Magnetic disturbance of the MT9-B's heading. The sensor's yaw comes from its magnetometer and
//! fails near ferromagnetic parts (the paper's roll–yaw experiment); its tilt and roll come from
//! gravity and do not. A disturbance shows as a disagreement between the heading change the sensor
//! measures and the yaw change the images see on their own (`TrackedFrame::image_yaw`: each frame
//! pair's own plane, never the sensor's): slow, over a window, or a jump from one frame to the
//! next.
//!
//! [`HeadingMonitor`] decides it frame by frame (sans-IO, deterministic; nothing allocated). While
//! a disturbance lasts, each frame's heading error is estimated as its disagreement since the last
//! frame trusted before it (smoothed over the frame and its neighbours — a parabola where it fits
//! them, their median where the images' yaw jitters — the trusted frame's own over its last few
//! frames: the error is slow), and the measurement is repaired ([`repaired`]): its heading then
//! follows the images' slow change from that frame with the sensor's own frame-to-frame detail, its
//! tilt and roll stay the sensor's. So the correction takes tilt and roll from the sensor and the
//! heading from the images while the disturbance lasts; the daemon flags the frames
//! (`MAGNETIC_DISTURBANCE`). A disturbance is seen only once the window's disagreement (over the
//! first window, since the track's first frame) has grown past the onset threshold, so the frames
//! since the last one trusted are repaired and flagged after the fact ([`HeadingCheck::since`],
//! [`HeadingMonitor::heading_error`]): the live path's first poses of those frames carry the
//! disturbed heading, their final revision does not. When the sensor agrees again, the images'
//! drift over the disturbance is taken out of its frames' errors, so that their headings meet the
//! sensor's ([`HeadingCheck::ended`]).
//!
//! The thresholds are set above what the undisturbed sweeps show: over 15 frames the smoothed
//! disagreement (the sensor's noise and the images' own yaw drift) changes by 0.8° in the median,
//! up to 1.3° on the paper's tissue sweeps, 1.8° on the speckle sweep with deliberate rotation and
//! 2.2° on the faster shipped `linear-sweep-tissue` (docs/drift-correction.md, "Magnetic
//! disturbance").

use crate::orientation::{tilt_yaw_roll, LocalPolynomial};
use nalgebra::UnitQuaternion;

/// When a disagreement is a disturbance.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HeadingConfig {
    /// The window over which the sensor's heading change is compared with the images' (frames;
    /// until that many have come, since the track's first).
    pub window_frames: usize,
    /// A disagreement over the window beyond this starts a disturbance (rad; on the smoothed
    /// disagreement, [`SMOOTHING_FRAMES`]).
    pub onset_rad: f64,
    /// A disagreement from one frame to the next beyond this starts one at once (rad).
    pub jump_rad: f64,
    /// A disturbance ends when the sensor agrees again with the images since the last frame
    /// trusted before it, within this (rad) ...
    pub release_rad: f64,
    /// ... and this much more per frame since that frame (the images' own yaw drift; rad per
    /// frame) ...
    pub drift_rad_per_frame: f64,
    /// ... for this many frames in a row (a bump's far flank passes through agreement on its
    /// way down; a disturbance ends only where the sensor stays there).
    pub release_frames: usize,
    /// A disturbance seen over the window is dated from the last frame at or before the
    /// window's first within this of the baseline (rad; [`HeadingMonitor`]'s `onset_trusted`).
    pub departure_rad: f64,
}

impl Default for HeadingConfig {
    fn default() -> HeadingConfig {
        HeadingConfig {
            window_frames: 15,
            onset_rad: 2.25f64.to_radians(),
            jump_rad: 1.5f64.to_radians(),
            release_rad: 0.7f64.to_radians(),
            drift_rad_per_frame: 0.02f64.to_radians(),
            release_frames: 15,
            departure_rad: 0.35f64.to_radians(),
        }
    }
}

/// The disagreement compared over the window is the median of the last this many frames': the
/// images' yaw jumps by up to a degree from one frame to the next and back (a pair's plane), the
/// sensor's by its noise; a disturbance lasts longer.
pub const SMOOTHING_FRAMES: usize = 5;

/// One frame's verdict.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct HeadingCheck {
    /// During a disturbance, its first frame (counted from the monitor's first push or
    /// restart): the frames from there on are disturbed, including ones already pushed.
    pub since: Option<usize>,
    /// At the frame after a disturbance's last (the sensor agrees again), when its frames are
    /// all still kept, its first frame: their heading errors are final now, bridged to the
    /// sensor's at the end ([`HeadingMonitor::heading_error`]), to be repaired once more.
    pub ended: Option<usize>,
}

impl HeadingCheck {
    /// The frame's measured heading is disturbed.
    pub fn disturbed(&self) -> bool {
        self.since.is_some()
    }
}

/// The measured B-scan orientation with a heading error `error_rad` (as the monitor measures it:
/// yaw about the B-scan's y) taken out.
pub fn repaired(measured: UnitQuaternion<f64>, error_rad: f64) -> UnitQuaternion<f64> {
    measured * crate::orientation::rotation(0.0, -error_rad, 0.0)
}

/// The parabola of [`curve_at_centre`] is taken only when every value lies within this of it
/// (rad): beyond, the images' yaw jitters more than the disturbance turns.
const JITTER_RAD: f64 = 0.1 * std::f64::consts::PI / 180.0;

/// A frame's disagreement from it and its two neighbours either side (`errors[i]` at
/// `after[i]` frames after it): a least-squares parabola through them evaluated at the frame
/// when all five lie within [`JITTER_RAD`] of it, their median otherwise. The median drops the
/// images' yaw jitter — a pair's plane jumps by up to a degree from one frame to the next and
/// back at the small geometry — but flattens the disturbance itself where it turns: at the top
/// of a 6° bump with 4.5 frames' standard deviation it returns a neighbour's value, 0.15° short,
/// where the images' own yaw at the cart's geometry is good to 0.1° over a whole sweep. Nothing
/// allocated.
fn curve_at_centre(after: &[f64; SMOOTHING_FRAMES], errors: &mut [f64; SMOOTHING_FRAMES]) -> f64 {
    let points = after
        .iter()
        .zip(errors.iter())
        .map(|(&x, &e)| (x, nalgebra::Vector3::new(e, 0.0, 0.0)));
    let parabola = LocalPolynomial::fit(points, 2).expect("five values");
    if after
        .iter()
        .zip(errors.iter())
        .all(|(&x, &e)| (e - parabola.at(x).x).abs() <= JITTER_RAD)
    {
        parabola.at(0.0).x
    } else {
        median(errors)
    }
}

/// A disturbance seen over the window is dated from where its disagreement left the baseline by
/// more than this many times the undisturbed frames' own frame-to-frame scatter (over the frames
/// kept before the window; [`HeadingConfig::departure_rad`] at most, and that alone over fewer than
/// [`SMOOTHING_FRAMES`] runs of three). The small geometry's images jitter past the 0.35° there; at
/// the cart's geometry their yaw and the sensor's agree to a few hundredths, and a bump rising
/// slowly was dated from a frame already 0.26° in.
const DEPARTURE_JITTERS: f64 = 3.0;

/// The median of a non-empty run of values (sorted in place; nothing allocated).
fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    let k = values.len();
    if k % 2 == 1 {
        values[k / 2]
    } else {
        0.5 * (values[k / 2 - 1] + values[k / 2])
    }
}

/// The sensor's yaw change from `then` to `now` minus the images'.
fn disagreement(then: Seen, now: Seen) -> Option<f64> {
    match (then.measured, now.measured) {
        (Some(a), Some(b)) => {
            Some(tilt_yaw_roll(&(a.inverse() * b))[1] - (now.image_yaw - then.image_yaw))
        }
        _ => None,
    }
}

/// A frame as the monitor keeps it.
#[derive(Clone, Copy)]
struct Seen {
    measured: Option<UnitQuaternion<f64>>,
    image_yaw: f64,
    /// The disagreement accumulated frame to frame since the monitor's first frame (rad): the
    /// sum of each measured frame's [`disagreement`] with the one measured before it, so the
    /// difference of two frames' is their disagreement, whatever the probe turned since.
    accumulated: f64,
    /// The median of the last [`SMOOTHING_FRAMES`] measured frames' `accumulated`.
    smoothed: f64,
    /// Judged disturbed: not a reference for the window's comparison.
    disturbed: bool,
}

/// The frames kept, in windows: the baseline a far-flank detection is judged by lies up to this
/// many windows back.
pub const HISTORY_WINDOWS: usize = 3;

/// A disturbance that has ended with all its frames still kept (within [`HISTORY_WINDOWS`]
/// windows), kept for their final heading errors.
///
/// The disagreement left at the release is the images' own yaw drift since the trusted frame
/// (the sensor agrees again): taken out of the frames' errors as it grew, in proportion to the
/// frames, the repaired headings meet the sensor's at the release instead of stepping back to
/// it. A longer disturbance is released within a tolerance grown with it (`drift_rad_per_frame`),
/// where what is left may still be its tail: its errors stay the images' alone.
#[derive(Clone, Copy)]
struct Ended {
    since: usize,
    /// The frame after its last, where it was released.
    end: usize,
    trusted: Seen,
    /// The disagreement left at the release, since the trusted frame (rad).
    left: f64,
}

/// A disturbance under way.
#[derive(Clone, Copy)]
struct Disturbance {
    /// Its first frame.
    since: usize,
    /// The last frame trusted, the one before it.
    trusted: Seen,
    /// Frames in a row that agree with the trusted one.
    agreeing: usize,
}

/// The frame-by-frame decision. See the module documentation.
pub struct HeadingMonitor {
    config: HeadingConfig,
    /// The last `size` frames ([`HISTORY_WINDOWS`] windows and one, at least
    /// [`SMOOTHING_FRAMES`]), oldest overwritten.
    ring: Vec<Seen>,
    size: usize,
    frames: usize,
    /// The last frame with a measurement (it may have left the ring).
    last_measured: Option<Seen>,
    disturbance: Option<Disturbance>,
    ended: Option<Ended>,
}

impl HeadingMonitor {
    pub fn new(config: HeadingConfig) -> HeadingMonitor {
        let window = config.window_frames.max(1);
        let size = (HISTORY_WINDOWS * window + 1).max(SMOOTHING_FRAMES);
        HeadingMonitor {
            config: HeadingConfig {
                window_frames: window,
                ..config
            },
            ring: Vec::with_capacity(size),
            size,
            frames: 0,
            last_measured: None,
            disturbance: None,
            ended: None,
        }
    }

    /// Ready for a new track (its buffer kept).
    pub fn restart(&mut self) {
        self.ring.clear();
        self.frames = 0;
        self.last_measured = None;
        self.disturbance = None;
        self.ended = None;
    }

    /// Frames pushed since the start or the last restart.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// During a disturbance, frame `frame`'s heading error: its disagreement since the last frame
    /// trusted, smoothed over it and up to two measured frames either side (as many on its newer
    /// side as have come: their median; with all five, the parabola through them where it fits them
    /// within [`JITTER_RAD`], [`curve_at_centre`]), the trusted frame's own taken as its smoothed
    /// one; for the frames of the disturbance still kept with their older neighbours (the last
    /// [`HISTORY_WINDOWS`] windows), `None` otherwise (a frame leaving keeps its last value). Once
    /// a disturbance has ended ([`HeadingCheck::ended`]), and until the next starts, its frames'
    /// final errors, bridged to the sensor's at the release (the disagreement left then taken out
    /// as it grew).
    ///
    /// A repaired frame's heading is the sensor's with this error taken out. The error is slow (a
    /// ferromagnetic part passes in a fraction of a second), but its raw value frame by frame
    /// carries the images' yaw jitter — a pair's plane jumps by up to a degree from one frame to
    /// the next and back — which the repaired heading would then take whole; the centred smoothing
    /// keeps the slow error and drops the jitter. A frame's value is therefore revised over the two
    /// frames after it, then stays. The trusted frame's raw disagreement would be an offset in
    /// every repaired frame; the median of its last [`SMOOTHING_FRAMES`] (which the release
    /// compares with) carries less of its noise.
    pub fn heading_error(&self, frame: usize) -> Option<f64> {
        let (since, trusted, ended) = match (self.disturbance, self.ended) {
            (Some(d), _) => (d.since, d.trusted, None),
            (None, Some(e)) if frame < e.end => (e.since, e.trusted, Some(e)),
            _ => return None,
        };
        if frame < since || frame >= self.frames {
            return None;
        }
        let back = self.frames - 1 - frame;
        self.back(back)?.measured?;
        let reach = (SMOOTHING_FRAMES / 2).min(back).min(frame);
        // A frame whose older neighbours have left the ring keeps the value given before.
        if back + reach >= self.frames.min(self.size) {
            return None;
        }
        // The disagreements, each `after` frames after `frame`.
        let (mut after, mut errors) = ([0.0; SMOOTHING_FRAMES], [0.0; SMOOTHING_FRAMES]);
        let mut k = 0;
        for b in back - reach..=back + reach {
            if let Some(e) = self.back(b).and_then(|seen| disagreement(trusted, seen)) {
                (after[k], errors[k]) = (back as f64 - b as f64, e);
                k += 1;
            }
        }
        let centre = match k {
            0 => return None,
            SMOOTHING_FRAMES => curve_at_centre(&after, &mut errors),
            _ => median(&mut errors[..k]),
        };
        let error = centre + trusted.accumulated - trusted.smoothed;
        // An ended disturbance: what was left at its release taken out as it grew ([`Ended`]).
        let bridge = ended.map_or(0.0, |e| {
            e.left * (frame + 1 - e.since) as f64 / (e.end + 1 - e.since) as f64
        });
        Some(error - bridge)
    }

    /// Frame `frames() - 1 - back`, if still kept.
    fn back(&self, back: usize) -> Option<Seen> {
        let n = self.size;
        (back < self.frames.min(n)).then(|| self.ring[(self.frames - 1 - back) % n])
    }

    /// The next frame: the images' own accumulated yaw (`TrackedFrame::image_yaw`) and the
    /// B-scan's measured orientation M_f, when the sensor gave one.
    pub fn push(&mut self, image_yaw: f64, measured: Option<UnitQuaternion<f64>>) -> HeadingCheck {
        let mut seen = Seen {
            measured,
            image_yaw,
            accumulated: 0.0,
            smoothed: 0.0,
            disturbed: false,
        };
        if let Some(last) = self.last_measured {
            seen.accumulated = last.accumulated + disagreement(last, seen).unwrap_or(0.0);
        }
        let n = self.size;
        if self.ring.len() < n {
            self.ring.push(seen);
        } else {
            self.ring[self.frames % n] = seen;
        }
        let f = self.frames;
        self.frames += 1;
        seen.smoothed = self.smoothed();
        self.ring[f % n].smoothed = seen.smoothed;
        let check = self.judge(f, seen);
        self.ring[f % n].disturbed = check.disturbed();
        if measured.is_some() {
            self.last_measured = Some(seen);
        }
        check
    }

    /// The median `accumulated` of the last [`SMOOTHING_FRAMES`] frames kept with a
    /// measurement (the newest included; nothing allocated).
    fn smoothed(&self) -> f64 {
        let mut values = [0.0; SMOOTHING_FRAMES];
        let mut k = 0;
        for back in 0..self.frames.min(self.size) {
            if k == SMOOTHING_FRAMES {
                break;
            }
            let seen = self.back(back).expect("kept");
            if seen.measured.is_some() {
                values[k] = seen.accumulated;
                k += 1;
            }
        }
        if k == 0 {
            return self.back(0).map_or(0.0, |s| s.accumulated);
        }
        median(&mut values[..k])
    }

    /// The trusted frame of an onset over the window, as a `back` index: the last frame at or
    /// before the window's first still at the baseline (within `departure_rad` of it, raw), the
    /// baseline being the oldest undisturbed measured frame kept before the window; the
    /// baseline itself when none is; the window's first frame when nothing is kept before it.
    ///
    /// A bump seen over the window may have begun before it: rising too slowly for the window
    /// (it is then seen on its far flank, falling), or already under way when the window's
    /// first frame came. Repairing from a frame inside the bump would add its error there to
    /// every repaired frame.
    /// How far back the window's comparison reaches, as a `back` index: the window, or the
    /// track's first frame while fewer have come. A sharp bump early in a sweep would otherwise
    /// go unseen until the window has filled (at 30 frames/s, half a second of poses published
    /// with the whole error); over fewer frames the images drift less, so the one threshold is
    /// the more cautious there. Below [`SMOOTHING_FRAMES`] frames the comparison is not made
    /// (the smoothed disagreement is the median of too few).
    fn onset_reach(&self) -> usize {
        self.config
            .window_frames
            .min(self.frames.min(self.size) - 1)
    }

    fn onset_trusted(&self) -> usize {
        let w = self.onset_reach();
        let oldest = self.frames.min(self.size) - 1;
        let usable = |b: usize| {
            self.back(b)
                .filter(|s| s.measured.is_some() && !s.disturbed)
        };
        let Some((base_back, base)) = (w + 1..=oldest)
            .rev()
            .find_map(|b| usable(b).map(|s| (b, s)))
        else {
            return w;
        };
        // The undisturbed frames' scatter before the window, from their disagreement's second
        // differences (a slow rise already under way adds almost nothing to them; white noise
        // of σ gives σ√6): the departure is taken as [`DEPARTURE_JITTERS`] times it.
        let (mut sum, mut n) = (0.0, 0usize);
        for b in w + 1..oldest.saturating_sub(1) {
            if let (Some(a), Some(m), Some(c)) = (usable(b), usable(b + 1), usable(b + 2)) {
                sum += (a.accumulated - 2.0 * m.accumulated + c.accumulated).powi(2);
                n += 1;
            }
        }
        let departure = if n >= SMOOTHING_FRAMES {
            (DEPARTURE_JITTERS * (sum / (6.0 * n as f64)).sqrt()).min(self.config.departure_rad)
        } else {
            self.config.departure_rad
        };
        let at_baseline = |b: &usize| {
            usable(*b).is_some_and(|s| (s.accumulated - base.smoothed).abs() < departure)
        };
        (w..base_back).find(at_baseline).unwrap_or(base_back)
    }

    /// Frame `f`, seen as `now` (already in the ring).
    fn judge(&mut self, f: usize, now: Seen) -> HeadingCheck {
        let c = self.config;
        match self.disturbance {
            None => {
                if now.measured.is_none() {
                    return HeadingCheck::default();
                }
                let jump = self
                    .back(1)
                    .and_then(|then| disagreement(then, now))
                    .filter(|d| d.abs() > c.jump_rad);
                let reach = self.onset_reach();
                let onset = (reach >= SMOOTHING_FRAMES)
                    .then(|| self.back(reach))
                    .flatten()
                    .filter(|then| !then.disturbed && then.measured.is_some())
                    .filter(|then| (now.smoothed - then.smoothed).abs() > c.onset_rad);
                // A jump is at this frame; a slow disturbance began within the window or before
                // it, where the disagreement left the baseline.
                let start = match (jump, onset) {
                    (Some(_), _) => Some((f, 1)),
                    (None, Some(_)) => {
                        let back = self.onset_trusted();
                        Some((f + 1 - back, back))
                    }
                    (None, None) => None,
                };
                if let Some((since, back)) = start {
                    self.disturbance = Some(Disturbance {
                        since,
                        trusted: self.back(back).expect("kept"),
                        agreeing: 0,
                    });
                }
                HeadingCheck {
                    since: start.map(|(since, _)| since),
                    ended: None,
                }
            }
            Some(mut d) => {
                let frames_since_trusted = f + 1 - d.since;
                let allowed = c.release_rad + c.drift_rad_per_frame * frames_since_trusted as f64;
                let agrees =
                    now.measured.is_some() && (now.smoothed - d.trusted.smoothed).abs() < allowed;
                d.agreeing = if agrees { d.agreeing + 1 } else { 0 };
                let released = d.agreeing >= c.release_frames.max(1);
                self.disturbance = (!released).then_some(d);
                // Bridged when its first frame's error is still given (its older neighbours kept).
                let oldest_kept = self.frames - self.frames.min(self.size);
                let older = (SMOOTHING_FRAMES / 2).min(d.since);
                let bridged = released && d.since - older >= oldest_kept;
                self.ended = bridged.then_some(Ended {
                    since: d.since,
                    end: f,
                    trusted: d.trusted,
                    left: now.smoothed - d.trusted.smoothed,
                });
                HeadingCheck {
                    since: (!released).then_some(d.since),
                    ended: bridged.then_some(d.since),
                }
            }
        }
    }
}

/// The heading error of every frame of a finished sweep: the monitor over them in order, each
/// disturbance's frames with their estimated error (`None`: undisturbed).
pub fn heading_errors(
    image_yaw: &[f64],
    measured: &[UnitQuaternion<f64>],
    config: HeadingConfig,
) -> Vec<Option<f64>> {
    let mut monitor = HeadingMonitor::new(config);
    let mut errors = vec![None; image_yaw.len()];
    for (f, (&yaw, m)) in image_yaw.iter().zip(measured).enumerate() {
        let check = monitor.push(yaw, Some(*m));
        if let Some(since) = check.since.or(check.ended) {
            for (k, e) in errors.iter_mut().enumerate().take(f + 1).skip(since) {
                *e = monitor.heading_error(k).or(*e);
            }
        }
    }
    errors
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::orientation::rotation;

    /// A sweep turning slowly in yaw (the images see it exactly), the sensor's heading
    /// disturbed by `bump(f)` (rad) on top.
    fn sweep(frames: usize, bump: impl Fn(usize) -> f64) -> (Vec<f64>, Vec<UnitQuaternion<f64>>) {
        // Sensor noise, deterministic: about 0.2° per axis.
        noisy_sweep(frames, 0.0035, bump)
    }

    /// [`sweep`] with `noise_rad` of the sensor's noise per axis.
    fn noisy_sweep(
        frames: usize,
        noise_rad: f64,
        bump: impl Fn(usize) -> f64,
    ) -> (Vec<f64>, Vec<UnitQuaternion<f64>>) {
        let base = rotation(-90f64.to_radians(), 0.0, 0.0);
        (0..frames)
            .map(|f| {
                let yaw = 0.02f64.to_radians() * f as f64;
                let noise = rotation(
                    noise_rad * (f as f64 * 1.7).sin(),
                    noise_rad * (f as f64 * 2.3).cos(),
                    0.0,
                );
                (yaw, base * rotation(0.0, yaw + bump(f), 0.0) * noise)
            })
            .unzip()
    }

    /// How far each frame's heading is from the truth (degrees): the measured one repaired by
    /// its heading error where there is one, the sensor's own elsewhere.
    fn off_deg(measured: &[UnitQuaternion<f64>], errors: &[Option<f64>]) -> Vec<f64> {
        off_deg_with(0.0035, measured, errors)
    }

    /// [`off_deg`] for a [`noisy_sweep`] with `noise_rad`: the truth with the sensor's noise,
    /// so that only the repair's error is left.
    fn off_deg_with(
        noise_rad: f64,
        measured: &[UnitQuaternion<f64>],
        errors: &[Option<f64>],
    ) -> Vec<f64> {
        let (_, truth) = noisy_sweep(measured.len(), noise_rad, |_| 0.0);
        measured
            .iter()
            .zip(errors)
            .zip(&truth)
            .map(|((m, e), t)| e.map_or(*m, |e| repaired(*m, e)).angle_to(t).to_degrees())
            .collect()
    }

    /// A heading error of `peak_deg` at frame `centre`, `sd` frames' standard deviation (rad).
    fn gaussian_bump(peak_deg: f64, centre: f64, sd: f64) -> impl Fn(usize) -> f64 {
        move |f| {
            let u = (f as f64 - centre) / sd;
            peak_deg.to_radians() * (-0.5 * u * u).exp()
        }
    }

    #[test]
    fn an_undisturbed_sweep_is_never_flagged() {
        let (yaw, measured) = sweep(200, |_| 0.0);
        let errors = heading_errors(&yaw, &measured, HeadingConfig::default());
        assert!(errors.iter().all(Option::is_none));
    }

    /// A 6° bump of heading error (0.3 s standard deviation at 30 frames/s) mid-sweep: flagged
    /// while it lasts, from before its steep flank to after it, and nowhere else; the repaired
    /// headings within 1° of the truth (the error is up to 6°).
    #[test]
    fn a_heading_bump_is_flagged_while_it_lasts() {
        let (yaw, measured) = sweep(200, gaussian_bump(6.0, 100.0, 9.0));
        let errors = heading_errors(&yaw, &measured, HeadingConfig::default());
        let flagged: Vec<bool> = errors.iter().map(Option::is_some).collect();
        let first = flagged.iter().position(|&d| d).expect("flagged");
        let last = flagged.iter().rposition(|&d| d).expect("flagged");
        // Where the error exceeds half a degree: about frames 80–120; released once the
        // sensor has agreed again for 15 frames in a row.
        assert!((70..=85).contains(&first), "first flagged {first}");
        assert!((115..=140).contains(&last), "last flagged {last}");
        assert!(flagged[first..=last].iter().all(|&d| d));
        for (f, (e, off)) in errors.iter().zip(off_deg(&measured, &errors)).enumerate() {
            // Repaired: the images' heading; released once within the release threshold.
            let allowed = if e.is_some() { 1.0 } else { 2.5 };
            assert!(off < allowed, "frame {f}: {off}° off ({e:?})");
        }
    }

    /// A 3° step of the heading that the images do not see: flagged from its frame at once,
    /// and for as long as the sensor stays off.
    #[test]
    fn a_jump_the_images_do_not_see_is_flagged_from_its_frame() {
        let step = |f: usize| if (60..120).contains(&f) { 0.05 } else { 0.0 };
        let (yaw, measured) = sweep(200, step);
        let mut monitor = HeadingMonitor::new(HeadingConfig::default());
        let checks: Vec<HeadingCheck> = yaw
            .iter()
            .zip(&measured)
            .map(|(&y, m)| monitor.push(y, Some(*m)))
            .collect();
        assert!(checks[..60].iter().all(|c| !c.disturbed()));
        assert_eq!(checks[60].since, Some(60));
        assert!(checks[60..120].iter().all(|c| c.disturbed()));
        // Released once the sensor has agreed again for `release_frames` (15) in a row.
        let released = checks[120..]
            .iter()
            .position(|c| !c.disturbed())
            .map(|k| k + 120);
        assert!(
            matches!(released, Some(130..=140)),
            "released at {released:?}"
        );
        assert!(
            checks[140..].iter().all(|c| !c.disturbed()),
            "stays released"
        );
    }

    /// The images' yaw jitters from frame to frame (a pair's plane); when the frame trusted
    /// before a disturbance jitters, a heading error measured from its own disagreement would
    /// carry the jitter into every repaired frame. Measured from its smoothed disagreement, the
    /// repaired headings stay within the sensor's noise of the truth.
    #[test]
    fn the_trusted_frames_own_jitter_is_not_carried_into_the_repair() {
        let step = |f: usize| if (60..120).contains(&f) { 0.05 } else { 0.0 };
        let (mut yaw, measured) = sweep(200, step);
        // The frame before the jump: its images read 0.6° of yaw that is not there.
        yaw[59] += 0.6f64.to_radians();
        let errors = heading_errors(&yaw, &measured, HeadingConfig::default());
        assert!(errors[59].is_none() && errors[60..120].iter().all(Option::is_some));
        let off = off_deg(&measured, &errors);
        for (f, &off) in off.iter().enumerate().take(120).skip(60) {
            // The sensor's own noise is ~0.2° an axis here; the jitter would add 0.6°.
            assert!(off < 0.45, "frame {f}: {off}° off");
        }
    }

    /// A 3° bump rising too slowly for the window (over 40 frames) and falling fast is seen on
    /// its far flank: dated from before the window, not from the window's first frame, which is
    /// inside the bump (repairing from there would add the bump to every frame after it).
    #[test]
    fn a_bump_seen_on_its_far_flank_is_dated_from_before_the_window() {
        let bump = |f: usize| {
            let f = f as f64;
            let part = match f {
                f if f < 50.0 => 0.0,
                f if f < 90.0 => (f - 50.0) / 40.0,
                f if f < 100.0 => 1.0,
                f if f < 106.0 => 1.0 - (f - 100.0) / 6.0,
                _ => 0.0,
            };
            3f64.to_radians() * part
        };
        let (yaw, measured) = sweep(200, bump);
        let errors = heading_errors(&yaw, &measured, HeadingConfig::default());
        let first = errors.iter().position(Option::is_some).expect("flagged");
        // Seen at about frame 106; the window's first frame then is about 91, at the bump's top.
        assert!(first < 80, "first flagged {first}");
        let worst = off_deg(&measured, &errors).into_iter().fold(0.0, f64::max);
        // Unrepaired up to 3° (and from the window's first frame, 3° after the bump too).
        assert!(worst < 1.8, "worst {worst}°");
    }

    /// A slow bump (6°, 20 frames' standard deviation) already 1.3° under way at the window's
    /// first frame when the window sees it: dated from where the disagreement left the
    /// baseline, not from the window's first frame (repairing from there adds its 1.3° to every
    /// repaired frame).
    #[test]
    fn a_bump_under_way_at_the_windows_first_frame_is_dated_from_where_it_began() {
        let (yaw, measured) = sweep(200, gaussian_bump(6.0, 100.0, 20.0));
        let errors = heading_errors(&yaw, &measured, HeadingConfig::default());
        let first = errors.iter().position(Option::is_some).expect("flagged");
        // Seen at about frame 80, the window's first frame then about 65 (1.3° into the bump);
        // the bump passes 0.35° at frame 53 (0.5° at 56, the sensor's noise ~0.2°).
        assert!(first <= 58, "first flagged {first}");
        let worst = off_deg(&measured, &errors)
            .into_iter()
            .zip(&errors)
            .filter_map(|(off, e)| e.map(|_| off))
            .fold(0.0, f64::max);
        assert!(worst < 0.7, "worst repaired {worst}°");
    }

    /// With a quiet sensor and images (the cart's geometry) a slow bump is dated from where it
    /// left the baseline by more than the undisturbed frames stray, not by the 0.35° the small
    /// geometry's images need: its offset there would be in every repaired frame.
    #[test]
    fn a_slow_bump_is_dated_from_where_it_left_quiet_frames() {
        let (yaw, measured) = noisy_sweep(200, 0.0003, gaussian_bump(6.0, 100.0, 20.0));
        let errors = heading_errors(&yaw, &measured, HeadingConfig::default());
        let first = errors.iter().position(Option::is_some).expect("flagged");
        // The bump passes 0.35° at frame 53, 0.05° at 38.
        assert!(first <= 45, "first flagged {first}");
        let worst = off_deg_with(0.0003, &measured, &errors)
            .into_iter()
            .zip(&errors)
            .filter_map(|(off, e)| e.map(|_| off))
            .fold(0.0, f64::max);
        assert!(worst < 0.1, "worst repaired {worst}°");
    }

    /// A sharp bump in a sweep's first window (8°, peaking at frame 15, 4.5 frames' standard
    /// deviation — 0.15 s at 30 frames/s — rising by under a degree a frame, below the jump
    /// threshold) is seen before the window has filled, against the sweep's first frame: the
    /// live headings (each frame repaired with its error as first given) stay within a few
    /// degrees where the sensor is up to 8° off.
    #[test]
    fn a_bump_in_the_first_window_is_seen_before_the_window_fills() {
        let bump = gaussian_bump(8.0, 15.0, 4.5);
        let (yaw, measured) = sweep(60, &bump);
        let (_, truth) = sweep(60, |_| 0.0);
        let mut monitor = HeadingMonitor::new(HeadingConfig::default());
        let mut first_flagged = None;
        let mut worst_live = 0.0f64;
        for (f, (&y, m)) in yaw.iter().zip(&measured).enumerate() {
            let check = monitor.push(y, Some(*m));
            if check.disturbed() {
                first_flagged.get_or_insert(f);
            }
            let live = monitor.heading_error(f).map_or(*m, |e| repaired(*m, e));
            worst_live = worst_live.max(live.angle_to(&truth[f]).to_degrees());
        }
        let first = first_flagged.expect("flagged");
        // A window's comparison alone could not start before frame 15, the bump's peak.
        assert!(first < 12, "first flagged at frame {first}");
        assert!(worst_live < 4.0, "worst live heading {worst_live}° off");
    }

    /// The images' own yaw drifts (0.015° a frame) through a disturbance that ends mid-sweep
    /// (a 6° bump, 4 frames' standard deviation; flagged over 40 frames): repaired from the
    /// images alone, the last disturbed frames would carry their drift since the trusted frame
    /// (0.6°; 0.70° off at worst) and the heading would step back to the sensor's by as much at
    /// the release; the drift left at the release is taken out as it grew, so the repaired
    /// headings stay near the truth (0.21°) and meet the sensor's without a step.
    #[test]
    fn an_ended_disturbance_is_bridged_to_the_sensors_heading() {
        let (mut yaw, measured) = sweep(200, gaussian_bump(6.0, 100.0, 4.0));
        let drift = 0.015f64.to_radians();
        for (f, y) in yaw.iter_mut().enumerate() {
            *y += drift * f as f64;
        }
        let errors = heading_errors(&yaw, &measured, HeadingConfig::default());
        let (_, truth) = sweep(200, |_| 0.0);
        let flagged: Vec<usize> = (0..200).filter(|&f| errors[f].is_some()).collect();
        let (first, last) = (flagged[0], *flagged.last().unwrap());
        assert!(
            last < 199,
            "released before the sweep's end: {first}..={last}"
        );
        let worst = off_deg(&measured, &errors)[first..=last]
            .iter()
            .copied()
            .fold(0.0, f64::max);
        // The sensor's own noise is ~0.2° an axis; the images' drift over the disturbance 0.6°.
        assert!(worst < 0.45, "worst repaired {worst}° ({first}..={last})");
        // The heading's error just before the release against just after (the sensor's own).
        let heading = |f: usize| errors[f].map_or(measured[f], |e| repaired(measured[f], e));
        let yaw_error = |f: usize| tilt_yaw_roll(&(truth[f].inverse() * heading(f)))[1];
        let step = (yaw_error(last) - yaw_error(last + 1)).to_degrees();
        assert!(step.abs() < 0.4, "step of {step}° at the release");
    }

    /// While a disturbance lasts, the images' yaw jumps by a degree at single frames (a pair's
    /// plane): the repaired headings follow the images' slow change, not their jitter, so they
    /// stay within the sensor's own noise of the truth at those frames too.
    #[test]
    fn the_images_yaw_jitter_is_not_carried_into_the_repaired_headings() {
        let step = |f: usize| if (60..120).contains(&f) { 0.05 } else { 0.0 };
        let (mut yaw, measured) = sweep(200, step);
        let spikes = [70, 85, 101, 110];
        for (k, &f) in spikes.iter().enumerate() {
            yaw[f] += if k % 2 == 0 { 1.0 } else { -1.0 } * 1f64.to_radians();
        }
        let errors = heading_errors(&yaw, &measured, HeadingConfig::default());
        assert!(errors[60..120].iter().all(Option::is_some));
        let off = off_deg(&measured, &errors);
        for (f, &off) in off.iter().enumerate().take(120).skip(60) {
            // The sensor's own noise is ~0.2° an axis here; a spike would add 1°.
            assert!(off < 0.45, "frame {f}: {off}° off");
        }
    }

    /// With a quiet sensor and images (the cart's geometry: their disagreement good to a few
    /// hundredths of a degree) a narrow bump's top is repaired as it turns. A median of five
    /// frames there returns a neighbour's value: 0.15° short at the top of this bump.
    #[test]
    fn a_narrow_bumps_top_is_repaired_as_it_turns_when_the_images_are_quiet() {
        let bump = gaussian_bump(6.0, 100.0, 4.5);
        let top = |f: usize| bump(100) - bump(f);
        assert!(top(99).to_degrees() > 0.14, "{}", top(99).to_degrees());
        let (yaw, measured) = noisy_sweep(200, 0.0003, &bump);
        let errors = heading_errors(&yaw, &measured, HeadingConfig::default());
        let off = off_deg_with(0.0003, &measured, &errors);
        for (f, &off) in off.iter().enumerate().take(106).skip(94) {
            assert!(errors[f].is_some() && off < 0.04, "frame {f}: {off}° off");
        }
        // The sensor's noise of the other tests (0.2° an axis) is the small geometry's images'
        // jitter: there the median still drops it (the jitter test below).
    }

    /// The live paths repair a disturbance's frames again every frame, and once more when it
    /// ends: a frame's heading error as first given is revised over the two frames after it and
    /// then stays while the disturbance lasts; the last value given (at its end, when it is
    /// bridged) is what the finished sweep gives it, so the final revision is the batch's.
    #[test]
    fn a_frames_heading_error_settles_two_frames_after_it() {
        let (mut yaw, measured) = sweep(200, gaussian_bump(6.0, 100.0, 9.0));
        yaw[95] += 1f64.to_radians();
        let batch = heading_errors(&yaw, &measured, HeadingConfig::default());
        let mut monitor = HeadingMonitor::new(HeadingConfig::default());
        // Per frame, the values given while the disturbance lasts, and the one given at its end.
        let mut given: Vec<Vec<f64>> = vec![Vec::new(); 200];
        let mut at_end: Vec<Option<f64>> = vec![None; 200];
        for (f, (&y, m)) in yaw.iter().zip(&measured).enumerate() {
            let check = monitor.push(y, Some(*m));
            if let Some(since) = check.since {
                for (k, values) in given.iter_mut().enumerate().take(f + 1).skip(since) {
                    values.extend(monitor.heading_error(k));
                }
            }
            if let Some(since) = check.ended {
                for (k, e) in at_end.iter_mut().enumerate().take(f).skip(since) {
                    *e = monitor.heading_error(k);
                }
            }
        }
        let mut revised = 0;
        for (k, values) in given.iter().enumerate().filter(|(_, v)| v.len() > 2) {
            revised += usize::from(values[0] != values[2]);
            assert!(
                values[2..].iter().all(|&e| e == values[2]),
                "frame {k}: {values:?}"
            );
            let last = at_end[k].unwrap_or(values[2]);
            assert_eq!(Some(last), batch[k], "frame {k}");
        }
        // The jitter at frame 95 is seen by the frames around it only once they are centred.
        assert!(revised > 0);
    }

    /// The images' yaw strays by over a degree for a few frames and back (a pair's plane), in
    /// steps below the jump threshold: two such excursions of opposite sign a window apart are
    /// 2.8° of raw disagreement, no disturbance.
    #[test]
    fn short_excursions_of_the_images_yaw_are_not_a_disturbance() {
        let (mut yaw, measured) = sweep(200, |_| 0.0);
        for (centre, sign) in [(40, 1.0), (55, -1.0), (120, -1.0), (135, 1.0)] {
            for (f, size) in [(centre - 1, 0.7), (centre, 1.4), (centre + 1, 0.7)] {
                yaw[f] += sign * f64::to_radians(size);
            }
        }
        let errors = heading_errors(&yaw, &measured, HeadingConfig::default());
        assert!(errors.iter().all(Option::is_none), "{errors:?}");
    }

    #[test]
    fn frames_without_a_measurement_neither_start_nor_end_a_disturbance() {
        let mut monitor = HeadingMonitor::new(HeadingConfig::default());
        for f in 0..40 {
            assert!(!monitor.push(0.001 * f as f64, None).disturbed());
        }
        assert_eq!(monitor.frames(), 40);
    }
}
