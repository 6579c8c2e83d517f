//! The payloads of the daemon's iceoryx2 services, `#[repr(C)]` with fixed type names so that
//! other processes and languages (python/freehand_pose.py) match them. docs/pose-stream.md
//! documents every field; a layout test keeps the two equal.

use iceoryx2::prelude::ZeroCopySend;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::Serialize;

/// Bits of [`PoseSample::flags`].
pub mod flags {
    /// The MT9-B's orientation at the frame: interpolated between two samples.
    pub const ORIENTATION_INTERPOLATED: u32 = 1 << 0;
    /// Extrapolated past the last sample (the next one was late) or before the first.
    pub const ORIENTATION_EXTRAPOLATED: u32 = 1 << 1;
    /// No orientation (sensor silent, or no calibration): the corrected pose follows the images.
    pub const ORIENTATION_MISSING: u32 = 1 << 2;
    /// The images could not be tracked (no decorrelation curves, or the frame did not match its
    /// references): the sensorless pose did not move.
    pub const SENSORLESS_LOST: u32 = 1 << 3;
    /// The MT9-B's heading disagrees with the images' (a magnetic disturbance,
    /// `crate::drift::magnetic`): the correction takes the heading from the images here, tilt
    /// and roll from the sensor. Set on the first pose from the frame the disturbance is seen
    /// at, and on the final revision of the frames since it began.
    pub const MAGNETIC_DISTURBANCE: u32 = 1 << 4;
    /// The first frame of a sweep.
    pub const SWEEP_START: u32 = 1 << 5;
    /// The last frame of a sweep (on its final revision).
    pub const SWEEP_END: u32 = 1 << 6;
    /// Frames dropped before this one (a lagging stage): its relative motion spans them.
    pub const FRAMES_DROPPED_BEFORE: u32 = 1 << 7;
    /// In a sweep, slower than `tracking.speed_range_mm_s` (over the sweep window).
    pub const SPEED_BELOW_RANGE: u32 = 1 << 8;
    /// In a sweep, faster than `tracking.speed_range_mm_s`.
    pub const SPEED_ABOVE_RANGE: u32 = 1 << 9;
}

/// One frame's pose: published once when the frame is tracked (revision 0) and again when the
/// sweep's correction is final (revision 1).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, ZeroCopySend)]
#[repr(C)]
#[type_name("freehand::PoseSample")]
pub struct PoseSample {
    /// The digitiser's frame number.
    pub frame: u64,
    /// The frame's acquisition time, host CLOCK_MONOTONIC ns.
    pub acquired_ns: u64,
    /// When this sample was published, host CLOCK_MONOTONIC ns.
    pub published_ns: u64,
    /// 0: as first published; 1: the sweep's final correction.
    pub revision: u32,
    /// The sweep the frame belongs to (0: before the first sweep).
    pub sweep: u32,
    /// [`flags`].
    pub flags: u32,
    pub reserved: u32,
    /// The sensorless pose (images only): `recon_from_bscan`, mm, quaternion (w, x, y, z).
    pub sensorless_translation_mm: [f64; 3],
    pub sensorless_rotation_wxyz: [f64; 4],
    /// The drift-corrected pose: `recon_from_bscan`, mm, quaternion (w, x, y, z).
    pub corrected_translation_mm: [f64; 3],
    pub corrected_rotation_wxyz: [f64; 4],
    /// Standard deviations of the sensorless elevation (mm), tilt and yaw (rad), accumulated.
    pub elevation_sd_mm: f64,
    pub tilt_sd_rad: f64,
    pub yaw_sd_rad: f64,
    /// Tracking quality in [0, 1]: the share of patch distances the plane fits kept.
    pub quality: f64,
}

/// A pose as (translation, scalar-first quaternion).
pub fn to_wire(pose: &Isometry3<f64>) -> ([f64; 3], [f64; 4]) {
    let t = pose.translation.vector;
    let q = pose.rotation.quaternion();
    ([t.x, t.y, t.z], [q.w, q.i, q.j, q.k])
}

