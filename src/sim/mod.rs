//! The acquisition simulator: speckle RF from point scatterers, phantoms, probe trajectories, and
//! the sensor streams that go with them, with ground truth (docs/simulator.md).
//!
//! - [`beam`]: the probe and imaging chain (pulse, beam profiles, TGC, noise, quantisation);
//! - [`phantom`]: scatterers, deterministic from a seed, made on demand in 2 mm cubes;
//! - [`render`]: RF frames at any 6-DOF pose, frame by frame with bounded memory.

pub mod beam;
pub mod phantom;
pub mod render;

pub use beam::ProbeModel;
pub use phantom::PhantomSpec;
pub use render::Renderer;
