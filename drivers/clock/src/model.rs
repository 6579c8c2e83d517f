//! Device-clock model: device ticks → host time, fitted to `(ticks, arrival)` pairs.
//!
//! The arrival time of a sample is its acquisition time plus a delay that is never negative and is
//! often large: USB-serial adapters hold bytes for their latency timer and deliver them in bursts,
//! and the host schedules the reader late. The acquisition time is therefore best seen in the
//! *lower envelope* of the arrivals. Over a sliding window the model takes the straight line that
//! lies below every point and is as high as possible at the window's mean tick (the linear
//! programme of Moon, Skelly and Towsley's skew estimation); that line is an edge of the points'
//! lower convex hull, found in O(n). Its slope follows the device's clock drift (Xsens devices drift
//! by up to ms per s); its offset is the minimum delay, which a temporal calibration absorbs.
//!
//! Real-time: after construction, [`ClockModel::push`] allocates nothing (tests/no_allocation.rs);
//! it is O(window).

use crate::HostTime;
use std::collections::VecDeque;

/// The clock drift a device may have (Xsens: up to a millisecond per second), as a fraction.
pub const MAX_DRIFT: f64 = 1e-3;

/// A straight-line map from device ticks to host time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClockFit {
    origin_ticks: u64,
    origin_ns: u64,
    /// Host ns (relative to `origin_ns`) at `origin_ticks`.
    intercept_ns: f64,
    /// Host ns per device tick.
    pub ns_per_tick: f64,
}

impl ClockFit {
    /// The host time of a device tick count.
    pub fn host_time(&self, ticks: u64) -> HostTime {
        let dx = ticks as f64 - self.origin_ticks as f64;
        let y = self.intercept_ns + self.ns_per_tick * dx;
        HostTime::from_nanos(self.origin_ns).offset_nanos(y.round() as i64)
    }

    /// Device clock rate relative to nominal, as parts per million (positive: device slow, so each
    /// tick takes more host time than nominal).
    pub fn rate_error_ppm(&self, nominal_ns_per_tick: f64) -> f64 {
        (self.ns_per_tick / nominal_ns_per_tick - 1.0) * 1e6
    }
}

/// Robust sliding-window clock model. See the module documentation.
#[derive(Clone, Debug)]
pub struct ClockModel {
    nominal_ns_per_tick: f64,
    /// The rate used while the window is too short to fit one: the nominal rate, or the last
    /// rate fitted before a reset (a device's clock keeps its rate across a reconnect).
    prior_ns_per_tick: f64,
    /// True when the current fit's slope was fitted over a long enough window to be reported
    /// and kept as the prior.
    rate_fitted: bool,
    /// True when `prior_ns_per_tick` was fitted before a reset (not the nominal rate).
    prior_fitted: bool,
    max_rate_error: f64,
    /// Pairs from which the slope is fitted for the estimates, while the prior is the nominal
    /// rate (clamped to the devices' drift bound, `MAX_DRIFT`).
    min_slope_points: usize,
    /// Pairs from which the fitted slope is reported, kept across resets and left unclamped.
    min_points: usize,
    capacity: usize,
    window: VecDeque<(u64, u64)>,
    hull: Vec<(f64, f64)>,
    fit: Option<ClockFit>,
}

impl ClockModel {
    /// `nominal_ns_per_tick`: the device's nominal tick (for a sample counter, the sample period).
    /// `window`: how many recent pairs the fit uses (at least 2).
    pub fn new(nominal_ns_per_tick: f64, window: usize) -> ClockModel {
        let capacity = window.max(2);
        ClockModel {
            nominal_ns_per_tick,
            prior_ns_per_tick: nominal_ns_per_tick,
            rate_fitted: false,
            prior_fitted: false,
            // A fitted rate further than 2% from nominal is not drift but a bad window (a
            // stall): fall back to the prior rate.
            max_rate_error: 0.02,
            // Over a short window the arrival jitter can swamp the drift (seen: ±2600 ppm for
            // seconds after a reconnect): the rate is reported (and kept as the prior) once the
            // window is half full. Before, the nominal rate alone is worse: a device drifting
            // 300 ppm put every stamp of the first 5 s (a 1000-pair window) up to 1.5 ms early
            // (tests/sim_session.rs measured −0.79 ms on average), so from a tenth of the window
            // on the slope is fitted for the estimates too, clamped to the drift a device may
            // have: a bad short window then costs at most what the nominal rate costs a device
            // at that bound.
            min_slope_points: (capacity / 10).max(8).min(capacity),
            min_points: (capacity / 2).max(8).min(capacity),
            capacity,
            window: VecDeque::with_capacity(capacity),
            hull: Vec::with_capacity(capacity),
            fit: None,
        }
    }

    /// Forgets every pair: the device clock restarted (reconnect, counter reset). A rate
    /// fitted before is kept as the prior.
    pub fn reset(&mut self) {
        if let (Some(fit), true) = (self.fit, self.rate_fitted) {
            self.prior_ns_per_tick = fit.ns_per_tick;
            self.prior_fitted = true;
        }
        self.window.clear();
        self.fit = None;
        self.rate_fitted = false;
    }

