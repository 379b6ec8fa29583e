//! Issue #5: accuracy of the force calibration on the simulated bridges
//! (per-flexure sensitivities quadratic in position, 2–3 % cross-talk,
//! 0.3 µV rms raw noise). Calibration from weights at p = −1, 0, +1 as in
//! the thesis, each reading averaged over 1000 recorded samples; 300
//! held-out combined loads (|F| 0.05–1.5 N, both components at least 17 %
//! of |F|) at positions ±(0.1 … 0.9), each read as one recorded sample
//! (0.3/√50 = 0.042 µV rms per bridge). Deterministic seeds, the same as
//! `benches/force_accuracy.rs`.

use recoater::force::eval::{self, FULL_SCALE_N, MethodResult, SimSession};

const LOAD_SEED: u64 = 2026;
const SESSION_SEED: u64 = 7;

/// Issue #5 target: Fx and Fz RMS error ≤ 0.3 % of 1.5 N = 4.5 mN.
const RMS_TARGET_N: f64 = 0.003 * FULL_SCALE_N;
/// Issue #5 target: RMS error within 1.5 × the noise floor.
const FLOOR_FACTOR: f64 = 1.5;
/// Issue #5 target: position error ≤ 0.05 for loads above 0.2 N, asserted
/// on the largest error (stricter than the RMS).
const POSITION_TARGET: f64 = 0.05;

fn comparison() -> eval::Comparison {
    let loads = eval::held_out_loads(300, LOAD_SEED);
    eval::compare(&mut SimSession::new(SESSION_SEED), &loads)
}

fn summary(m: &MethodResult) -> String {
    format!(
        "Fx {:.2} mN, Fz {:.2} mN rms; position {:?} rms, {:?} max",
        m.fx_rms_n * 1e3,
        m.fz_rms_n * 1e3,
        m.position_rms,
        m.position_max
    )
}

#[test]
fn the_matrix_calibration_meets_the_issue_5_targets_at_held_out_positions() {
    let c = comparison();
    let (m, floor) = (&c.matrix, &c.noise_floor);
    // Measured: matrix Fx 2.77 mN, Fz 1.80 mN rms (0.185 % FS); noise floor
    // the same to within 0.5 %; position 0.0036 rms, 0.017 max.
    assert!(
        m.fx_rms_n <= RMS_TARGET_N && m.fz_rms_n <= RMS_TARGET_N,
        "matrix {} above {RMS_TARGET_N} N",
        summary(m)
    );
    assert!(
        m.fx_rms_n <= FLOOR_FACTOR * floor.fx_rms_n && m.fz_rms_n <= FLOOR_FACTOR * floor.fz_rms_n,
        "matrix {} vs noise floor {}",
        summary(m),
        summary(floor)
    );
    assert_eq!(m.unplaced, 0, "every load above 0.2 N gets a position");
    let worst_position = m.position_max.expect("the matrix places loads");
    assert!(worst_position <= POSITION_TARGET, "matrix {}", summary(m));
    // The floor itself is what 0.042 µV rms per bridge costs: about
    // √2 · 0.042 µV / (20.9 µV/N) = 2.9 mN for Fx and / (32.7 µV/N) = 1.8 mN
    // for Fz. A floor far from that would mean the comparison is broken.
    assert!(
        (0.0015..0.004).contains(&floor.fx_rms_n) && (0.001..0.003).contains(&floor.fz_rms_n),
        "noise floor {}",
        summary(floor)
    );
}

#[test]
fn the_thesis_method_is_much_worse_on_the_same_readings() {
    let c = comparison();
    // Measured: thesis Fx 36.4 mN, Fz 12.9 mN rms (13× and 7× the matrix):
    // its combined shear transfer function varies 19.5 … 22.7 µV/N with
    // position, and the 2–3 % cross-talk reaches the sums unchanged.
    // Asserted: at least 4× the matrix's RMS error on each axis, and above
    // the issue's target.
    for (axis, thesis, matrix) in [
        ("Fx", c.thesis.fx_rms_n, c.matrix.fx_rms_n),
        ("Fz", c.thesis.fz_rms_n, c.matrix.fz_rms_n),
    ] {
        assert!(
            thesis >= 4.0 * matrix && thesis > RMS_TARGET_N,
            "{axis}: thesis {thesis} N rms vs matrix {matrix} N rms"
        );
    }
    assert_eq!(
        c.thesis.position_rms, None,
        "the thesis method has no position"
    );
}

#[test]
fn the_targets_need_the_p_squared_and_cross_talk_terms() {
    let c = comparison();
    // Measured: without the p² terms (a 4 × 4 fit) Fx 25.7 mN rms; without
    // the cross-talk entries Fx 18.4 mN, Fz 12.3 mN rms. Asserted: each
    // ablation misses the 4.5 mN target by at least 2×.
    for (name, m) in [
        ("without p² terms", &c.matrix_first_order),
        ("without cross-talk entries", &c.matrix_no_cross_talk),
    ] {
        assert!(
            m.fx_rms_n.max(m.fz_rms_n) > 2.0 * RMS_TARGET_N,
            "matrix {name}: {}",
            summary(m)
        );
    }
}

#[test]
fn the_noisy_session_reproduces_the_thesis_combined_transfer_functions() {
    // Tables 4.3/4.4 combined: normal −32.8/−32.5/−32.9 µV/N, shear
    // 20.4/19.5/22.7 µV/N at left/centre/right; within 1 %.
    let cal = comparison().calibration;
    for (axis, p, want) in [
        ("normal", -1.0, -32.8),
        ("normal", 0.0, -32.5),
        ("normal", 1.0, -32.9),
        ("shear", -1.0, 20.4),
        ("shear", 0.0, 19.5),
        ("shear", 1.0, 22.7),
    ] {
        let t = cal
            .thesis
            .iter()
            .find(|t| t.axis == axis && t.position == p)
            .unwrap();
        assert!(
            (t.combined_uv_per_n - want).abs() <= 0.01 * f64::abs(want),
            "{t:?} vs {want}"
        );
    }
}
