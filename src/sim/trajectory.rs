//! Probe trajectories: the pose of the B-scan, `phantom_from_bscan`, at any time.
//!
//! Rotations are about the frame's centre c = (width/2, depth/2, 0), in the order of the design's
//! correction C = Rz(roll)·Ry(yaw)·Rx(tilt): tilt about x, yaw about y, roll about z (B-scan axes).

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;

/// A finite, positive number (NaN is not).
pub(crate) fn positive(x: f64) -> bool {
    x.is_finite() && x > 0.0
}

pub use crate::orientation::rotation;

/// How the probe moves.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum TrajectorySpec {
    /// Elevational sweep in legs (signed lengths: `[20]`, or `[15, -8]` to turn back part way),
    /// with speed variation, a deliberate rotation spread over the sweep, hand tremor and
    /// probe-pressure jitter.
    Sweep {
        legs_mm: Vec<f64>,
        speed_mm_s: f64,
        /// Fractional speed variation (0.3: ±30%, at 0.4 Hz).
        #[serde(default)]
        speed_variation: f64,
        /// Total tilt, yaw and roll added linearly over the sweep, degrees.
        #[serde(default)]
        rotation_deg: [f64; 3],
        /// Tremor: lateral/elevational amplitude (mm) and angular amplitude (degrees), 8–11 Hz.
        #[serde(default)]
        tremor_mm: f64,
        #[serde(default)]
        tremor_deg: f64,
        /// Axial jitter from probe pressure, mm, about 1.5 Hz.
        #[serde(default)]
        pressure_mm: f64,
        /// Holds along the way: the probe stops (tremor and pressure go on) once it has
        /// travelled `at_mm` of the legs' path, for `hold_s`.
        #[serde(default)]
        pauses: Vec<Pause>,
    },
    /// The mechanism experiment: a grid of tilts × yaws, each held still.
    Mechanism {
        tilts_deg: Vec<f64>,
        yaws_deg: Vec<f64>,
        hold_s: f64,
    },
    /// Sinusoidal rotations about every axis and translations, as for the plane calibration.
    Wobble {
        duration_s: f64,
        /// Amplitudes: tilt, yaw, roll (degrees) and lateral, axial, elevational (mm).
        amplitude_deg: [f64; 3],
        amplitude_mm: [f64; 3],
        /// Base frequency; the axes run at incommensurate multiples of it.
        frequency_hz: f64,
    },
    /// Periodic motion for temporal calibration: axial translation (mm) and tilt (degrees).
    Periodic {
        duration_s: f64,
        frequency_hz: f64,
        axial_mm: f64,
        tilt_deg: f64,
    },
}

/// A hold of a sweep: where along the path (mm travelled, every leg counted as positive) and
/// how long.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pause {
    pub at_mm: f64,
    pub hold_s: f64,
}

/// The sweep's speed variation runs at this frequency.
const SPEED_VARIATION_HZ: f64 = 0.4;

/// A hand's sweep (one with speed variation) ends with the probe held at least this long after
/// its path is done (s): the operator stops, then stops recording. (While every seed's
/// variation started at the same phase, every such sweep was done about this much early.)
const STILL_END_S: f64 = 0.1;

/// Distance travelled after `moving_s` of motion: ∫ v(1 + a sin(2π f τ + φ)) dτ.
fn travelled_mm(speed_mm_s: f64, variation: f64, phase: f64, moving_s: f64) -> f64 {
    let w = TAU * SPEED_VARIATION_HZ;
    speed_mm_s * (moving_s + variation * (phase.cos() - (w * moving_s + phase).cos()) / w)
}

