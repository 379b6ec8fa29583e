//! The force kind: weight-calibration sessions (`CAL.csv`) against the base
//! model — one combined transfer function per axis, position independent,
//! no offsets — and the candidate effects `zero_drift`, `crosstalk`,
//! `load_position` and `load_creep`.
//!
//! Observations are each reading's combined normal signal (the two normal
//! bridges summed) and combined shear signal, as the thesis's combined
//! transfer functions read them. Loaded readings are zeroed against the
//! latest unloaded one (as the calibration sequence records them);
//! unloaded readings hold the zero's drift since the session's first.

use super::{Effect, Kind, ParamSpec, Problem, Run};
use crate::force::CalPoint;
use crate::force::files::read_cal;
use crate::positioner::files::{FileError, column, err, next_record, number, open_csv};

/// Reads the `t_s` column of a CAL.csv ([`read_cal`] checks the rest).
fn read_times(file: &std::path::Path) -> Result<Vec<f64>, FileError> {
    let (mut rdr, h) = open_csv(file)?;
    let ti = column(file, &h, "t_s")?;
    let mut t = Vec::new();
    for rec in rdr.records() {
        let (line, rec) = next_record(file, rec)?;
        t.push(number(file, line, &rec, ti, "t_s")?);
    }
    Ok(t)
}

