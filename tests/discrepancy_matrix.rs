//! The discrepancy workflow's blind matrix at full size: every effect
//! hidden alone at a small (2× its detection limit) and a large (10×)
//! magnitude at two noise levels, negative controls, the confusable
//! hysteresis/creep pair without holds, and two effects together.
//! In-process (no subprocess), ignored by default:
//! `DISCREPANCY_SEEDS=10 cargo test --test discrepancy_matrix -- --ignored --nocapture`
//! (default 10 seeds per case) prints the table of docs/discrepancy.md.

use recoater::discrepancy::synth::{ForceProtocol, Hidden, Sessions, Truth};
use recoater::discrepancy::{Analysis, Verdict, analyse, load_dataset, problem};

const POSITIONER_NOISE_UM: [f64; 2] = [0.05, 0.2];
const FORCE_NOISE_UV: [f64; 2] = [0.02, 0.1];
const SINGLE: [Hidden; 7] = [
    Hidden::Hysteresis,
    Hidden::Creep,
    Hidden::SideAsymmetry,
    Hidden::ZeroDrift,
    Hidden::Crosstalk,
    Hidden::LoadPosition,
    Hidden::LoadCreep,
];

/// The plant without effects, measured as `h` needs: force sessions with
/// holds for load creep (it shows only while a load stays on), the steps
/// protocol otherwise.
fn base_for(h: Hidden, noise: f64) -> Truth {
    let mut t = Truth::base(h.is_positioner(), noise);
    if let Truth::Force(f) = &mut t
        && h == Hidden::LoadCreep
    {
        f.protocol = ForceProtocol::Holds;
    }
    t
}

fn run(t: &Truth, seed: u64) -> Analysis {
    let dir = tempfile::tempdir().expect("tempdir");
    t.write(dir.path(), seed).expect("dataset");
    let d = load_dataset(dir.path()).expect("dataset loads");
    let p = problem(&d).expect("problem");
    analyse(&p, seed).expect("analysis")
}

#[derive(Default)]
struct Tally {
    cases: usize,
    correct: usize,
    wrong_confident: usize,
    reductions: Vec<f64>,
    params: usize,
    covered: usize,
    secs: f64,
}

impl Tally {
    fn add(&mut self, a: &Analysis, truth: &Truth, hidden: &[Hidden], secs: f64) {
        self.cases += 1;
        self.secs = self.secs.max(secs);
        let names: Vec<&str> = a.accepted.iter().map(|x| x.effect).collect();
        let ok = a.verdict == Verdict::Accepted
            && names.len() == hidden.len()
            && hidden.iter().all(|h| names.contains(&h.name()));
        if ok {
            self.correct += 1;
        }
        if a.verdict == Verdict::Accepted
            && names.iter().any(|n| !hidden.iter().any(|h| h.name() == *n))
        {
            self.wrong_confident += 1;
        }
        for x in &a.accepted {
            self.reductions
                .push(1.0 - x.heldout_after / x.heldout_before);
            if let Some(h) = hidden.iter().find(|h| h.name() == x.effect) {
                for (truth_v, (_, e)) in truth.params(*h).iter().zip(&x.params) {
                    self.params += 1;
                    if (truth_v - e.value).abs() <= 1.96 * e.stderr {
                        self.covered += 1;
                    }
                }
            }
        }
    }

    fn row(&self, label: &str) {
        let min_red = self
            .reductions
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min);
        let mean_red = self.reductions.iter().sum::<f64>() / self.reductions.len().max(1) as f64;
        println!(
            "| {label} | {} | {}/{} ({:.0} %) | {} | {} | {} | {:.2} |",
            self.cases,
            self.correct,
            self.cases,
            100.0 * self.correct as f64 / self.cases.max(1) as f64,
            self.wrong_confident,
            if self.reductions.is_empty() {
                "—".to_string()
            } else {
                format!("{:.0} % (min {:.0} %)", 100.0 * mean_red, 100.0 * min_red)
            },
            if self.params == 0 {
                "—".to_string()
            } else {
                format!(
                    "{}/{} ({:.0} %)",
                    self.covered,
                    self.params,
                    100.0 * self.covered as f64 / self.params as f64
                )
            },
            self.secs
        );
    }
}

fn timed(t: &Truth, seed: u64) -> (Analysis, f64) {
    let start = std::time::Instant::now();
    let a = run(t, seed);
    (a, start.elapsed().as_secs_f64())
}

