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
//! - [`connection`]: the connection policy, sans-IO (baud autodetection, when a rate is wrong,
//!   reconnection backoff);
//! - [`port`] (feature `port`): the thin I/O adapter: a serial port (serialport) driven from
//!   tokio, carrying out the connection policy;
//! - [`emulator`] (feature `emulator`): a virtual MT9-B (sans-IO), a virtual link joining it to a
//!   session in virtual time, and a pseudo-terminal adapter, with fault injection.
//!
//! Without default features the crate is the protocol, the session and the policy alone: no
//! tokio, serialport or rand.

pub mod data;
pub mod frame;
pub mod inspect;
pub mod message;
pub mod mtdata;
pub mod mtdata2;

pub use data::{CoordinateFrame, DataPacket};
pub use frame::{Decoder, DecoderStats, Frame};
pub use message::{ErrorCode, Message};
pub mod connection;
#[cfg(feature = "emulator")]
pub mod emulator;
#[cfg(feature = "port")]
pub mod port;
pub mod session;
pub mod timing;

pub use connection::{Baud, PortSettings, StopBits};
#[cfg(feature = "port")]
pub use port::{Driver, DriverStats};
pub use session::{
    Event, LinkEvent, LinkObserver, Sample, Session, SessionConfig, SessionError, SessionStats,
};
