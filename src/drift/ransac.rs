//! The RANSAC filter of a frame pair's distance estimates, given the orientation the sensor
//! measured (DESIGN.md): the measured relative tilt and yaw fix the plane's slopes b and c, so
//! each estimate alone fixes a plane (its offset a_i = d_i − b·x_i − c·y_i); the estimates within
//! one standard deviation of their own uncertainty of that plane are its supporters; the plane
//! with the most support gives the inliers, and the offset is refitted on them (weighted by
//! 1/σ²). Deterministic (every estimate is tried), O(n²) for the ~100 patches of a frame, and
//! allocation-free: the caller's buffer receives the inlier flags.

/// One patch's elevational distance estimate at its centre (B-scan mm).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DistanceEstimate {
    pub x_mm: f64,
    pub y_mm: f64,
    pub distance_mm: f64,
    /// Its standard deviation (> 0).
    pub sd_mm: f64,
}

/// The filtered plane d = a + b·x + c·y.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FilteredPlane {
    pub a: f64,
    pub b: f64,
    pub c: f64,
    /// The offset's standard deviation from the inliers' uncertainties.
    pub a_sd: f64,
    pub inliers: usize,
    pub outliers: usize,
}

/// The plane's slopes for a measured relative tilt (about x) and yaw (about y), radians: a tilt
/// moves depth y by y·tan(tilt) in elevation, a yaw moves lateral x by −x·tan(yaw).
pub fn slopes(tilt: f64, yaw: f64) -> (f64, f64) {
    (-yaw.tan(), tilt.tan())
}

/// Filters `estimates` with the slopes `b`, `c` fixed; `inlier` receives one flag per estimate.
/// `None` when there is no estimate.
pub fn filter(
    estimates: &[DistanceEstimate],
    b: f64,
    c: f64,
    inlier: &mut Vec<bool>,
) -> Option<FilteredPlane> {
    inlier.clear();
    inlier.resize(estimates.len(), false);
    let offset = |e: &DistanceEstimate| e.distance_mm - b * e.x_mm - c * e.y_mm;
    let supports = |a: f64, e: &DistanceEstimate| (offset(e) - a).abs() <= e.sd_mm;
    // The candidate with most supporters; among equals, the one whose supporters sit closest.
    let mut best: Option<(usize, f64, f64)> = None;
    for candidate in estimates {
        let a = offset(candidate);
        let (mut count, mut spread) = (0usize, 0.0);
        for e in estimates {
            if supports(a, e) {
                count += 1;
                spread += ((offset(e) - a) / e.sd_mm).powi(2);
            }
        }
        let better = match best {
            None => true,
            Some((n, s, _)) => count > n || (count == n && spread < s),
        };
        if better {
            best = Some((count, spread, a));
        }
    }
    let (_, _, a0) = best?;
    let (mut w_sum, mut wa_sum) = (0.0, 0.0);
    for (flag, e) in inlier.iter_mut().zip(estimates) {
        *flag = supports(a0, e);
        if *flag {
            let w = 1.0 / (e.sd_mm * e.sd_mm);
            w_sum += w;
            wa_sum += w * offset(e);
        }
    }
    let inliers = inlier.iter().filter(|&&f| f).count();
    Some(FilteredPlane {
        a: wa_sum / w_sum,
        b,
        c,
        a_sd: w_sum.recip().sqrt(),
        inliers,
        outliers: estimates.len() - inliers,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grid of patches on the plane d = a + b x + c y, each with noise within its sd, and
    /// `outliers` of them biased (correlation lost to structure reads as extra distance).
    fn estimates(a: f64, b: f64, c: f64, outliers: &[usize]) -> Vec<DistanceEstimate> {
        let mut v = Vec::new();
        for i in 0..6 {
            for j in 0..8 {
                let (x, y) = (2.0 + 4.0 * i as f64, 5.0 + 4.0 * j as f64);
                let k = v.len();
                // Deterministic noise within ±0.6 sd.
                let noise = 0.6 * ((k as f64 * 1.7).sin()) * 0.05;
                let bias = if outliers.contains(&k) {
                    0.4 + 0.01 * k as f64
                } else {
                    0.0
                };
                v.push(DistanceEstimate {
                    x_mm: x,
                    y_mm: y,
                    distance_mm: a + b * x + c * y + noise + bias,
                    sd_mm: 0.05,
                });
            }
        }
        v
    }

    #[test]
    fn planted_outliers_are_found_and_the_offset_refitted_without_them() {
        let (a, tilt, yaw) = (0.3, 0.2f64.to_radians(), -0.1f64.to_radians());
        let (b, c) = slopes(tilt, yaw);
        let planted: Vec<usize> = (0..48).step_by(4).collect(); // 12 of 48
        let e = estimates(a, b, c, &planted);
        let mut flags = Vec::new();
        let p = filter(&e, b, c, &mut flags).unwrap();
        assert_eq!(p.outliers, planted.len());
        for (k, &f) in flags.iter().enumerate() {
            assert_eq!(f, !planted.contains(&k), "estimate {k}");
        }
        assert!((p.a - a).abs() < 0.01, "{p:?}");
        // The plain weighted mean is pulled by the outliers.
        let mean = e
            .iter()
            .map(|d| d.distance_mm - b * d.x_mm - c * d.y_mm)
            .sum::<f64>()
            / e.len() as f64;
        assert!(mean - a > 0.1, "{mean}");
    }

    #[test]
    fn clean_estimates_are_all_inliers_and_none_is_none() {
        let (b, c) = slopes(0.0, 0.0);
        let e = estimates(0.15, b, c, &[]);
        let mut flags = Vec::new();
        let p = filter(&e, b, c, &mut flags).unwrap();
        assert_eq!((p.inliers, p.outliers), (48, 0));
        assert!((p.a - 0.15).abs() < 0.01);
        assert!(filter(&[], b, c, &mut flags).is_none());
    }

    #[test]
    fn filtering_allocates_nothing_once_the_buffer_is_grown() {
        let (b, c) = slopes(0.01, 0.02);
        let e = estimates(0.2, b, c, &[3, 9]);
        let mut flags = Vec::with_capacity(64);
        let info = allocation_counter::measure(|| {
            filter(&e, b, c, &mut flags);
        });
        assert_eq!(info.count_total, 0);
    }
}
