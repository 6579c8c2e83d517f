//! Turning a raw Xbus byte stream into readable messages (`freehand xbus decode`).
//!
//! Legacy MTData carries no item ids, so the inspector follows the output configuration through
//! the stream: it starts from the MT9-B's factory settings (or what it is told) and takes every
//! Configuration, SetOutputMode and SetOutputSettings it sees.

use crate::data::DataPacket;
use crate::frame::{Decoder, DecoderStats, Frame};
use crate::message::{mid_name, DeviceConfiguration, Message, OutputMode, OutputSettings, Setting};
use crate::mtdata::MtDataLayout;
use crate::mtdata2;
use serde::Serialize;

/// One message, ready to print as JSON.
#[serde_with::skip_serializing_none]
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Decoded {
    pub mid: u8,
    pub name: &'static str,
    pub device_id: Option<String>,
    pub product_code: Option<String>,
    pub firmware: Option<String>,
    pub error: Option<String>,
    /// For Set, SetAck, request and value messages: which setting, and its value.
    pub setting: Option<String>,
    pub value: Option<u64>,
    pub configuration: Option<DeviceConfiguration>,
    /// MTData that does not fit the output configuration followed so far.
    pub layout_error: Option<String>,
    /// Payload of a message without a decoder, in hex.
    pub payload: Option<String>,
    #[serde(flatten)]
    pub data: Option<DataPacket>,
}

/// Totals for a whole stream.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct InspectSummary {
    #[serde(flatten)]
    pub decoder: DecoderStats,
    /// MTData2 items skipped (unknown ids).
    pub unknown_items: u64,
    pub malformed_items: u64,
}

/// Decodes a byte stream message by message. See the module documentation.
pub struct Inspector {
    decoder: Decoder,
    layout: MtDataLayout,
    summary: InspectSummary,
}

impl Default for Inspector {
    fn default() -> Self {
        Inspector::new(
            OutputMode(OutputMode::CALIBRATED | OutputMode::ORIENTATION),
            OutputSettings(OutputSettings::SAMPLE_COUNTER),
        )
    }
}

impl Inspector {
    /// An inspector that decodes MTData with `mode` and `settings` until the stream says otherwise.
    pub fn new(mode: OutputMode, settings: OutputSettings) -> Inspector {
        Inspector {
            decoder: Decoder::default(),
            layout: MtDataLayout::new(mode, settings),
            summary: InspectSummary::default(),
        }
    }

    pub fn summary(&self) -> InspectSummary {
        let mut s = self.summary;
        s.decoder = self.decoder.stats();
        s
    }

    /// Feeds bytes; calls `out` for every message.
    pub fn feed(&mut self, bytes: &[u8], mut out: impl FnMut(Decoded)) {
        let (layout, summary) = (&mut self.layout, &mut self.summary);
        self.decoder
            .decode(bytes, |frame| out(describe(&frame, layout, summary)));
    }
}

fn describe(frame: &Frame<'_>, layout: &mut MtDataLayout, summary: &mut InspectSummary) -> Decoded {
    let mut d = Decoded {
        mid: frame.mid,
        name: mid_name(frame.mid),
        device_id: None,
        product_code: None,
        firmware: None,
        error: None,
        setting: None,
        value: None,
        configuration: None,
        layout_error: None,
        payload: None,
        data: None,
    };
    let setting_value = |s: &Setting<'_>| -> Option<u64> {
        match *s {
            Setting::Period(v) | Setting::OutputSkipFactor(v) => Some(v as u64),
            Setting::OutputMode(m) => Some(m.0 as u64),
            Setting::OutputSettings(s) => Some(s.0 as u64),
            Setting::Baudrate(c) => Some(c as u64),
            Setting::OutputConfiguration(_) => None,
        }
    };
    match Message::parse(frame) {
        Message::DeviceId(id) => d.device_id = Some(format!("{id:08X}")),
        Message::ProductCode(code) => d.product_code = Some(code.to_string()),
        Message::FirmwareRev {
            major,
            minor,
            revision,
        } => d.firmware = Some(format!("{major}.{minor}.{revision}")),
        Message::Error(code) => d.error = Some(code.to_string()),
        Message::Configuration(c) => {
            *layout = MtDataLayout::new(c.output_mode, c.output_settings);
            d.configuration = Some(c);
        }
        Message::Request(kind) | Message::SetAck(kind) => d.setting = Some(format!("{kind:?}")),
        Message::Set(s) | Message::Value(s) => {
            match s {
                Setting::OutputMode(m) => layout.mode = m,
                Setting::OutputSettings(v) => layout.settings = v,
                _ => {}
            }
            d.setting = Some(format!("{:?}", s.kind()));
            d.value = setting_value(&s);
        }
        Message::MtData(p) => match layout.decode(p) {
            Ok(packet) => d.data = Some(packet),
            Err(e) => d.layout_error = Some(e.to_string()),
        },
        Message::MtData2(p) => {
            let packet = mtdata2::decode(p);
            summary.unknown_items += packet.unknown_items as u64;
            summary.malformed_items += packet.malformed_items as u64;
            d.data = Some(packet);
        }
        Message::Other { payload, .. } if !payload.is_empty() => {
            d.payload = Some(payload.iter().map(|b| format!("{b:02X}")).collect());
        }
        _ => {}
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::CoordinateFrame;
    use crate::message::DataFormat;
    use crate::mtdata2::{id, Mtdata2Writer};

    #[test]
    fn follows_the_configuration_through_the_stream() {
        let mut bytes = Vec::new();
        Message::Set(Setting::OutputSettings(OutputSettings(
            OutputSettings::SAMPLE_COUNTER | OutputSettings::ORIENTATION_EULER,
        )))
        .encode(&mut bytes)
        .unwrap();
        let layout = MtDataLayout::new(
            OutputMode(OutputMode::CALIBRATED | OutputMode::ORIENTATION),
            OutputSettings(OutputSettings::SAMPLE_COUNTER | OutputSettings::ORIENTATION_EULER),
        );
        let mut payload = Vec::new();
        layout.encode(
            &DataPacket {
                euler_deg: Some([1.0, 2.0, 3.0]),
                packet_counter: Some(9),
                ..Default::default()
            },
            &mut payload,
        );
        Message::MtData(&payload).encode(&mut bytes).unwrap();
        let mut w = Mtdata2Writer::default();
        w.values(
            id::QUATERNION,
            CoordinateFrame::Enu,
            DataFormat::Float32,
            &[1.0, 0.0, 0.0, 0.0],
        )
        .raw(0x9999, &[1]);
        Message::MtData2(&w.payload).encode(&mut bytes).unwrap();
        bytes.extend_from_slice(&[0x00, 0x12]);

        let mut inspector = Inspector::default();
        let mut out = Vec::new();
        inspector.feed(&bytes, |d| out.push(d));
        assert_eq!(out.len(), 3);
        assert_eq!(out[0].setting.as_deref(), Some("OutputSettings"));
        assert_eq!(out[1].data.unwrap().euler_deg, Some([1.0, 2.0, 3.0]));
        assert_eq!(out[1].data.unwrap().packet_counter, Some(9));
        assert_eq!(out[2].name, "MTData2");
        assert_eq!(out[2].data.unwrap().quaternion, Some([1.0, 0.0, 0.0, 0.0]));
        let s = inspector.summary();
        assert_eq!(
            (s.decoder.frames, s.decoder.garbage_bytes, s.unknown_items),
            (3, 2, 1)
        );
    }
}
