//! Real-time memory: buffers made resident at start, so that filling them later touches no new
//! page (a page fault is a system call's worth of time on the frame path, and the daemon's
//! resident size would creep up while the first sweeps fill their buffers).

/// Writes `fill` over the whole of `v`'s capacity and empties it again: every page of the
/// buffer is resident; its capacity is kept.
pub fn prefault<T: Clone>(v: &mut Vec<T>, fill: T) {
    v.resize(v.capacity(), fill);
    v.clear();
}
