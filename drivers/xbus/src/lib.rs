//! The Xsens MT9-B orientation-sensor driver: Xbus protocol, device session, timing, serial
//! transport and an emulated device.
//!
//! Layers, bottom up, each usable alone:
//! - [`frame`]: the byte codec (sans-IO), resynchronising after garbage and bad checksums;
//! - [`message`]: typed control messages; [`mtdata`] and [`mtdata2`]: the data messages, decoded
//!   into one [`DataPacket`] whose orientation converts to q_GS ([`data`]);
//! - [`timing`]: sample counters unwrapped, dropped samples counted, acquisition times estimated;
//! - [`session`]: the device session as a sans-IO state machine (handshake, identify, configure,
//!   measure, stall detection);
//! - [`port`]: the thin I/O adapter: a serial port (serialport) driven from tokio, with baud
//!   autodetection and reconnection;
//! - [`emulator`]: a virtual MT9-B (sans-IO) and its pseudo-terminal adapter, with fault injection.

pub mod data;
pub mod frame;
pub mod inspect;
pub mod message;
pub mod mtdata;
pub mod mtdata2;

pub use data::{CoordinateFrame, DataPacket};
pub use frame::{Decoder, DecoderStats, Frame};
pub use message::{ErrorCode, Message};
pub mod emulator;
pub mod port;
pub mod session;
pub mod timing;

pub use port::{Baud, Driver, DriverStats, LinkObserver, PortSettings, StopBits};
pub use session::{Event, LinkEvent, Sample, Session, SessionConfig, SessionError, SessionStats};
