//! Regression guard for the collision response: the simulated axis goes
//! into feedhold soon after the first recorded sample over a collision
//! limit. `cargo bench --bench collision` measures the distribution (target
//! p99 ≤ 5 ms); this checks a few runs against bounds far above it.

#[path = "common/collision_latency.rs"]
mod collision_latency;

use collision_latency::{CollisionRig, quantile};

/// Four recoats at time scale 1 into a part 20 mm from home (about 7 s).
/// Latency: device time of the feedhold the axis received minus that of
/// the first trace sample over a limit, as the device task checks them.
///
/// Bounds: three of the four runs below 10 ms, and every run below 250 ms.
/// Both are generous. The crossing sample waits at most 1.5 ms for its 2 ms
/// block to complete and the task wakes about 1 ms later, so runs take 1 to
/// 3 ms on an idle machine; a machine busy with other work can stall one
/// run by tens of milliseconds, which is why one run may exceed 10 ms.
/// They catch gross regressions only (a check left to the recorder thread,
/// which gets rows every 0.5 s, or one that waits for something slow); the
/// 5 ms target is for the benchmark to judge.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_axis_is_held_within_milliseconds_of_the_first_sample_over_a_limit() {
    let rig = CollisionRig::start(20.0, 1.0, false);
    let mut latencies = Vec::new();
    for _ in 0..4 {
        let r = rig.run_once().await.unwrap();
        let latency = r.latency_s();
        assert!(
            latency > 0.0 && latency < 0.25,
            "run {}: feedhold {:.2} ms after the {:?} limit was crossed",
            r.id,
            latency * 1e3,
            r.cause
        );
        latencies.push(latency);
    }
    let third = quantile(&latencies, 0.75);
    assert!(
        third < 0.01,
        "only {} of 4 runs below 10 ms: {latencies:?} s",
        latencies.iter().filter(|&&l| l < 0.01).count()
    );
}