/// The pose a (translation, scalar-first quaternion) pair describes (re-normalised).
pub fn from_wire(translation: [f64; 3], rotation_wxyz: [f64; 4]) -> Isometry3<f64> {
    let [w, x, y, z] = rotation_wxyz;
    Isometry3::from_parts(
        Translation3::new(translation[0], translation[1], translation[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    )
}

impl PoseSample {
    pub fn sensorless(&self) -> Isometry3<f64> {
        from_wire(
            self.sensorless_translation_mm,
            self.sensorless_rotation_wxyz,
        )
    }

    pub fn corrected(&self) -> Isometry3<f64> {
        from_wire(self.corrected_translation_mm, self.corrected_rotation_wxyz)
    }
}

/// The user header of an envelope sample (the payload is the frame's `[f32]` intensities,
/// vector after vector).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, ZeroCopySend)]
#[repr(C)]
#[type_name("freehand::EnvelopeHeader")]
pub struct EnvelopeHeader {
    pub frame: u64,
    pub acquired_ns: u64,
    pub vectors: u32,
    pub samples: u32,
    /// Lateral distance between vectors and axial distance between envelope samples, mm.
    pub vector_pitch_mm: f64,
    pub sample_spacing_mm: f64,
}

/// The digitiser's and the MT9-B's states in [`Status`].
pub mod state {
    pub const WAITING: u32 = 0;
    pub const RUNNING: u32 = 1;
    /// Connected before but silent now (unplugged, reconnecting; the digitiser's producer gone).
    pub const LOST: u32 = 2;
    /// The digitiser's producer runs but has committed no frame for [`STALL`](crate::daemon::rf_stage::STALL).
    pub const STALLED: u32 = 3;
}

/// Counters of every stage, published once a second and on a change of state.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, ZeroCopySend)]
#[repr(C)]
#[type_name("freehand::Status")]
pub struct Status {
    pub published_ns: u64,
    pub uptime_ns: u64,
    /// RF stage: frames read, lost in the ring, torn, producer restarts, dropped because the
    /// tracking stage lagged.
    pub rf_frames: u64,
    pub rf_lost: u64,
    pub rf_torn: u64,
    pub rf_reattached: u64,
    pub rf_dropped: u64,
    /// MT9-B: samples received, dropped by the device or the link, checksum errors, gaps, link
    /// losses, samples dropped because the tracking stage lagged.
    pub sensor_samples: u64,
    pub sensor_dropped: u64,
    pub sensor_checksum_errors: u64,
    pub sensor_gaps: u64,
    pub sensor_link_losses: u64,
    pub sensor_queue_dropped: u64,
    /// Tracking stage: frames tracked, orientation interpolated / extrapolated / missing, frames
    /// that waited for the sensor past their deadline.
    pub tracked: u64,
    pub orientation_interpolated: u64,
    pub orientation_extrapolated: u64,
    pub orientation_missing: u64,
    pub sensorless_lost: u64,
    /// Publishing: pose samples sent, dropped because the publisher lagged.
    pub poses_published: u64,
    pub poses_dropped: u64,
    pub envelopes_published: u64,
    /// [`state`] of the digitiser and the MT9-B.
    pub digitiser_state: u32,
    pub sensor_state: u32,
    /// The current sweep's number and whether it is on (1) or not (0).
    pub sweep: u32,
    pub in_sweep: u32,
    /// 1 when a calibration file is in use, and its R_SB (w, x, y, z) and sensor offset (s).
    pub calibrated: u32,
    pub reserved: u32,
    pub r_sb_wxyz: [f64; 4],
    pub sensor_offset_s: f64,
    /// The MT9-B's clock rate error, ppm (NaN while unknown).
    pub sensor_clock_ppm: f64,
}

/// Requests on the control event service (event ids).
pub mod control {
    /// Start a sweep at the next frame (ends the current one first).
    pub const START_SWEEP: usize = 1;
    /// End the current sweep at the last frame.
    pub const END_SWEEP: usize = 2;
    /// Forget the tracking state and the sensor's samples, as after a start.
    pub const RESET: usize = 3;
    /// Start recording what the daemon receives into a new directory under `[record] dir`.
    pub const START_RECORDING: usize = 4;
    /// Stop the recording.
    pub const STOP_RECORDING: usize = 5;
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{align_of, size_of};

    /// docs/pose-stream.md and python/freehand_pose.py give these sizes.
    #[test]
    fn payload_layouts_are_the_documented_ones() {
        assert_eq!(size_of::<PoseSample>(), 184);
        assert_eq!(align_of::<PoseSample>(), 8);
        assert_eq!(size_of::<EnvelopeHeader>(), 40);
        assert_eq!(size_of::<Status>(), 240);
    }

    #[test]
    fn poses_round_trip_through_the_wire_form() {
        let p = Isometry3::from_parts(
            Translation3::new(1.0, -2.0, 3.5),
            UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3),
        );
        let (t, q) = to_wire(&p);
        let back = from_wire(t, q);
        assert!((back.translation.vector - p.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&p.rotation) < 1e-12);
    }
}
