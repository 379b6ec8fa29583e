//! `observations.csv`: the measured conditions (a repose test of a powder,
//! or a spread layer), what each row measures, and the measurement noise
//! that the replicates of a condition give.

use std::path::Path;

use dem::SizeSpec;

use crate::discrepancy::stats::chi2_quantile;
use crate::positioner::files::{FileError, err, next_record, open_csv};

/// The header of `observations.csv`, in order.
pub const HEADER: [&str; 9] = [
    "type",
    "powder",
    "layer_um",
    "velocity_mm_s",
    "angle_deg",
    "packing_fraction",
    "roughness_um",
    "fx_n_per_m",
    "fz_n_per_m",
];

/// Measurement noise assumed where a condition has no replicates: the
/// thesis's angle-of-repose spread over 16 runs (1.6–2.2°), and comparable
/// figures for the layer measures.
const DEFAULT_NOISE: [f64; 5] = [2.0, 0.02, 2.0, 0.002, 0.002];

/// What one row measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(super) enum Metric {
    Angle,
    Packing,
    Roughness,
    Fx,
    Fz,
}

impl Metric {
    pub(super) const ALL: [Metric; 5] = [
        Metric::Angle,
        Metric::Packing,
        Metric::Roughness,
        Metric::Fx,
        Metric::Fz,
    ];
    pub(super) fn index(self) -> usize {
        self as usize
    }
    pub(super) fn column(self) -> &'static str {
        HEADER[4 + self.index()]
    }
    pub(super) fn axis_label(self) -> &'static str {
        match self {
            Metric::Angle => "angle of repose, °",
            Metric::Packing => "packing fraction",
            Metric::Roughness => "roughness, µm",
            Metric::Fx => "shear force, N/m",
            Metric::Fz => "normal force, N/m",
        }
    }
}

/// A measured condition: a repose test of a powder, or a spread layer of a
/// powder at a layer thickness and velocity.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Condition {
    pub(super) repose: bool,
    pub(super) powder: String,
    pub(super) layer_um: f64,
    pub(super) velocity_mm_s: f64,
}

impl Condition {
    pub(super) fn label(&self) -> String {
        if self.repose {
            format!("repose, {} µm powder", self.powder)
        } else {
            format!(
                "recoat, {} µm powder, {} µm layer at {} mm/s",
                self.powder, self.layer_um, self.velocity_mm_s
            )
        }
    }
}

/// One measured value.
pub(super) struct Obs {
    pub(super) cond: usize,
    pub(super) metric: Metric,
    pub(super) value: f64,
}

