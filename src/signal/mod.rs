//! Signal processing of RF frames: bandpass filtering and envelope detection.
//!
//! [`EnvelopeDetector`] turns each RF vector into its envelope in one frequency-domain pass: a
//! real FFT, the band's positive-frequency bins weighted by the bandpass and moved down to
//! baseband (the analytic signal, shifted), one short inverse FFT that lands directly on the
//! decimated sample grid, and the magnitude. The envelope needs far fewer samples than the RF
//! (its bandwidth is the band's, 5 MHz, not the 66.67 MHz sample rate), so decimating inside the
//! inverse transform is exact and does most of the saving. Optional log compression maps the
//! envelope to a display dynamic range.
//!
//! The same spectrum gives each frame's electronic-noise estimate: the bins above the band,
//! where there is no echo and white noise has the band's density, brought to baseband by a
//! second short inverse transform and scaled to the noise the envelope sees
//! ([`EnvelopeFrame::noise`], used by the sensorless tracker's noise compensation).
//!
//! Real-time: plans, weights and buffers are made once in [`EnvelopeDetector::new`];
//! [`EnvelopeDetector::process`] allocates nothing (tested with a counting allocator).

mod envelope;

pub use envelope::{
    log_level, EnvelopeConfig, EnvelopeDetector, EnvelopeError, EnvelopeFrame, EnvelopeGeometry,
};
