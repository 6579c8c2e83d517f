//! A session's RF frames as envelopes, one at a time (memory is one frame's, not the session's),
//! and as the 8-bit B-mode images the sequence export writes and the volume reconstruction
//! pastes: envelope, log-compressed to [`BMODE_DYNAMIC_RANGE_DB`], rounded to 0–255.

use super::export::ExportError;
use super::SessionDir;
use crate::capture::rf::{RfReader, RfRecord};
use crate::capture::sequence::{Element, ImageGeometry, ImageOrientation, BMODE_DYNAMIC_RANGE_DB};
use crate::signal::{EnvelopeConfig, EnvelopeDetector, EnvelopeFrame, EnvelopeGeometry};
use freehand_digitiser::RfFrame;
use nalgebra::Matrix4;

/// The envelope frames of a session's RF capture, in order.
pub struct SessionEnvelopes {
    reader: RfReader,
    envelope: EnvelopeDetector,
    rf: RfFrame,
    frame: EnvelopeFrame,
}

impl SessionEnvelopes {
    /// Opens the session's RF capture with the envelope `config`.
    pub fn open(
        dir: &SessionDir,
        config: &EnvelopeConfig,
    ) -> Result<SessionEnvelopes, ExportError> {
        let rf_path = dir.rf_capture();
        let reader = RfReader::open(&rf_path)?;
        let g = *reader.geometry();
        let envelope =
            EnvelopeDetector::new(g, config).map_err(|source| ExportError::Envelope {
                file: rf_path.clone(),
                source,
            })?;
        Ok(SessionEnvelopes {
            frame: envelope.new_frame(),
            reader,
            envelope,
            rf: RfFrame::new(g),
        })
    }

    pub fn geometry(&self) -> EnvelopeGeometry {
        self.frame.geometry
    }

    /// The next frame's envelope; `None` after the last.
    #[allow(clippy::should_implement_trait)] // a lending iterator: the frame is borrowed
    pub fn next(&mut self) -> Option<Result<&EnvelopeFrame, ExportError>> {
        loop {
            match self.reader.next(&mut self.rf)? {
                Err(e) => return Some(Err(e.into())),
                Ok(RfRecord::Frame) => break,
                Ok(_) => continue,
            }
        }
        self.envelope.process(&self.rf, &mut self.frame);
        Some(Ok(&self.frame))
    }
}

/// The B-mode frames of a session's RF capture, in order.
pub struct BModeFrames {
    envelopes: SessionEnvelopes,
    bmode: Vec<f32>,
    image: ImageGeometry,
}

impl BModeFrames {
    /// Opens the session's RF capture.
    pub fn open(dir: &SessionDir) -> Result<BModeFrames, ExportError> {
        let config = EnvelopeConfig {
            log_compression: true,
            dynamic_range_db: BMODE_DYNAMIC_RANGE_DB as f64,
            ..EnvelopeConfig::default()
        };
        let envelopes = SessionEnvelopes::open(dir, &config)?;
        let eg = envelopes.geometry();
        let image = ImageGeometry {
            width: eg.vectors as usize,
            height: eg.samples as usize,
            element: Element::U8,
            spacing: [eg.vector_pitch_mm, eg.axial_spacing_mm, 1.0],
            orientation: ImageOrientation::parse("MF").expect("MF"),
        };
        Ok(BModeFrames {
            bmode: vec![0.0; eg.vectors as usize * eg.samples as usize],
            envelopes,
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
        self.envelopes.geometry().image_to_probe()
    }

    /// The next frame: its commit time (host seconds) and its B-mode values, whole numbers
    /// 0–255, vector after vector; `None` after the last.
    #[allow(clippy::should_implement_trait)] // a lending iterator: the values are borrowed
    pub fn next(&mut self) -> Option<Result<(f64, &[f32]), ExportError>> {
        let frame = match self.envelopes.next()? {
            Ok(f) => f,
            Err(e) => return Some(Err(e)),
        };
        for (b, v) in self.bmode.iter_mut().zip(&frame.data) {
            *b = (v * 255.0).round().clamp(0.0, 255.0);
        }
        let t = frame.committed.as_nanos() as f64 * 1e-9;
        Some(Ok((t, &self.bmode)))
    }
}
