//! `ClockModel::push` allocates nothing after construction (the module's real-time claim): not
//! while the window fills, not once it slides, not across a reset.

use freehand_clock::{ClockModel, HostTime};

#[test]
fn push_allocates_nothing_after_construction() {
    let period_ns = 10_000_000.0;
    let mut model = ClockModel::new(period_ns, 1000);
    let t0 = 5_000_000_000u64;
    // A device 300 ppm slow, arrivals late by a jittering USB delay of 0–4 ms.
    let arrival = |k: u64| {
        let jitter = (k.wrapping_mul(2_654_435_761) % 4_000_000) as f64;
        HostTime::from_nanos(t0 + (k as f64 * period_ns * 1.0003 + 1e6 + jitter) as u64)
    };
    let info = allocation_counter::measure(|| {
        for k in 0..3000u64 {
            model.push(k, arrival(k));
        }
        model.reset();
        for k in 0..1500u64 {
            model.push(k, arrival(3000 + k));
        }
    });
    assert_eq!(info.count_total, 0, "push allocated");
    let fit = model.fit().expect("a fit after 1500 samples");
    assert!((fit.rate_error_ppm(period_ns) - 300.0).abs() < 50.0);
}
