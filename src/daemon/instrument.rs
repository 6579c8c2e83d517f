//! A test's probe into the running pipeline: each stage runs each turn of its loop through it,
//! so a test can count the allocations a stage makes after warm-up (`tests/no_allocation.rs`).

/// A probe around each unit of a stage's work (one turn of its loop), given the stage's name:
/// a test counts the allocations made inside. `None` in the daemon.
pub type Instrument = fn(stage: &'static str, work: &mut dyn FnMut());

pub(super) fn instrumented<R>(
    instrument: Option<Instrument>,
    stage: &'static str,
    mut work: impl FnMut() -> R,
) -> R {
    match instrument {
        None => work(),
        Some(probe) => {
            let mut out = None;
            probe(stage, &mut || out = Some(work()));
            out.expect("an instrument runs the work")
        }
    }
}
