//! Particle sizes: a lognormal distribution by volume fitted to a sieve
//! range or to D10/D50/D90, truncated, and sampled by number.

use rand::Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::scenario::ParamError;

/// A sieve-range name that is neither one of the thesis's powders nor a
/// `MIN-MAX` or `MIN-MAX/MEAN` range in µm.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "{0:?}: not a sieve range; use MIN-MAX or MIN-MAX/MEAN in µm (0 ≤ MIN < MEAN < MAX ≤ 500; MEAN defaults to the middle), e.g. 0-25, 15-45, 45-106, 32-95/72, or fine, medium, coarse"
)]
pub struct SieveError(pub String);

/// z of the 10 % / 90 % points of a standard normal.
const Z90: f64 = 1.281_551_6;
/// z of the 1 % / 99 % points.
const Z99: f64 = 2.326_347_9;

/// How the powder's sizes are given.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum SizeSpec {
    /// A sieve range with its volume-weighted mean diameter (thesis 5.4.1:
    /// fine 0–25 µm mean 14, medium 15–45 mean 34, coarse 45–106 mean 72).
    /// The median by volume is the mean; the upper sieve limit is taken as
    /// the D90; sizes are truncated to the sieve range and to the 1 %–99 %
    /// volume quantiles.
    Sieve {
        /// Lower sieve limit, µm (may be 0).
        min_um: f64,
        /// Upper sieve limit, µm.
        max_um: f64,
        /// Mean (median by volume) diameter, µm.
        mean_um: f64,
    },
    /// Volume percentiles; truncated to the 1 %–99 % volume quantiles.
    Percentiles {
        /// D10 by volume, µm.
        d10_um: f64,
        /// D50 by volume, µm.
        d50_um: f64,
        /// D90 by volume, µm.
        d90_um: f64,
    },
    /// All particles the same size.
    Mono {
        /// Diameter, µm.
        d_um: f64,
    },
}

impl SizeSpec {
    /// The fine powder, 0–25 µm.
    pub const FINE: Self = Self::Sieve {
        min_um: 0.0,
        max_um: 25.0,
        mean_um: 14.0,
    };
    /// The medium (standard) powder, 15–45 µm: the calibrated default.
    pub const MEDIUM: Self = Self::Sieve {
        min_um: 15.0,
        max_um: 45.0,
        mean_um: 34.0,
    };
    /// The coarse powder, 45–106 µm.
    pub const COARSE: Self = Self::Sieve {
        min_um: 45.0,
        max_um: 106.0,
        mean_um: 72.0,
    };

    /// The thesis powder named by its sieve range (`0-25`, `15-45`,
    /// `45-106`) or by `fine`, `medium`, `coarse`; None for any other.
    pub fn by_name(name: &str) -> Option<Self> {
        match name.trim().to_ascii_lowercase().as_str() {
            "0-25" | "fine" => Some(Self::FINE),
            "15-45" | "medium" => Some(Self::MEDIUM),
            "45-106" | "coarse" => Some(Self::COARSE),
            _ => None,
        }
    }

    /// A sieve range by name: one of the thesis's three (with its measured
    /// mean, see [`SizeSpec::by_name`]), or any other `MIN-MAX` in µm,
    /// whose mean is then the middle of the range, or `MIN-MAX/MEAN` with
    /// its volume-weighted mean given. The last names a thesis powder scaled
    /// to another size with its shape kept: `31.76-95.29/72` is the medium
    /// powder (15–45 µm, mean 34) scaled by 72/34 to the coarse powder's
    /// mean.
    ///
    /// # Errors
    /// What is wrong with the name.
    pub fn parse_sieve(name: &str) -> Result<Self, SieveError> {
        if let Some(s) = Self::by_name(name) {
            return Ok(s);
        }
        let bad = || SieveError(name.to_string());
        let num = |t: &str| -> Result<f64, SieveError> {
            let v: f64 = t.trim().parse().map_err(|_| bad())?;
            if v.is_finite() { Ok(v) } else { Err(bad()) }
        };
        let (range, mean) = match name.trim().split_once('/') {
            Some((range, mean)) => (range, Some(num(mean)?)),
            None => (name.trim(), None),
        };
        let (a, b) = range.split_once('-').ok_or_else(bad)?;
        let (min, max) = (num(a)?, num(b)?);
        let mean = mean.unwrap_or(0.5 * (min + max));
        if !(min >= 0.0 && min < mean && mean < max && max <= 500.0) {
            return Err(bad());
        }
        Ok(Self::Sieve {
            min_um: min,
            max_um: max,
            mean_um: mean,
        })
    }