    /// True once the window is long enough for the rate to be fitted; before, the fit uses the
    /// prior rate and the rate is unknown.
    pub fn rate_known(&self) -> bool {
        self.rate_fitted
    }

    /// The estimated host time of `ticks` from the current fit, never after `arrival`.
    pub fn estimate(&self, ticks: u64, arrival: HostTime) -> HostTime {
        match self.fit {
            Some(fit) => fit.host_time(ticks).min(arrival),
            None => arrival,
        }
    }

    /// The current fit, once at least one pair was pushed.
    pub fn fit(&self) -> Option<ClockFit> {
        self.fit
    }

    pub fn nominal_ns_per_tick(&self) -> f64 {
        self.nominal_ns_per_tick
    }

    /// Adds a pair and returns the estimated host time of `ticks`. Ticks must not decrease
    /// (a decrease resets the model first).
    pub fn push(&mut self, ticks: u64, arrival: HostTime) -> HostTime {
        if let Some(&(last, _)) = self.window.back() {
            if ticks < last {
                self.reset();
            }
        }
        if self.window.len() == self.capacity {
            self.window.pop_front();
        }
        self.window.push_back((ticks, arrival.as_nanos()));
        self.refit();
        self.estimate(ticks, arrival)
    }

    fn refit(&mut self) {
        let (x0, y0) = self.window[0];
        // Integers first, then f64: host nanoseconds since boot exceed f64's exact range.
        let rel = |&(x, y): &(u64, u64)| ((x - x0) as f64, y.wrapping_sub(y0) as i64 as f64);

        let nominal = self.nominal_ns_per_tick;
        let mut slope = self.prior_ns_per_tick;
        self.rate_fitted = false;
        let mut intercept = None;
        // A rate fitted before a reset is better than a short window's.
        let min_points = if self.prior_fitted {
            self.min_points
        } else {
            self.min_slope_points
        };
        if self.window.len() >= min_points {
            // Lower convex hull, monotone chain (ticks are non-decreasing).
            self.hull.clear();
            for p in self.window.iter().map(rel) {
                if let Some(&last) = self.hull.last() {
                    if last.0 == p.0 {
                        if p.1 < last.1 {
                            self.hull.pop();
                        } else {
                            continue;
                        }
                    }
                }
                while self.hull.len() >= 2 {
                    let a = self.hull[self.hull.len() - 2];
                    let b = self.hull[self.hull.len() - 1];
                    // Keep b only if it turns left (a, b, p counter-clockwise).
                    let cross = (b.0 - a.0) * (p.1 - a.1) - (b.1 - a.1) * (p.0 - a.0);
                    if cross <= 0.0 {
                        self.hull.pop();
                    } else {
                        break;
                    }
                }
                self.hull.push(p);
            }
            let n = self.window.len() as f64;
            let mean_x = self.window.iter().map(|p| rel(p).0).sum::<f64>() / n;
            if let Some(edge) = self
                .hull
                .windows(2)
                .find(|e| e[0].0 <= mean_x && mean_x <= e[1].0)
            {
                let s = (edge[1].1 - edge[0].1) / (edge[1].0 - edge[0].0);
                if (s / nominal - 1.0).abs() <= self.max_rate_error {
                    if self.window.len() >= self.min_points {
                        slope = s;
                        intercept = Some(edge[0].1 - s * edge[0].0);
                        self.rate_fitted = true;
                    } else {
                        // The lowest line of the clamped slope (the edge's own intercept is
                        // the edge's slope's).
                        slope = s.clamp(nominal * (1.0 - MAX_DRIFT), nominal * (1.0 + MAX_DRIFT));
                    }
                }
            }
        }
        // The prior rate (short window, implausible fit) or the clamped short-window slope: the
        // lowest line of that slope.
        let intercept = intercept.unwrap_or_else(|| {
            self.window
                .iter()
                .map(rel)
                .map(|(x, y)| y - slope * x)
                .fold(f64::INFINITY, f64::min)
        });
        self.fit = Some(ClockFit {
            origin_ticks: x0,
            origin_ns: y0,
            intercept_ns: intercept,
            ns_per_tick: slope,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Exp};

    /// A device sampling every 10 ms on a clock 1 ms/s slow, delivered through a USB adapter that
    /// flushes every 16 ms, plus exponential scheduling jitter.
    fn bursty_stream(n: usize, seed: u64) -> Vec<(u64, u64, u64)> {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let jitter = Exp::new(1.0 / 300_000.0).unwrap(); // mean 0.3 ms
        let period = 10_000_000.0 * 1.001;
        let t0 = 5_000_000_000u64;
        (0..n)
            .map(|k| {
                let truth = t0 + (k as f64 * period) as u64;
                let on_wire = truth + 2_000_000; // transmission of the message
                let flush = on_wire.div_ceil(16_000_000) * 16_000_000;
                let arrival = flush + jitter.sample(&mut rng) as u64 + rng.gen_range(0..50_000);
                (k as u64, truth, arrival)
            })
            .collect()
    }

    /// A device sampling every 10 ms on a clock slow by `drift`, its messages 2 ms on the wire,
    /// delivered by an adapter whose bursts come every 3.5–4.5 ms (random: a fixed burst grid
    /// beats with the sample period, and the lower envelope follows the beat, not the drift).
    fn jittered_stream(n: usize, seed: u64, drift: f64) -> Vec<(u64, u64, u64)> {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let period = 10_000_000.0 * (1.0 + drift);
        let t0 = 5_000_000_000u64;
        let mut burst = t0;
        (0..n)
            .map(|k| {
                let truth = t0 + (k as f64 * period) as u64;
                let on_wire = truth + 2_000_000;
                while burst < on_wire {
                    burst += rng.gen_range(3_500_000..4_500_000);
                }
                (k as u64, truth, burst)
            })
            .collect()
    }

    #[test]
    fn lower_envelope_recovers_acquisition_times_through_usb_bursts() {
        let stream = bursty_stream(3000, 7);
        let mut model = ClockModel::new(10_000_000.0, 1000);
        let mut errors = Vec::new();
        let mut raw = Vec::new();
        for &(k, truth, arrival) in &stream {
            let est = model.push(k, HostTime::from_nanos(arrival));
            if k >= 500 {
                errors.push(est.as_nanos() as f64 - truth as f64);
                raw.push(arrival as f64 - truth as f64);
            }
        }
        let stats = |v: &[f64]| {
            let m = v.iter().sum::<f64>() / v.len() as f64;
            let sd = (v.iter().map(|e| (e - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
            (m, sd)
        };
        let (mean, sd) = stats(&errors);
        let (_, raw_sd) = stats(&raw);
        // The offset is the minimum delay (2 ms on the wire); the spread is what matters.
        assert!((mean - 2.0e6).abs() < 0.5e6, "mean offset {mean} ns");
        assert!(sd < 0.2e6, "estimate spread {sd} ns");
        assert!(raw_sd > 10.0 * sd, "raw spread {raw_sd} ns vs {sd} ns");
        let ppm = model.fit().unwrap().rate_error_ppm(10_000_000.0);
        assert!((ppm - 1000.0).abs() < 50.0, "rate error {ppm} ppm");
    }

    #[test]
    fn estimate_never_after_arrival_and_resets_on_counter_decrease() {
        let mut model = ClockModel::new(10_000_000.0, 100);
        for k in 0..50u64 {
            let arrival =
                HostTime::from_nanos(1_000_000_000 + k * 10_000_000 + (k % 3) * 1_000_000);
            assert!(model.push(k, arrival) <= arrival);
        }
        let before = model.fit().unwrap();
        model.push(3, HostTime::from_nanos(9_000_000_000));
        assert_ne!(model.fit().unwrap(), before);
        assert_eq!(model.window.len(), 1);
    }

    #[test]
    fn a_short_window_fits_only_the_offset_and_a_reset_keeps_the_rate() {
        let stream = bursty_stream(3000, 11);
        let mut model = ClockModel::new(10_000_000.0, 1000);
        for &(k, _, arrival) in &stream[..400] {
            model.push(k, HostTime::from_nanos(arrival));
            assert!(!model.rate_known(), "rate known after {} samples", k + 1);
        }
        for &(k, _, arrival) in &stream[400..] {
            model.push(k, HostTime::from_nanos(arrival));
        }
        assert!(model.rate_known());
        let fitted = model.fit().unwrap().ns_per_tick;
        model.reset();
        model.push(0, HostTime::from_nanos(100_000_000_000));
        assert!(!model.rate_known());
        assert_eq!(model.fit().unwrap().ns_per_tick, fitted);
    }

    #[test]
    fn the_first_seconds_follow_the_drift_too() {
        // A 300 ppm device, seconds 1 to 4.5 of a 1000-pair window (before its rate is reported):
        // the nominal rate alone puts the last of them 1 ms earlier than the first.
        for seed in [3, 4, 5, 6, 7, 8, 9, 10] {
            let stream = jittered_stream(450, seed, 300e-6);
            let mut model = ClockModel::new(10_000_000.0, 1000);
            let mut errors = Vec::new();
            for &(k, truth, arrival) in &stream {
                let est = model.push(k, HostTime::from_nanos(arrival));
                if k >= 100 {
                    errors.push(est.as_nanos() as f64 - truth as f64);
                }
            }
            assert!(!model.rate_known());
            let lo = errors.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = errors.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            // About the 2 ms on the wire (the minimum delay) throughout: measured 1.79-2.48 ms
            // over seeds 3-10; the nominal rate alone gave 0.71-2.00 ms.
            assert!(lo > 1.4e6 && hi < 2.6e6, "seed {seed}: {lo} … {hi} ns");
        }
    }

    #[test]
    fn short_window_uses_nominal_rate() {
        let mut model = ClockModel::new(10_000_000.0, 100);
        model.push(0, HostTime::from_nanos(1_000_000_000));
        let est = model.push(1, HostTime::from_nanos(1_030_000_000));
        // Nominal 10 ms per tick from the lowest line: tick 1 is at 1.010 s.
        assert_eq!(est.as_nanos(), 1_010_000_000);
    }
}