/// Builds the force problem.
///
/// # Errors
/// [`FileError`] for a malformed session or one without loaded readings.
pub fn problem(runs: &[Run]) -> Result<Problem, FileError> {
    let mut y = Vec::new();
    let mut run_of = Vec::new();
    let mut region_of = Vec::new();
    let mut sequences: Vec<Vec<usize>> = Vec::new();
    let mut plot_x = Vec::new();
    // Columns: base (normal, shear), drift (normal, shear), crosstalk
    // (normal ← Fx, shear ← Fz), load position (normal p, p², shear p, p²),
    // load creep (normal, shear).
    let mut c: Vec<Vec<f64>> = vec![Vec::new(); 12];
    // Sessions with unloaded readings at two or more times: zero drift
    // shows in them directly, load creep cannot.
    let mut zero_checked = vec![false; runs.len()];
    let sessions: Vec<(Vec<CalPoint>, Vec<f64>)> = runs
        .iter()
        .map(|r| Ok((read_cal(&r.path)?, read_times(&r.path)?)))
        .collect::<Result<_, FileError>>()?;
    // One clock when every session starts after the one before it ended:
    // the time stamps continue from file to file.
    let continuing = sessions.len() > 1
        && sessions
            .windows(2)
            .all(|w| match (w[0].1.last(), w[1].1.first()) {
                (Some(end), Some(start)) => start > end,
                _ => false,
            });
    let t_first = sessions
        .first()
        .and_then(|s| s.1.first().copied())
        .unwrap_or(0.0);
    // The zero drift of the unloaded readings in two clocks: since the
    // session's own first reading (each session zeroed at its start), and
    // since the dataset's first reading (one zero for all, on a clock that
    // continues). Loaded readings count from their own zero either way.
    let mut drift_dataset: Vec<Vec<f64>> = vec![Vec::new(); 2];
    for (ri, (r, (pts, t))) in runs.iter().zip(&sessions).enumerate() {
        if !pts.iter().any(|p| p.fz_n != 0.0 || p.fx_n != 0.0) {
            return Err(err(&r.path, 1, "mass_g", "no loaded readings"));
        }
        let t0 = t.first().copied().unwrap_or(0.0);
        // How long each reading's load has been on: since the first of a
        // run of readings of the same load.
        let mut t_on = vec![0.0; pts.len()];
        for k in 1..pts.len() {
            let (a, b) = (&pts[k - 1], &pts[k]);
            let loaded = b.fz_n != 0.0 || b.fx_n != 0.0;
            if loaded && a.fz_n == b.fz_n && a.fx_n == b.fx_n && a.position == b.position {
                t_on[k] = t_on[k - 1] + (t[k] - t[k - 1]);
            }
        }
        let unloaded = pts
            .iter()
            .filter(|p| p.fz_n == 0.0 && p.fx_n == 0.0)
            .count();
        zero_checked[ri] = unloaded >= 2;
        let mut t_zero = t0;
        let (drift, drift_all): (Vec<f64>, Vec<f64>) = pts
            .iter()
            .zip(t)
            .map(|(p, &ti)| {
                if p.fz_n == 0.0 && p.fx_n == 0.0 {
                    t_zero = ti;
                    (ti - t0, ti - t_first)
                } else {
                    (ti - t_zero, ti - t_zero)
                }
            })
            .unzip();
        for out in [0usize, 1] {
            let mut groups: Vec<(String, Vec<(f64, usize)>)> = Vec::new();
            // Readings of one load held on, in time order.
            let mut holds: Vec<Vec<usize>> = Vec::new();
            for (k, p) in pts.iter().enumerate() {
                let i = y.len();
                let uv = p.uv;
                y.push(if out == 0 {
                    uv[0] + uv[1]
                } else {
                    uv[2] + uv[3]
                });
                run_of.push(ri);
                plot_x.push(k as f64 + 1.0);
                let (fz, fx, pos) = (p.fz_n, p.fx_n, p.position);
                let own = if out == 0 { fz } else { fx };
                let other = if out == 0 { fx } else { fz };
                let outname = if out == 0 { "normal" } else { "shear" };
                let label = if fz == 0.0 && fx == 0.0 {
                    format!("{outname} signal, unloaded readings")
                } else {
                    let axis = if fz != 0.0 { "normal" } else { "shear" };
                    format!("{outname} signal, {axis} loads at position {pos:+.2}")
                };
                let size = fz.abs() + fx.abs();
                match groups.iter_mut().find(|g| g.0 == label) {
                    Some(g) => g.1.push((size, i)),
                    None => groups.push((label.clone(), vec![(size, i)])),
                }
                if size > 0.0 {
                    if k > 0 && t_on[k] > 0.0 {
                        holds.last_mut().expect("a hold started").push(i);
                    } else {
                        holds.push(vec![i]);
                    }
                }
                region_of.push(label);
                let n = out == 0;
                c[0].push(if n { fz } else { 0.0 });
                c[1].push(if n { 0.0 } else { fx });
                c[2].push(if n { drift[k] } else { 0.0 });
                c[3].push(if n { 0.0 } else { drift[k] });
                drift_dataset[0].push(if n { drift_all[k] } else { 0.0 });
                drift_dataset[1].push(if n { 0.0 } else { drift_all[k] });
                c[4].push(if n { other } else { 0.0 });
                c[5].push(if n { 0.0 } else { other });
                c[6].push(if n { own * pos } else { 0.0 });
                c[7].push(if n { own * pos * pos } else { 0.0 });
                c[8].push(if n { 0.0 } else { own * pos });
                c[9].push(if n { 0.0 } else { own * pos * pos });
                c[10].push(if n { own * t_on[k] } else { 0.0 });
                c[11].push(if n { 0.0 } else { own * t_on[k] });
            }
            // Unloaded readings in time order; loads at one position in
            // order of size: a missing effect is smooth along these.
            // With holds, a missing effect is smooth along each hold (load
            // creep resets when the load changes); without, along the loads
            // of a position in order of size.
            let held = holds.iter().any(|h| h.len() > 1);
            for (label, mut g) in groups {
                if label.contains("unloaded") {
                    sequences.push(g.into_iter().map(|x| x.1).collect());
                } else if !held {
                    g.sort_by(|a, b| a.0.total_cmp(&b.0));
                    sequences.push(g.into_iter().map(|x| x.1).collect());
                }
            }
            if held {
                sequences.extend(holds);
            }
        }
    }
    let held = super::heldout_runs(runs.len());
    let clock = if continuing {
        // Zeroed once or at every session? The training sessions say: the
        // base model with the drift in either clock, fitted to them, the
        // better fit kept (the same number of parameters, so the residual
        // decides). With a single training session the two are the same
        // and one zero for the whole log is assumed.
        let train: Vec<usize> = (0..y.len())
            .filter(|&i| !held.contains(&run_of[i]))
            .collect();
        let rss = |d: &[Vec<f64>]| {
            let cols: Vec<&[f64]> = [&c[0], &c[1], &d[0], &d[1]]
                .into_iter()
                .map(Vec::as_slice)
                .filter(|col| col.iter().any(|&x| x != 0.0))
                .collect();
            super::lstsq(&cols, &y, &train).map_or(f64::INFINITY, |f| f.rss)
        };
        let per_session = rss(&c[2..4]);
        let one_zero = rss(&drift_dataset);
        if one_zero <= per_session {
            c[2] = std::mem::take(&mut drift_dataset[0]);
            c[3] = std::mem::take(&mut drift_dataset[1]);
            DriftClock::Dataset
        } else {
            DriftClock::ZeroedEachSession
        }
    } else {
        DriftClock::Session
    };
    let mut c = c.into_iter();
    let mut next = || c.next().unwrap_or_default();
    let p = |name, lo, hi| ParamSpec {
        name,
        range: (lo, hi),
    };
    // Ranges: the bridges read tens of µV/N (thesis: −32.7 normal, 20.9
    // shear combined); cross-talk and position terms beyond 20 µV/N would
    // be a wiring fault, not an effect; a zero drifting by 1 µV/s would
    // drift by the full 50 g signal within a minute; creep of 0.2 µV/(N·s)
    // would add 40 % of the sensitivity within a minute under load.
    let discriminated = (0..runs.len()).any(|r| !held.contains(&r) && zero_checked[r]);
    let mut p = Problem {
        kind: Kind::Force,
        metric: "rms_uv",
        unit: "µV",
        runs: runs.iter().map(|r| r.name.clone()).collect(),
        y,
        run_of,
        region_of,
        sequences,
        base: Effect {
            name: "base",
            signature: "one combined transfer function per axis",
            params: vec![
                p("normal_uv_per_n", -200.0, 200.0),
                p("shear_uv_per_n", -200.0, 200.0),
            ],
            columns: vec![next(), next()],
        },
        candidates: vec![
            Effect {
                name: "zero_drift",
                signature: clock.signature(),
                params: vec![
                    p("normal_uv_per_s", -1.0, 1.0),
                    p("shear_uv_per_s", -1.0, 1.0),
                ],
                columns: vec![next(), next()],
            },
            Effect {
                name: "crosstalk",
                signature: "each axis's signal following the other axis's load",
                params: vec![
                    p("normal_from_shear_uv_per_n", -20.0, 20.0),
                    p("shear_from_normal_uv_per_n", -20.0, 20.0),
                ],
                columns: vec![next(), next()],
            },
            Effect {
                name: "load_position",
                signature: "residual of loaded readings changing with the load position",
                params: vec![
                    p("normal_uv_per_n_per_p", -20.0, 20.0),
                    p("normal_uv_per_n_per_p2", -20.0, 20.0),
                    p("shear_uv_per_n_per_p", -20.0, 20.0),
                    p("shear_uv_per_n_per_p2", -20.0, 20.0),
                ],
                columns: vec![next(), next(), next(), next()],
            },
            Effect {
                name: "load_creep",
                signature: "readings of a load that stays on rising with the time it has been on, in proportion to the load",
                params: vec![
                    p("normal_uv_per_n_s", -0.2, 0.2),
                    p("shear_uv_per_n_s", -0.2, 0.2),
                ],
                columns: vec![next(), next()],
            },
        ],
        confusions: vec![super::Confusion {
            a: "zero_drift",
            b: "load_creep",
            discriminated,
            measurement: "unloaded readings between the loads (zero checks): zero drift shows in them, load creep does not",
        }],
        plot_x,
        plot_labels: ("reading in the session", "combined signal, µV"),
        noise_sigma: None,
        replicates: Vec::new(),
        display: None,
        physical_params: Vec::new(),
        conditional: Vec::new(),
        assumptions: vec![clock.assumption().to_string()],
    };
    // A column that is zero everywhere (no shear loads, no holds) has no
    // parameter the data can determine: drop it with its parameter.
    for e in std::iter::once(&mut p.base).chain(p.candidates.iter_mut()) {
        let keep: Vec<bool> = e
            .columns
            .iter()
            .map(|c| c.iter().any(|&x| x != 0.0))
            .collect();
        let mut k = keep.iter();
        e.params.retain(|_| *k.next().expect("one per column"));
        let mut k = keep.iter();
        e.columns.retain(|_| *k.next().expect("one per column"));
    }
    p.candidates.retain(|e| !e.columns.is_empty());
    Ok(p)
}