/// Reads and checks `observations.csv`: its conditions in file order and
/// every measured value.
pub(super) fn read(file: &Path) -> Result<(Vec<Condition>, Vec<Obs>), FileError> {
    let (mut rdr, h) = open_csv(file)?;
    if h != HEADER {
        return Err(err(
            file,
            1,
            "-",
            format!("header must be `{}`", HEADER.join(",")),
        ));
    }
    let mut conds: Vec<Condition> = Vec::new();
    let mut obs = Vec::new();
    for rec in rdr.records() {
        let (line, rec) = next_record(file, rec)?;
        let cell = |k: usize| rec.get(k).unwrap_or("").trim();
        let num = |k: usize| -> Result<Option<f64>, FileError> {
            let s = cell(k);
            if s.is_empty() {
                return Ok(None);
            }
            match s.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(Some(v)),
                _ => Err(err(file, line, HEADER[k], format!("{s:?} is not a number"))),
            }
        };
        let repose = match cell(0) {
            "repose" => true,
            "recoat" => false,
            other => {
                return Err(err(
                    file,
                    line,
                    "type",
                    format!("{other:?}: must be `repose` or `recoat`"),
                ));
            }
        };
        let powder = cell(1).to_string();
        if let Err(e) = SizeSpec::parse_sieve(&powder) {
            return Err(err(file, line, "powder", e.to_string()));
        }
        let (layer, velocity) = (num(2)?, num(3)?);
        let cond = if repose {
            Condition {
                repose,
                powder,
                layer_um: 0.0,
                velocity_mm_s: 0.0,
            }
        } else {
            let Some(layer) = layer.filter(|v| *v > 0.0) else {
                return Err(err(file, line, "layer_um", "a recoat needs a layer > 0"));
            };
            let Some(velocity) = velocity.filter(|v| *v > 0.0) else {
                return Err(err(
                    file,
                    line,
                    "velocity_mm_s",
                    "a recoat needs a velocity > 0",
                ));
            };
            Condition {
                repose,
                powder,
                layer_um: layer,
                velocity_mm_s: velocity,
            }
        };
        let ci = match conds.iter().position(|c| *c == cond) {
            Some(i) => i,
            None => {
                conds.push(cond);
                conds.len() - 1
            }
        };
        let mut any = false;
        for m in Metric::ALL {
            let Some(v) = num(4 + m.index())? else {
                continue;
            };
            if repose != (m == Metric::Angle) {
                return Err(err(
                    file,
                    line,
                    m.column(),
                    if repose {
                        "a repose row measures only angle_deg"
                    } else {
                        "a recoat row has no angle_deg"
                    },
                ));
            }
            any = true;
            obs.push(Obs {
                cond: ci,
                metric: m,
                value: v,
            });
        }
        if !any {
            return Err(err(
                file,
                line,
                if repose {
                    "angle_deg"
                } else {
                    "packing_fraction"
                },
                "the row measures nothing",
            ));
        }
    }
    if conds.len() < 2 {
        return Err(err(
            file,
            1,
            "-",
            format!(
                "{} measured condition(s): need at least 2, since whole conditions are held out to judge the fit",
                conds.len()
            ),
        ));
    }
    Ok((conds, obs))
}

/// The observations of each condition and metric (its replicates), in
/// the order of the file.
pub(super) struct ReplicateGroups(pub(super) Vec<Vec<usize>>);

impl ReplicateGroups {
    pub(super) fn new(conds: usize, obs: &[Obs]) -> Self {
        let mut g = vec![Vec::new(); conds * Metric::ALL.len()];
        for (i, o) in obs.iter().enumerate() {
            g[o.cond * Metric::ALL.len() + o.metric.index()].push(i);
        }
        Self(g)
    }
    fn conds(&self) -> usize {
        self.0.len() / Metric::ALL.len()
    }
    pub(super) fn of(&self, cond: usize, m: Metric) -> &[usize] {
        &self.0[cond * Metric::ALL.len() + m.index()]
    }
}

/// Measurement noise per metric, from the replicates.
pub(super) struct ReplicateNoise {
    /// Pooled over every replicated condition; `None` without replicates.
    pub(super) pooled: [Option<f64>; 5],
    /// A condition's own, where the conditions' scatters differ.
    own: Vec<[Option<f64>; 5]>,
}

impl ReplicateNoise {
    pub(super) fn of(&self, cond: usize, m: Metric) -> f64 {
        let i = m.index();
        self.own[cond][i]
            .or(self.pooled[i])
            .unwrap_or(DEFAULT_NOISE[i])
    }
}

