//! A session's RF frames as the 8-bit B-mode images the sequence export writes and the volume
//! reconstruction pastes: envelope, log-compressed to [`BMODE_DYNAMIC_RANGE_DB`], rounded to
//! 0–255; one frame at a time (memory is one frame's, not the session's).

use super::export::ExportError;
use super::SessionDir;
use crate::capture::rf::{RfReader, RfRecord};
use crate::capture::sequence::{Element, ImageGeometry, ImageOrientation, BMODE_DYNAMIC_RANGE_DB};
use crate::signal::{EnvelopeConfig, EnvelopeDetector, EnvelopeFrame};
use freehand_digitiser::RfFrame;
use nalgebra::Matrix4;

/// The B-mode frames of a session's RF capture, in order.
pub struct BModeFrames {
    reader: RfReader,
    envelope: EnvelopeDetector,
    rf: RfFrame,
    frame: EnvelopeFrame,
    bmode: Vec<f32>,
    image: ImageGeometry,
}

impl BModeFrames {
    /// Opens the session's RF capture.
    pub fn open(dir: &SessionDir) -> Result<BModeFrames, ExportError> {
        let rf_path = dir.rf_capture();
        let reader = RfReader::open(&rf_path)?;
        let g = *reader.geometry();
        let config = EnvelopeConfig {
            log_compression: true,
            dynamic_range_db: BMODE_DYNAMIC_RANGE_DB as f64,
            ..EnvelopeConfig::default()
        };
        let envelope =
            EnvelopeDetector::new(g, &config).map_err(|source| ExportError::Envelope {
                file: rf_path.clone(),
                source,
            })?;
        let frame = envelope.new_frame();
        let eg = frame.geometry;
        let image = ImageGeometry {
            width: eg.vectors as usize,
            height: eg.samples as usize,
            element: Element::U8,
            spacing: [eg.vector_pitch_mm, eg.axial_spacing_mm, 1.0],
            orientation: ImageOrientation::parse("MF").expect("MF"),
        };
        Ok(BModeFrames {
            reader,
            envelope,
            rf: RfFrame::new(g),
            bmode: vec![0.0; frame.data.len()],
            frame,
            image,
        })
    }

    /// The images' geometry: vectors are columns (x, toward the marked side), samples rows
    /// (y, toward the far field).
    pub fn image(&self) -> &ImageGeometry {
        &self.image
    }

    /// `ImageToProbe`: pixel (column, row) to B-scan millimetres (the frame the poses place).
    pub fn image_to_probe(&self) -> Matrix4<f64> {
        self.frame.geometry.image_to_probe()
    }

    /// The next frame: its commit time (host seconds) and its B-mode values, whole numbers
    /// 0–255, vector after vector; `None` after the last.
    #[allow(clippy::should_implement_trait)] // a lending iterator: the values are borrowed
    pub fn next(&mut self) -> Option<Result<(f64, &[f32]), ExportError>> {
        loop {
            match self.reader.next(&mut self.rf)? {
                Err(e) => return Some(Err(e.into())),
                Ok(RfRecord::Frame) => break,
                Ok(_) => continue,
            }
        }
        self.envelope.process(&self.rf, &mut self.frame);
        for (b, v) in self.bmode.iter_mut().zip(&self.frame.data) {
            *b = (v * 255.0).round().clamp(0.0, 255.0);
        }
        let t = self.frame.committed.as_nanos() as f64 * 1e-9;
        Some(Ok((t, &self.bmode)))
    }
}