/// The clock the zero drift is measured in, as the sessions' time stamps
/// and the training fit say.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum DriftClock {
    /// Each session's clock starts again: each session is zeroed at its
    /// first reading.
    Session,
    /// The time stamps continue from session to session and the bridges
    /// were not zeroed again: one zero, the dataset's first reading.
    Dataset,
    /// The time stamps continue, but each session was zeroed at its start.
    ZeroedEachSession,
}

impl DriftClock {
    fn signature(self) -> &'static str {
        match self {
            DriftClock::Session | DriftClock::ZeroedEachSession => {
                "unloaded readings drifting with the time since their session's first reading, loaded ones with the time since their zero"
            }
            DriftClock::Dataset => {
                "unloaded readings drifting with the time since the dataset's first reading (one zero for every session), loaded ones with the time since their zero"
            }
        }
    }

    fn assumption(self) -> &'static str {
        match self {
            DriftClock::Session => {
                "each session's clock starts again, so each session is taken as zeroed at its first reading: an unloaded reading holds the drift since then"
            }
            DriftClock::Dataset => {
                "the time stamps continue from session to session and the training sessions fit best with one zero for all: the bridges were not zeroed again, and an unloaded reading holds the drift since the dataset's first reading"
            }
            DriftClock::ZeroedEachSession => {
                "the time stamps continue from session to session, but the training sessions fit best with each session zeroed at its first reading: an unloaded reading holds the drift since its session's first"
            }
        }
    }
}