    /// Checks the numbers.
    ///
    /// # Errors
    /// The name of the first bad field and why.
    pub fn validate(&self) -> Result<(), ParamError> {
        let pos = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ParamError(format!(
                    "{name} must be a positive size, got {v}"
                )))
            }
        };
        match *self {
            Self::Sieve {
                min_um,
                max_um,
                mean_um,
            } => {
                if !(min_um.is_finite() && min_um >= 0.0) {
                    return Err(ParamError(format!(
                        "powder.min_um must be ≥ 0, got {min_um}"
                    )));
                }
                pos("powder.max_um", max_um)?;
                pos("powder.mean_um", mean_um)?;
                if !(min_um < mean_um && mean_um < max_um) {
                    return Err(ParamError(format!(
                        "powder.mean_um must lie inside the sieve range {min_um}–{max_um}, got {mean_um}"
                    )));
                }
                Ok(())
            }
            Self::Percentiles {
                d10_um,
                d50_um,
                d90_um,
            } => {
                pos("powder.d10_um", d10_um)?;
                pos("powder.d50_um", d50_um)?;
                pos("powder.d90_um", d90_um)?;
                if !(d10_um < d50_um && d50_um < d90_um) {
                    return Err(ParamError(format!(
                        "powder percentiles must rise: d10 {d10_um} < d50 {d50_um} < d90 {d90_um}"
                    )));
                }
                Ok(())
            }
            Self::Mono { d_um } => pos("powder.d_um", d_um),
        }
    }

    /// The fitted, truncated distribution.
    pub fn fit(&self) -> Lognormal {
        match *self {
            Self::Sieve {
                min_um,
                max_um,
                mean_um,
            } => {
                let mu = mean_um.ln();
                let sigma = (max_um / mean_um).ln() / Z90;
                Lognormal {
                    mu_ln_um: mu,
                    sigma,
                    d_min_um: min_um.max((mu - Z99 * sigma).exp()),
                    d_max_um: max_um.min((mu + Z99 * sigma).exp()),
                }
            }
            Self::Percentiles {
                d10_um,
                d50_um,
                d90_um,
            } => {
                let mu = d50_um.ln();
                let sigma = (d90_um / d10_um).ln() / (2.0 * Z90);
                Lognormal {
                    mu_ln_um: mu,
                    sigma,
                    d_min_um: (mu - Z99 * sigma).exp(),
                    d_max_um: (mu + Z99 * sigma).exp(),
                }
            }
            Self::Mono { d_um } => Lognormal {
                mu_ln_um: d_um.ln(),
                sigma: 0.0,
                d_min_um: d_um,
                d_max_um: d_um,
            },
        }
    }
}

/// A truncated lognormal size distribution by volume.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Lognormal {
    /// Mean of ln(d/µm) by volume (ln of the volume median).
    pub mu_ln_um: f64,
    /// Standard deviation of ln d.
    pub sigma: f64,
    /// Smallest diameter, µm.
    pub d_min_um: f64,
    /// Largest diameter, µm.
    pub d_max_um: f64,
}

impl Lognormal {
    /// Volume median diameter, µm.
    pub fn d50_um(&self) -> f64 {
        self.mu_ln_um.exp()
    }

    /// Draws one diameter by number, µm. A lognormal by volume with
    /// (μ, σ) is lognormal by number with (μ − 3σ², σ).
    pub fn sample_um<R: Rng + ?Sized>(&self, rng: &mut R) -> f64 {
        if self.sigma == 0.0 || self.d_min_um >= self.d_max_um {
            return self.d_max_um;
        }
        let normal = Normal::new(self.mu_ln_um - 3.0 * self.sigma * self.sigma, self.sigma)
            .expect("finite sigma");
        loop {
            let d = normal.sample(rng).exp();
            if d >= self.d_min_um && d <= self.d_max_um {
                return d;
            }
        }
    }

    /// Mean particle volume by number, µm³, by sampling (deterministic).
    pub fn mean_volume_um3(&self) -> f64 {
        use rand::SeedableRng;
        let mut rng = rand::rngs::StdRng::seed_from_u64(12345);
        let n = 20_000;
        let s: f64 = (0..n)
            .map(|_| {
                let d = self.sample_um(&mut rng);
                std::f64::consts::PI / 6.0 * d * d * d
            })
            .sum();
        s / n as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn medium_sieve_fit_and_volume_median() {
        let l = SizeSpec::MEDIUM.fit();
        assert!((l.d50_um() - 34.0).abs() < 1e-9);
        assert!((l.d_max_um - 45.0).abs() < 1e-9);
        assert!(l.d_min_um > 15.0 && l.d_min_um < 25.0, "{l:?}");
        // Volume-weighted median of number samples ≈ 34 µm (truncation at
        // the D90 pulls it down a little).
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let mut d: Vec<f64> = (0..50_000).map(|_| l.sample_um(&mut rng)).collect();
        d.sort_by(f64::total_cmp);
        let total: f64 = d.iter().map(|x| x * x * x).sum();
        let mut acc = 0.0;
        let med = d
            .iter()
            .find(|x| {
                acc += *x * *x * *x;
                acc >= 0.5 * total
            })
            .copied()
            .unwrap();
        assert!((med - 33.0).abs() < 1.5, "{med}");
    }

    #[test]
    fn percentiles_fit() {
        let l = SizeSpec::Percentiles {
            d10_um: 20.0,
            d50_um: 30.0,
            d90_um: 45.0,
        }
        .fit();
        assert!((l.d50_um() - 30.0).abs() < 1e-9);
        assert!(((l.mu_ln_um + Z90 * l.sigma).exp() - 45.0).abs() < 0.5);
    }

    #[test]
    fn sieve_ranges_parse_by_name_or_limits() {
        assert_eq!(SizeSpec::parse_sieve("15-45"), Ok(SizeSpec::MEDIUM));
        assert_eq!(SizeSpec::parse_sieve("coarse"), Ok(SizeSpec::COARSE));
        assert_eq!(
            SizeSpec::parse_sieve(" 20-63 "),
            Ok(SizeSpec::Sieve {
                min_um: 20.0,
                max_um: 63.0,
                mean_um: 41.5
            })
        );
        assert_eq!(
            SizeSpec::parse_sieve("31.76-95.29/72"),
            Ok(SizeSpec::Sieve {
                min_um: 31.76,
                max_um: 95.29,
                mean_um: 72.0
            })
        );
        for bad in [
            "45-15",
            "abc",
            "0-600",
            "20",
            "-5-10",
            "nan-3",
            "15-45/45",
            "15-45/10",
            "15-45/",
            "15-45/x",
            "15-45/inf",
            "15-45/30/31",
            "/30",
        ] {
            let e = SizeSpec::parse_sieve(bad).unwrap_err().to_string();
            assert!(
                e.contains(bad.trim()) && e.contains("MIN-MAX"),
                "{bad}: {e}"
            );
        }
    }
}