/// Replicates are separate tests (a new heap, a new layer), so their
/// scatter holds the realisation's spread as well as the instrument's, and
/// that spread differs between conditions: a cohesive fine powder's heaps
/// scatter far more than a free-flowing coarse one's. The scatter is
/// pooled over the conditions of a metric unless Bartlett's test says the
/// conditions' variances differ (p < 5 %); then each condition with at
/// least 4 replicates has its own. An own variance s² from n replicates
/// (ν = n − 1) is scaled by ν(ν − 1)/((ν − 2)(ν + 1)): the n residuals of
/// the condition then add up to n in units of it on average (their scatter
/// about the condition's mean contributes exactly ν, the mean's offset a
/// t²_ν of mean ν/(ν − 2)), as they do with a known noise.
pub(super) fn replicate_noise(reps: &ReplicateGroups, obs: &[Obs]) -> ReplicateNoise {
    let conds = reps.conds();
    let mut out = ReplicateNoise {
        pooled: [None; 5],
        own: vec![[None; 5]; conds],
    };
    for m in Metric::ALL {
        // (condition, ν, s²) of every replicated condition.
        let groups: Vec<(usize, f64, f64)> = (0..conds)
            .filter_map(|c| {
                let v: Vec<f64> = reps.of(c, m).iter().map(|&i| obs[i].value).collect();
                (v.len() > 1).then(|| {
                    let mu = v.iter().sum::<f64>() / v.len() as f64;
                    let nu = (v.len() - 1) as f64;
                    let ss: f64 = v.iter().map(|x| (x - mu).powi(2)).sum();
                    (c, nu, (ss / nu).max(1e-18))
                })
            })
            .collect();
        let dof: f64 = groups.iter().map(|g| g.1).sum();
        if dof < 2.0 {
            continue;
        }
        let pooled = groups.iter().map(|g| g.1 * g.2).sum::<f64>() / dof;
        out.pooled[m.index()] = Some(pooled.sqrt().max(1e-9));
        let k = groups.len() as f64;
        if groups.len() < 2 {
            continue;
        }
        let t = (dof * pooled.ln() - groups.iter().map(|g| g.1 * g.2.ln()).sum::<f64>())
            / (1.0
                + (groups.iter().map(|g| 1.0 / g.1).sum::<f64>() - 1.0 / dof) / (3.0 * (k - 1.0)));
        if t > chi2_quantile(k - 1.0, 0.95) {
            for &(c, nu, var) in &groups {
                if nu >= 3.0 {
                    let scale = nu * (nu - 1.0) / ((nu - 2.0) * (nu + 1.0));
                    out.own[c][m.index()] = Some((var * scale).sqrt().max(1e-9));
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn repose(powder: &str) -> Condition {
        Condition {
            repose: true,
            powder: powder.into(),
            layer_um: 0.0,
            velocity_mm_s: 0.0,
        }
    }

    /// Four replicates per condition around 20° with the given half spread
    /// (±a, ±a/3: sample variance 20 a²/27).
    fn angles(spreads: &[f64]) -> Vec<Obs> {
        spreads
            .iter()
            .enumerate()
            .flat_map(|(cond, &a)| {
                [a, a / 3.0, -a / 3.0, -a].map(|d| Obs {
                    cond,
                    metric: Metric::Angle,
                    value: 20.0 + d,
                })
            })
            .collect()
    }

    #[test]
    fn replicate_noise_is_pooled_unless_the_scatters_differ() {
        let conds = [repose("45-106"), repose("25-63"), repose("15-45")];
        let var = |a: f64| 20.0 * a * a / 27.0;
        // Equal scatters: one pooled value, no condition of its own.
        let noise = |spreads: &[f64]| {
            let obs = angles(spreads);
            replicate_noise(&ReplicateGroups::new(conds.len(), &obs), &obs)
        };
        let n = noise(&[1.0, 1.0, 1.0]);
        let pooled = n.pooled[Metric::Angle.index()].unwrap();
        assert!((pooled - var(1.0).sqrt()).abs() < 1e-12);
        assert!((n.of(2, Metric::Angle) - pooled).abs() < 1e-12);
        // One condition scattering 8× as much: Bartlett's test rejects
        // equal variances, and each condition has its own, times
        // ν(ν − 1)/((ν − 2)(ν + 1)) = 1.5 for 4 replicates.
        let n = noise(&[1.0, 1.0, 8.0]);
        assert!((n.of(0, Metric::Angle) - (1.5 * var(1.0)).sqrt()).abs() < 1e-12);
        assert!((n.of(2, Metric::Angle) - (1.5 * var(8.0)).sqrt()).abs() < 1e-12);
        // Without replicates: the default.
        assert_eq!(n.of(0, Metric::Packing), DEFAULT_NOISE[1]);
    }
}