/// A confusable pair's row: `h` hidden in the datasets `make(noise, seed)`
/// gives, which should be `ambiguous` between `pair` and never a
/// confident wrong answer.
fn confusable_row(
    h: Hidden,
    pair: [&str; 2],
    how: &str,
    noises: [f64; 2],
    seeds: u64,
    seed0: u64,
    make: impl Fn(f64, u64) -> Truth,
) {
    let (mut amb, mut wrong, mut n) = (0, 0, 0);
    for (ni, noise) in noises.into_iter().enumerate() {
        for s in 0..seeds {
            let (a, _) = timed(&make(noise, s), seed0 + 100 * ni as u64 + s);
            n += 1;
            if a.verdict == Verdict::Ambiguous
                && pair.iter().all(|p| a.ambiguous_between.contains(p))
            {
                amb += 1;
            }
            if a.verdict == Verdict::Accepted && a.accepted.iter().any(|x| x.effect != h.name()) {
                wrong += 1;
            }
        }
    }
    println!(
        "| {} hidden, {how} (expect ambiguous) | {n} | ambiguous {amb}/{n} | {wrong} | — | — | — |",
        h.name()
    );
}

#[test]
#[ignore = "the full matrix takes minutes; see docs/discrepancy.md"]
fn blind_matrix() {
    let seeds: u64 = std::env::var("DISCREPANCY_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10);
    println!(
        "| case | datasets | correct verdict | confident wrong | held-out reduction when accepted | truth within 95 % interval | slowest s |"
    );
    println!("|---|---|---|---|---|---|---|");
    let mut all_single = Tally::default();
    for h in SINGLE {
        let noises = if h.is_positioner() {
            POSITIONER_NOISE_UM
        } else {
            FORCE_NOISE_UV
        };
        let unit = recoater::discrepancy::synth::unit_residual(h, true);
        for (mi, mult) in [2.0, 10.0].into_iter().enumerate() {
            for (ni, noise) in noises.into_iter().enumerate() {
                let mut tally = Tally::default();
                for s in 0..seeds {
                    let mut t = base_for(h, noise);
                    let jitter = 0.9 + 0.2 * ((s * 7919 % 101) as f64 / 100.0);
                    t.hide(h, mult * jitter * noise / unit);
                    let (a, secs) = timed(&t, 1000 + 100 * ni as u64 + s);
                    tally.add(&a, &t, &[h], secs);
                    all_single.add(&a, &t, &[h], secs);
                }
                tally.row(&format!(
                    "{} {} (×{mult} limit), noise {noise}",
                    h.name(),
                    ["small", "large"][mi]
                ));
            }
        }
    }
    all_single.row("**all single effects**");
    // Zero drift over four sessions on one continuing clock (an hour
    // between them): never zeroed again, or zeroed at each start.
    let unit = recoater::discrepancy::synth::unit_residual(Hidden::ZeroDrift, true);
    let mut all_sessions = Tally::default();
    for (sessions, how) in [
        (Sessions::OneLog, "one clock, never re-zeroed"),
        (
            Sessions::ContinuingZeroed,
            "one clock, zeroed at each start",
        ),
    ] {
        for (mi, mult) in [2.0, 10.0].into_iter().enumerate() {
            for (ni, noise) in FORCE_NOISE_UV.into_iter().enumerate() {
                let mut tally = Tally::default();
                for s in 0..seeds {
                    let mut t = Truth::base(false, noise);
                    if let Truth::Force(f) = &mut t {
                        f.sessions = sessions;
                        f.runs = 4;
                    }
                    let jitter = 0.9 + 0.2 * ((s * 7919 % 101) as f64 / 100.0);
                    t.hide(Hidden::ZeroDrift, mult * jitter * noise / unit);
                    let (a, secs) = timed(&t, 3000 + 100 * ni as u64 + s);
                    tally.add(&a, &t, &[Hidden::ZeroDrift], secs);
                    all_sessions.add(&a, &t, &[Hidden::ZeroDrift], secs);
                }
                tally.row(&format!(
                    "zero_drift {} (×{mult} limit), 4 sessions, {how}, noise {noise}",
                    ["small", "large"][mi]
                ));
            }
        }
    }
    all_sessions.row("**zero drift across sessions**");
    for (label, h) in [
        ("positioner", Hidden::Hysteresis),
        ("force", Hidden::Crosstalk),
        ("force with holds", Hidden::LoadCreep),
    ] {
        let noises = if h.is_positioner() {
            POSITIONER_NOISE_UM
        } else {
            FORCE_NOISE_UV
        };
        let (mut none, mut unexplained, mut found) = (0, 0, 0);
        let mut n = 0;
        let mut slow: f64 = 0.0;
        for (ni, noise) in noises.into_iter().enumerate() {
            for s in 0..seeds * 3 {
                let t = base_for(h, noise);
                let (a, secs) = timed(&t, 5000 + 1000 * ni as u64 + s);
                slow = slow.max(secs);
                n += 1;
                match a.verdict {
                    Verdict::None => none += 1,
                    Verdict::Unexplained => unexplained += 1,
                    Verdict::Accepted | Verdict::Ambiguous => found += 1,
                }
            }
        }
        // A false discovery names an effect; `unexplained` (the gate's
        // 1 % false alarm with no candidate accepted) names none.
        println!(
            "| negative control, {label} | {n} | none {none}/{n} ({:.0} %), unexplained {unexplained} | {found} | — | — | {slow:.2} |",
            100.0 * none as f64 / n as f64,
        );
    }
    // Confusable: hysteresis or creep hidden, sweeps without holds.
    for h in [Hidden::Hysteresis, Hidden::Creep] {
        let unit = recoater::discrepancy::synth::unit_residual(h, false);
        confusable_row(
            h,
            ["hysteresis", "creep"],
            "no holds",
            POSITIONER_NOISE_UM,
            seeds,
            7000,
            |noise, _| {
                let mut t = Truth::base(true, noise);
                if let Truth::Positioner(p) = &mut t {
                    p.holds = false;
                }
                t.hide(h, 10.0 * noise / unit);
                t
            },
        );
    }
    // Confusable: zero drift or a creep-like load hidden, creep tests
    // without zero checks. Large: 0.01 µV/s of drift or its equal in creep
    // under the 0.49 N of the test's weight.
    for h in [Hidden::ZeroDrift, Hidden::LoadCreep] {
        confusable_row(
            h,
            ["zero_drift", "load_creep"],
            "creep tests without zero checks",
            FORCE_NOISE_UV,
            seeds,
            8000,
            |noise, s| {
                let mut t = Truth::base(false, noise);
                if let Truth::Force(f) = &mut t {
                    f.protocol = ForceProtocol::CreepTest;
                }
                let drift = 0.01 * (0.9 + 0.2 * ((s * 7919 % 101) as f64 / 100.0));
                t.hide(
                    h,
                    if h == Hidden::ZeroDrift {
                        drift
                    } else {
                        drift / 0.49
                    },
                );
                t
            },
        );
    }
    for pair in [
        [Hidden::Hysteresis, Hidden::SideAsymmetry],
        [Hidden::Creep, Hidden::SideAsymmetry],
        [Hidden::Crosstalk, Hidden::LoadPosition],
        [Hidden::ZeroDrift, Hidden::Crosstalk],
        [Hidden::LoadCreep, Hidden::Crosstalk],
    ] {
        let positioner = pair[0].is_positioner();
        let noises = if positioner {
            POSITIONER_NOISE_UM
        } else {
            FORCE_NOISE_UV
        };
        let mut tally = Tally::default();
        for (ni, noise) in noises.into_iter().enumerate() {
            for s in 0..seeds {
                let mut t = base_for(pair[0], noise);
                for h in pair {
                    let unit = recoater::discrepancy::synth::unit_residual(h, true);
                    t.hide(h, 10.0 * noise / unit);
                }
                let (a, secs) = timed(&t, 9000 + 100 * ni as u64 + s);
                tally.add(&a, &t, &pair, secs);
            }
        }
        tally.row(&format!(
            "{} + {} (×10 each)",
            pair[0].name(),
            pair[1].name()
        ));
    }
}

/// The worked examples of docs/discrepancy.md:
/// `DISCREPANCY_EXAMPLES=/tmp/ex cargo test --test discrepancy_matrix -- --ignored worked_examples`
/// writes `positioner/` and `force/` (dataset and report) under that
/// directory.
#[test]
#[ignore = "writes the worked examples of docs/discrepancy.md"]
fn worked_examples() {
    let root = std::path::PathBuf::from(
        std::env::var("DISCREPANCY_EXAMPLES")
            .unwrap_or_else(|_| "target/discrepancy-examples".into()),
    );
    // Thesis-like positioner: sides 6.4 and 7.25 µm/V, a hysteretic share
    // of 10 µm, profilometer noise 0.2 µm.
    let mut pos = Truth::base(true, 0.2);
    if let Truth::Positioner(p) = &mut pos {
        p.gain_um_per_v = 6.4;
    }
    pos.hide(Hidden::Hysteresis, 10.0);
    pos.hide(Hidden::SideAsymmetry, 0.85);
    // Thesis-like bridges: cross-talk of 2–3 % and the position dependence
    // of the combined shear transfer function (20.4, 19.5, 22.7 µV/N).
    let mut force = Truth::base(false, 0.05);
    force.hide(Hidden::Crosstalk, 0.65);
    force.hide(Hidden::LoadPosition, 2.05);
    for (name, t) in [("positioner", pos), ("force", force)] {
        let data = root.join(name).join("data");
        std::fs::create_dir_all(&data).unwrap();
        t.write(&data, 8).unwrap();
        let msg = recoater::discrepancy::run_cmd(&data, &root.join(name).join("report"), 8)
            .map_err(|e| e.to_string())
            .unwrap();
        println!("{msg}");
    }
}