/// The motion time at which `travelled_mm` reaches `at_mm` (it increases: the speed stays above
/// 0.1 v since the variation is below 0.9), by bisection.
fn moving_time_at(speed_mm_s: f64, variation: f64, phase: f64, at_mm: f64) -> f64 {
    let (mut lo, mut hi) = (0.0, at_mm / (speed_mm_s * (1.0 - variation)).max(1e-9));
    for _ in 0..64 {
        let mid = 0.5 * (lo + hi);
        if travelled_mm(speed_mm_s, variation, phase, mid) < at_mm {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

impl TrajectorySpec {
    /// The mechanism experiment of the paper: 11 tilts from −16.4° to +2.2°, 7 yaws from −5.5°
    /// to +5.5°.
    pub fn mechanism(hold_s: f64) -> TrajectorySpec {
        TrajectorySpec::Mechanism {
            tilts_deg: (0..11).map(|i| -16.4 + 1.86 * i as f64).collect(),
            yaws_deg: (0..7).map(|i| -5.5 + 11.0 / 6.0 * i as f64).collect(),
            hold_s,
        }
    }

    /// How long the motion lasts with the scenario's `seed`. A sweep: its legs at the mean
    /// speed and its holds; with speed variation, also at least [`STILL_END_S`] past where its
    /// path is done (later where the seed's variation runs slow).
    pub fn duration_s(&self, seed: u64) -> f64 {
        match self {
            TrajectorySpec::Sweep {
                legs_mm,
                speed_mm_s,
                speed_variation,
                pauses,
                ..
            } => {
                let total = legs_mm.iter().map(|l| l.abs()).sum::<f64>();
                let mut moving = total / speed_mm_s.max(1e-9);
                if *speed_variation > 0.0 {
                    let phase = speed_phase(seed);
                    let done = moving_time_at(*speed_mm_s, *speed_variation, phase, total);
                    moving = moving.max(done + STILL_END_S);
                }
                moving + pauses.iter().map(|p| p.hold_s).sum::<f64>()
            }
            TrajectorySpec::Mechanism {
                tilts_deg,
                yaws_deg,
                hold_s,
            } => (tilts_deg.len() * yaws_deg.len()) as f64 * hold_s,
            TrajectorySpec::Wobble { duration_s, .. }
            | TrajectorySpec::Periodic { duration_s, .. } => *duration_s,
        }
    }

    pub fn check(&self) -> Result<(), String> {
        match self {
            TrajectorySpec::Sweep {
                legs_mm,
                speed_mm_s,
                speed_variation,
                pauses,
                ..
            } => {
                if legs_mm.is_empty()
                    || !positive(*speed_mm_s)
                    || !(0.0..0.9).contains(speed_variation)
                {
                    return Err(
                        "a sweep needs legs, a positive speed and a speed variation below 0.9"
                            .into(),
                    );
                }
                let path: f64 = legs_mm.iter().map(|l| l.abs()).sum();
                for (i, p) in pauses.iter().enumerate() {
                    if !(p.at_mm.is_finite()
                        && (0.0..=path).contains(&p.at_mm)
                        && positive(p.hold_s))
                    {
                        return Err(format!(
                            "pause {i}: at_mm must lie on the path (0 to {path} mm) and hold_s \
                             be positive, not {} mm, {} s",
                            p.at_mm, p.hold_s
                        ));
                    }
                }
            }
            TrajectorySpec::Mechanism {
                tilts_deg,
                yaws_deg,
                hold_s,
            } => {
                if tilts_deg.is_empty() || yaws_deg.is_empty() || !positive(*hold_s) {
                    return Err("the mechanism needs tilts, yaws and a positive hold".into());
                }
            }
            TrajectorySpec::Wobble {
                duration_s,
                frequency_hz,
                ..
            }
            | TrajectorySpec::Periodic {
                duration_s,
                frequency_hz,
                ..
            } => {
                if !(positive(*duration_s) && positive(*frequency_hz)) {
                    return Err("duration and frequency must be positive".into());
                }
            }
        }
        Ok(())
    }

    /// `phantom_from_bscan` at time `t` (s) for a frame whose centre is `centre` (B-scan mm)
    /// and whose origin starts at `start` (phantom mm).
    /// `seed` (the scenario's) sets where in their cycles the hand's tremor, the probe's
    /// pressure and the sweep's speed variation are ([`hand_phases`]): a different hand each
    /// seed.
    pub fn pose(
        &self,
        t: f64,
        start: Vector3<f64>,
        centre: Vector3<f64>,
        seed: u64,
    ) -> Isometry3<f64> {
        let (offset, rot) = self.motion(t, seed);
        // Rotate about the frame centre, then translate.
        let about_centre = Isometry3::from_parts(Translation3::from(centre), rot)
            * Isometry3::translation(-centre.x, -centre.y, -centre.z);
        Isometry3::translation(start.x + offset.x, start.y + offset.y, start.z + offset.z)
            * about_centre
    }

    /// Translation (phantom axes = B-scan axes at rest) and rotation at `t`.
    fn motion(&self, t: f64, seed: u64) -> (Vector3<f64>, UnitQuaternion<f64>) {
        match self {
            TrajectorySpec::Sweep {
                legs_mm,
                speed_mm_s,
                speed_variation,
                rotation_deg,
                tremor_mm,
                tremor_deg,
                pressure_mm,
                pauses,
            } => {
                let phase = hand_phases(seed);
                // The motion clock stands still during a pause: the time moved so far is t less
                // the holds begun, a hold under way counted up to now.
                let mut moving = t;
                let mut held = 0.0;
                let mut starts: Vec<(f64, f64)> = pauses
                    .iter()
                    .map(|p| {
                        let at = moving_time_at(
                            *speed_mm_s,
                            *speed_variation,
                            phase[SPEED_PHASE],
                            p.at_mm,
                        );
                        (at, p.hold_s)
                    })
                    .collect();
                starts.sort_by(|a, b| a.0.total_cmp(&b.0));
                for (at, hold) in starts {
                    if t < at + held {
                        break;
                    }
                    moving = (t - held - hold).max(at);
                    held += hold;
                }
                let travelled =
                    travelled_mm(*speed_mm_s, *speed_variation, phase[SPEED_PHASE], moving);
                let total: f64 = legs_mm.iter().map(|l| l.abs()).sum();
                let travelled = travelled.clamp(0.0, total);
                let mut z = 0.0;
                let mut left = travelled;
                for leg in legs_mm {
                    let step = left.min(leg.abs());
                    z += step * leg.signum();
                    left -= step;
                }
                let frac = if total > 0.0 { travelled / total } else { 0.0 };
                let tremor = |freq: f64, phase: f64| (TAU * freq * t + phase).sin();
                let offset = Vector3::new(
                    tremor_mm * tremor(9.0, phase[0]),
                    pressure_mm * tremor(1.5, phase[1]),
                    z + tremor_mm * tremor(10.3, phase[2]),
                );
                let d = |i: usize| {
                    (rotation_deg[i] * frac + tremor_deg * tremor(8.1 + i as f64, phase[3 + i]))
                        .to_radians()
                };
                (offset, rotation(d(0), d(1), d(2)))
            }
            TrajectorySpec::Mechanism {
                tilts_deg,
                yaws_deg,
                hold_s,
            } => {
                let n = tilts_deg.len() * yaws_deg.len();
                let k = ((t / hold_s) as usize).min(n - 1);
                let (tilt, yaw) = (tilts_deg[k / yaws_deg.len()], yaws_deg[k % yaws_deg.len()]);
                (
                    Vector3::zeros(),
                    rotation(tilt.to_radians(), yaw.to_radians(), 0.0),
                )
            }
            TrajectorySpec::Wobble {
                amplitude_deg,
                amplitude_mm,
                frequency_hz,
                ..
            } => {
                let s = |mult: f64, phase: f64| (TAU * frequency_hz * mult * t + phase).sin();
                let offset = Vector3::new(
                    amplitude_mm[0] * s(1.0, 0.0),
                    amplitude_mm[1] * s(1.37, 0.5),
                    amplitude_mm[2] * s(0.71, 1.0),
                );
                let r = rotation(
                    (amplitude_deg[0] * s(1.13, 0.2)).to_radians(),
                    (amplitude_deg[1] * s(0.89, 0.9)).to_radians(),
                    (amplitude_deg[2] * s(1.61, 1.7)).to_radians(),
                );
                (offset, r)
            }
            TrajectorySpec::Periodic {
                frequency_hz,
                axial_mm,
                tilt_deg,
                ..
            } => {
                let s = (TAU * frequency_hz * t).sin();
                (
                    Vector3::new(0.0, axial_mm * s, 0.0),
                    rotation((tilt_deg * s).to_radians(), 0.0, 0.0),
                )
            }
        }
    }
}

/// Where the hand's tremor (lateral, elevational, about the three axes), the probe's pressure
/// and the sweep's speed variation start in their cycles, radians, drawn from the scenario's
/// seed (SplitMix64). Why: with one phase for every seed, every sweep's first frame carried the
/// same tremor (+0.018 mm elevational) and every sweep sped up from its start, and any reading
/// of a sweep's ends was off the same way on every data set.
fn hand_phases(seed: u64) -> [f64; 7] {
    let mut state = seed ^ 0x6a09_e667_f3bc_c908;
    std::array::from_fn(|_| {
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        TAU * (z >> 11) as f64 / (1u64 << 53) as f64
    })
}

/// The speed variation's place in [`hand_phases`] (the tremor's and the pressure's before it).
const SPEED_PHASE: usize = 6;

/// Where the sweep's speed variation starts in its cycle ([`hand_phases`]).
fn speed_phase(seed: u64) -> f64 {
    hand_phases(seed)[SPEED_PHASE]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A sweep without rotation, tremor or pressure.
    fn sweep(
        legs_mm: Vec<f64>,
        speed_mm_s: f64,
        speed_variation: f64,
        pauses: Vec<Pause>,
    ) -> TrajectorySpec {
        TrajectorySpec::Sweep {
            legs_mm,
            speed_mm_s,
            speed_variation,
            rotation_deg: [0.0; 3],
            tremor_mm: 0.0,
            tremor_deg: 0.0,
            pressure_mm: 0.0,
            pauses,
        }
    }

    /// Each seed is another hand: the tremor at a sweep's first frame differs from seed to seed
    /// (over 200 seeds its elevational part spreads over the whole ± amplitude, about zero), and
    /// one seed gives the same motion every time.
    #[test]
    fn the_hands_tremor_starts_where_the_seed_says() {
        let t = TrajectorySpec::Sweep {
            legs_mm: vec![4.0],
            speed_mm_s: 2.5,
            speed_variation: 0.2,
            rotation_deg: [0.8, 0.4, 0.2],
            tremor_mm: 0.02,
            tremor_deg: 0.1,
            pressure_mm: 0.05,
            pauses: vec![],
        };
        let at_start = |seed: u64| t.pose(0.0, Vector3::zeros(), Vector3::zeros(), seed);
        assert_eq!(at_start(7), at_start(7));
        let z: Vec<f64> = (0..200).map(|seed| at_start(seed).translation.z).collect();
        let mean = z.iter().sum::<f64>() / z.len() as f64;
        let (low, high) = z
            .iter()
            .fold((f64::MAX, f64::MIN), |(l, h), &v| (l.min(v), h.max(v)));
        assert!(mean.abs() < 0.004, "mean {mean} mm");
        assert!(low < -0.018 && high > 0.018, "{low} .. {high} mm");
        let turns: Vec<f64> = (0..3)
            .map(|seed| {
                at_start(seed)
                    .rotation
                    .angle_to(&at_start(seed + 100).rotation)
            })
            .collect();
        assert!(turns.iter().all(|&a| a > 1e-4), "{turns:?}");
    }

    #[test]
    fn sweep_with_a_direction_change_goes_out_and_back() {
        let t = sweep(vec![10.0, -4.0], 5.0, 0.0, vec![]);
        assert!((t.duration_s(0) - 2.8).abs() < 1e-12);
        let z = |time: f64| {
            t.pose(time, Vector3::zeros(), Vector3::new(19.0, 20.0, 0.0), 0)
                .translation
                .vector
                .z
        };
        assert!((z(1.0) - 5.0).abs() < 1e-9);
        assert!((z(2.0) - 10.0).abs() < 1e-9);
        assert!((z(2.8) - 6.0).abs() < 1e-9);
    }

    /// Over seeds whose speed variation starts slow or fast, the probe holds where it says, for
    /// as long, has gone the whole path by the end and is held there for the last 0.1 s.
    #[test]
    fn a_pause_holds_the_probe_where_it_says_and_for_as_long() {
        let t = sweep(
            vec![6.0, -2.0],
            2.0,
            0.4,
            vec![Pause {
                at_mm: 5.0,
                hold_s: 0.7,
            }],
        );
        assert!(t.check().is_ok());
        let mut later = 0;
        for seed in 0..8 {
            let duration = t.duration_s(seed);
            // 8 mm at 2 mm/s and the hold, or longer where the seed's variation runs slow.
            assert!(duration >= 4.7 - 1e-12, "seed {seed}: {duration} s");
            later += usize::from(duration > 4.7 + 1e-6);
            let z = |time: f64| {
                t.pose(time, Vector3::zeros(), Vector3::zeros(), seed)
                    .translation
                    .vector
                    .z
            };
            let start = moving_time_at(2.0, 0.4, speed_phase(seed), 5.0);
            assert!((z(start) - 5.0).abs() < 1e-9);
            assert!((z(start + 0.35) - 5.0).abs() < 1e-9);
            assert!((z(start + 0.7) - 5.0).abs() < 1e-9);
            assert!(z(start + 0.75) > 5.0 && z(start - 0.05) < 5.0);
            // Past the turn, the whole path done and held by the end.
            for before in [0.0, STILL_END_S] {
                assert!((z(duration - before) - 4.0).abs() < 1e-9, "seed {seed}");
            }
        }
        assert!((1..8).contains(&later), "{later} of 8 seeds run longer");
        let bad = sweep(
            vec![6.0],
            2.0,
            0.0,
            vec![Pause {
                at_mm: 7.0,
                hold_s: 0.5,
            }],
        );
        assert!(bad.check().unwrap_err().contains("pause 0"));
    }

    #[test]
    fn rotations_are_about_the_frame_centre_and_the_mechanism_has_77_orientations() {
        let m = TrajectorySpec::mechanism(1.0);
        assert!((m.duration_s(0) - 77.0).abs() < 1e-12);
        let centre = Vector3::new(19.0, 20.0, 0.0);
        let pose = m.pose(0.5, Vector3::zeros(), centre, 0);
        // The centre does not move; the first orientation is tilt −16.4°, yaw −5.5°.
        assert!(
            (pose * nalgebra::Point3::from(centre) - nalgebra::Point3::from(centre)).norm() < 1e-9
        );
        let expected = rotation((-16.4f64).to_radians(), (-5.5f64).to_radians(), 0.0);
        assert!(pose.rotation.angle_to(&expected) < 1e-12);
        let last = m.pose(76.5, Vector3::zeros(), centre, 0);
        assert!(
            last.rotation
                .angle_to(&rotation(2.2f64.to_radians(), 5.5f64.to_radians(), 0.0))
                < 1e-9
        );
    }
}
