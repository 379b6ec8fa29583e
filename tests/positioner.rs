//! The positioner on the simulated plant: identified from a sweep, then
//! judged on held-out targets it was not fitted to.

use recoater::positioner::eval;

/// Acceptance guard: the hysteresis-model RMS on ≥ 200 held-out level
/// targets (3–60 µm, random order so with reversals and minor loops) stays
/// below 0.5 µm per side; the benchmark target is 0.35 µm (see
/// docs/PERFORMANCE.md). The thesis baselines are much worse, which shows
/// the plant's hysteresis is real.
#[test]
fn the_hysteresis_model_positions_within_half_a_micron_rms() {
    let targets = eval::random_targets(200, 7);
    let (model, c) = eval::compare(&targets, 7);
    let h = c.hysteresis;
    assert!(h.left.rms_um < 0.5 && h.right.rms_um < 0.5, "{c:#?}");
    assert!(h.left.max_um < 1.5 && h.right.max_um < 1.5, "{c:#?}");
    assert!(c.single_tf.left.rms_um > 3.0 * h.left.rms_um, "{c:#?}");
    assert!(model.fit_left.rms_um < 0.3, "{:?}", model.fit_left);
}
