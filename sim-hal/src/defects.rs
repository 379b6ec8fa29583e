//! Recoating defects the simulated machine can make during a print, so the
//! layer monitor can be tested without hardware.
//!
//! A print may carry a [`PrintDefects`] (the print request's `sim`
//! object). Before each layer the daemon resolves it for that layer
//! ([`PrintDefects::at_layer`]) and hands the result to the plant
//! ([`crate::SimMachine::set_layer_defects`]); the bridges then read the
//! powder's drag plus whatever the defects add. The defect classes follow
//! the recoater-related anomalies of layer-image monitoring (Scime & Beuth,
//! Additive Manufacturing 2018): incomplete spreading (a short dose), parts
//! standing proud of the bed (super-elevation and warping, growing from
//! layer to layer), debris (an agglomerate the blade meets once), and
//! hopping (the blade bouncing as it spreads).
//!
//! The contact law is the one the simulated obstacle already used: the
//! blade tip runs into something standing `h` above the build surface with
//! a gap `g` under it, penetration `h − g`, normal force
//! `dig_stiffness · (h − g)` pushing the blade up and shear `0.8 ×` that.
//! Hopping oscillates the blade tip's height; the powder under it answers
//! with `compaction_n_per_um` per µm (the layer's compaction stiffness, far
//! softer than a solid part).

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::powder::{BladeLoad, PowderBed};

/// Most parts in a print, and most pieces of debris in one layer.
pub const MAX_PARTS: usize = 50;

/// Most debris entries in a print.
pub const MAX_DEBRIS: usize = 1000;

/// A part on the plate whose top stands above (or, negative, below) the
/// powder surface and rises from layer to layer (warping).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Part {
    /// Where along the travel its leading edge is, mm from home.
    pub x_mm: f64,
    /// Where along the blade it is, −1 (left flexure) … +1 (right).
    pub y: f64,
    /// Its length along the travel, mm.
    #[serde(default = "default_part_length")]
    pub length_mm: f64,
    /// Height of its top above the build surface at layer 0, µm (negative:
    /// below the surface, not yet touched).
    pub top_um: f64,
    /// How much its top rises per layer, µm.
    #[serde(default)]
    pub rise_um_per_layer: f64,
}

fn default_part_length() -> f64 {
    3.0
}

/// An agglomerate or spatter particle lying on the bed in one layer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Debris {
    /// The layer it lies in.
    pub layer: u32,
    /// Where along the travel, mm.
    pub x_mm: f64,
    /// Where along the blade, −1 … +1.
    pub y: f64,
    /// How far it stands above the build surface, µm.
    #[serde(default = "default_debris_height")]
    pub height_um: f64,
    /// How far the blade drags it before it breaks or is buried, mm.
    #[serde(default = "default_debris_length")]
    pub length_mm: f64,
}

fn default_debris_height() -> f64 {
    60.0
}

fn default_debris_length() -> f64 {
    1.0
}

/// The blade bouncing as it spreads.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Hopping {
    /// First layer that hops.
    #[serde(default)]
    pub from_layer: u32,
    /// Last layer that hops; every later one if absent.
    #[serde(default)]
    pub to_layer: Option<u32>,
    /// Oscillation frequency, Hz.
    pub frequency_hz: f64,
    /// Amplitude of the blade tip's height, µm.
    pub amplitude_um: f64,
}

/// The powder's drag changing from a layer on (a new powder lot, a
/// humidity change): every force of the powder scaled.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DragDrift {
    /// First layer that drifts.
    pub from_layer: u32,
    /// Relative change of the drag per layer from there (0.05: +5 % per
    /// layer), not below −0.9 in all.
    pub per_layer: f64,
    /// The drift stops growing after this many layers.
    #[serde(default)]
    pub layers: Option<u32>,
}

/// What the simulated machine does wrong during one print.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PrintDefects {
    /// Powder dosed per layer as a multiple of what the layer needs,
    /// instead of `sim.powder.dose_factor`; below 1 the heap runs out
    /// before the end of the build platform (a short feed).
    pub dose_factor: Option<f64>,
    /// First layer the dose applies to.
    pub dose_from_layer: u32,
    /// Last layer the dose applies to; every later one if absent.
    pub dose_to_layer: Option<u32>,
    /// Parts standing proud of the bed.
    pub parts: Vec<Part>,
    /// Debris in given layers.
    pub debris: Vec<Debris>,
    /// Chance per layer of one agglomerate at a random place on the build
    /// platform (drawn from `seed` and the layer).
    pub debris_rate: f64,
    /// Seed of the random debris.
    pub seed: u64,
    /// Blade hopping.
    pub hopping: Option<Hopping>,
    /// Drag drift.
    pub drag_drift: Option<DragDrift>,
}

/// Something standing above the build surface that the blade tip meets.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Bump {
    /// Leading edge along the travel, mm.
    pub x_mm: f64,
    /// Position along the blade, −1 … +1.
    pub y: f64,
    /// Length along the travel, mm.
    pub length_mm: f64,
    /// Height above the build surface, µm.
    pub height_um: f64,
}

/// The defects of one layer, resolved from [`PrintDefects`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LayerDefects {
    /// The layer.
    pub layer: u32,
    /// Dose for this layer, if it differs from the bed's.
    pub dose_factor: Option<f64>,
    /// Parts and debris the blade may meet.
    pub bumps: Vec<Bump>,
    /// Hopping: frequency, Hz, and amplitude, µm.
    pub hop: Option<(f64, f64)>,
    /// Factor on the powder's drag.
    pub drag_scale: f64,
}

impl Default for LayerDefects {
    fn default() -> Self {
        Self {
            layer: 0,
            dose_factor: None,
            bumps: Vec::new(),
            hop: None,
            drag_scale: 1.0,
        }
    }
}

/// A defect description that cannot be simulated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("sim.{field}: {why}")]
pub struct DefectError {
    /// The offending field.
    pub field: String,
    /// What is wrong with it.
    pub why: String,
}

fn bad(field: impl Into<String>, why: impl Into<String>) -> DefectError {
    DefectError {
        field: field.into(),
        why: why.into(),
    }
}

fn check(field: &str, v: f64, lo: f64, hi: f64) -> Result<(), DefectError> {
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(bad(field, format!("{v} is outside {lo} … {hi}")))
    }
}

impl PrintDefects {
    /// Checks every field against what the plant can simulate on `bed`.
    ///
    /// # Errors
    /// The first field out of range, named.
    pub fn validate(&self, bed: &PowderBed) -> Result<(), DefectError> {
        if let Some(d) = self.dose_factor {
            check("dose_factor", d, 0.0, 10.0)?;
        }
        let x_range = (bed.supply_start_mm, bed.overflow_mm);
        for (i, p) in self.parts.iter().enumerate() {
            check(&format!("parts[{i}].x_mm"), p.x_mm, x_range.0, x_range.1)?;
            check(&format!("parts[{i}].y"), p.y, -1.0, 1.0)?;
            check(&format!("parts[{i}].length_mm"), p.length_mm, 0.1, 100.0)?;
            check(&format!("parts[{i}].top_um"), p.top_um, -10_000.0, 1000.0)?;
            check(
                &format!("parts[{i}].rise_um_per_layer"),
                p.rise_um_per_layer,
                -100.0,
                100.0,
            )?;
        }
        for (i, d) in self.debris.iter().enumerate() {
            check(&format!("debris[{i}].x_mm"), d.x_mm, x_range.0, x_range.1)?;
            check(&format!("debris[{i}].y"), d.y, -1.0, 1.0)?;
            check(&format!("debris[{i}].height_um"), d.height_um, 0.0, 1000.0)?;
            check(&format!("debris[{i}].length_mm"), d.length_mm, 0.1, 50.0)?;
        }
        check("debris_rate", self.debris_rate, 0.0, 1.0)?;
        if let Some(h) = &self.hopping {
            check("hopping.frequency_hz", h.frequency_hz, 0.1, 2000.0)?;
            check("hopping.amplitude_um", h.amplitude_um, 0.0, 100.0)?;
        }
        if let Some(d) = &self.drag_drift {
            check("drag_drift.per_layer", d.per_layer, -0.5, 0.5)?;
        }
        // Every active part and piece of debris is checked at each bridge
        // sample: keep the plant's work per sample bounded.
        if self.parts.len() > MAX_PARTS {
            return Err(bad(
                "parts",
                format!("{} parts: at most {MAX_PARTS}", self.parts.len()),
            ));
        }
        if self.debris.len() > MAX_DEBRIS {
            return Err(bad(
                "debris",
                format!("{} entries: at most {MAX_DEBRIS}", self.debris.len()),
            ));
        }
        let mut per_layer = std::collections::HashMap::new();
        for d in &self.debris {
            let n = per_layer.entry(d.layer).or_insert(0usize);
            *n += 1;
            if *n > MAX_PARTS {
                return Err(bad(
                    "debris",
                    format!("layer {}: more than {MAX_PARTS} pieces of debris", d.layer),
                ));
            }
        }
        Ok(())
    }

    /// The defects of layer `layer` on `bed`.
    pub fn at_layer(&self, layer: u32, bed: &PowderBed) -> LayerDefects {
        let in_range = |from: u32, to: Option<u32>| layer >= from && to.is_none_or(|t| layer <= t);
        let dose_factor = self
            .dose_factor
            .filter(|_| in_range(self.dose_from_layer, self.dose_to_layer));
        let mut bumps: Vec<Bump> = self
            .parts
            .iter()
            .map(|p| Bump {
                x_mm: p.x_mm,
                y: p.y,
                length_mm: p.length_mm,
                height_um: p.top_um + p.rise_um_per_layer * f64::from(layer),
            })
            .filter(|b| b.height_um > -1000.0)
            .collect();
        bumps.extend(
            self.debris
                .iter()
                .filter(|d| d.layer == layer)
                .map(|d| Bump {
                    x_mm: d.x_mm,
                    y: d.y,
                    length_mm: d.length_mm,
                    height_um: d.height_um,
                }),
        );
        if self.debris_rate > 0.0 {
            let mut rng = StdRng::seed_from_u64(self.seed ^ (u64::from(layer) << 20) ^ 0xdeb5);
            if rng.random::<f64>() < self.debris_rate {
                bumps.push(Bump {
                    x_mm: rng.random_range(bed.build_start_mm..bed.build_end_mm - 1.0),
                    y: rng.random_range(-0.9..0.9),
                    length_mm: default_debris_length(),
                    height_um: default_debris_height(),
                });
            }
        }
        let hop = self
            .hopping
            .filter(|h| in_range(h.from_layer, h.to_layer))
            .map(|h| (h.frequency_hz, h.amplitude_um));
        let drag_scale = self.drag_drift.map_or(1.0, |d| {
            let n = layer.saturating_sub(d.from_layer);
            let n = d.layers.map_or(n, |m| n.min(m));
            if layer < d.from_layer {
                1.0
            } else {
                (1.0 + d.per_layer * f64::from(n)).max(0.1)
            }
        });
        LayerDefects {
            layer,
            dose_factor,
            bumps,
            hop,
            drag_scale,
        }
    }
}

impl LayerDefects {
    /// The blade tip's height change from hopping at device time `t_s`, µm
    /// (positive: up, the gap grows).
    pub fn hop_um(&self, t_s: f64) -> f64 {
        self.hop.map_or(0.0, |(f, a)| {
            a * (2.0 * std::f64::consts::PI * f * t_s).sin()
        })
    }

    /// The loads the defects add with the blade at `x_mm` moving forward at
    /// `v_mm_s`, gaps under its two ends `gap_left_um`/`gap_right_um`
    /// (hopping already included), each load at its own place along the
    /// blade.
    pub fn loads<'a>(
        &'a self,
        bed: &'a PowderBed,
        x_mm: f64,
        v_mm_s: f64,
        hop_um: f64,
        gap_left_um: f64,
        gap_right_um: f64,
    ) -> impl Iterator<Item = BladeLoad> + 'a {
        // An iterator, not a vector: this runs at every bridge sample.
        let moving = v_mm_s > 0.0;
        let contacts = self
            .bumps
            .iter()
            .filter(move |b| moving && x_mm >= b.x_mm && x_mm < b.x_mm + b.length_mm)
            .filter_map(move |b| {
                let s = 0.5 * (b.y + 1.0);
                let gap = gap_left_um + s * (gap_right_um - gap_left_um);
                let pen = b.height_um - gap;
                (pen > 0.0).then(|| {
                    let fz = bed.dig_stiffness_n_per_um * pen;
                    BladeLoad {
                        fx_n: 0.8 * fz,
                        fz_n: fz,
                        position: b.y,
                    }
                })
            });
        // The blade pressing down (hop < 0) compacts the powder under it,
        // which pushes back up; rising, it unloads.
        let hop = (moving && self.hop.is_some() && bed.over_powder(x_mm)).then(|| BladeLoad {
            fx_n: 0.0,
            fz_n: -bed.compaction_n_per_um * hop_um,
            position: 0.0,
        });
        contacts.chain(hop)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_warping_part_rises_per_layer_and_loads_the_blade_where_it_stands() {
        let bed = PowderBed::default();
        let d = PrintDefects {
            parts: vec![Part {
                x_mm: 180.0,
                y: 0.5,
                length_mm: 4.0,
                top_um: 10.0,
                rise_um_per_layer: 5.0,
            }],
            ..PrintDefects::default()
        };
        d.validate(&bed).unwrap();
        let l3 = d.at_layer(3, &bed);
        assert_eq!(l3.bumps[0].height_um, 25.0);
        // Gap 20 µm at the part (y = 0.5: three quarters towards the right
        // end, gaps 16 and 21.33 µm): 25 − 20 = 5 µm at 0.05 N/µm.
        let loads: Vec<BladeLoad> = l3
            .loads(&bed, 181.0, 100.0, 0.0, 16.0, 16.0 + 4.0 / 0.75)
            .collect();
        assert_eq!(loads.len(), 1);
        assert!((loads[0].fz_n - 0.25).abs() < 1e-9, "{loads:?}");
        assert!((loads[0].fx_n - 0.2).abs() < 1e-9);
        assert_eq!(loads[0].position, 0.5);
        // Before and after the part, nothing.
        assert_eq!(l3.loads(&bed, 179.9, 100.0, 0.0, 20.0, 20.0).count(), 0);
        assert_eq!(l3.loads(&bed, 184.0, 100.0, 0.0, 20.0, 20.0).count(), 0);
        // Layer 1: top 15 µm under a 20 µm gap, no contact.
        let layer1 = d.at_layer(1, &bed);
        assert_eq!(layer1.loads(&bed, 181.0, 100.0, 0.0, 20.0, 20.0).count(), 0);
    }

    #[test]
    fn random_debris_is_drawn_from_the_seed_and_layer() {
        let bed = PowderBed::default();
        let d = PrintDefects {
            debris_rate: 0.5,
            seed: 7,
            ..PrintDefects::default()
        };
        let n: usize = (0..200).map(|l| d.at_layer(l, &bed).bumps.len()).sum();
        assert!((70..130).contains(&n), "about half of 200 layers: {n}");
        assert_eq!(d.at_layer(11, &bed), d.at_layer(11, &bed));
        for l in 0..200 {
            for b in d.at_layer(l, &bed).bumps {
                assert!(b.x_mm >= bed.build_start_mm && b.x_mm < bed.build_end_mm);
            }
        }
    }

    #[test]
    fn bad_defects_are_named() {
        let bed = PowderBed::default();
        let d = PrintDefects {
            parts: vec![Part {
                x_mm: 500.0,
                y: 0.0,
                length_mm: 3.0,
                top_um: 0.0,
                rise_um_per_layer: 0.0,
            }],
            ..PrintDefects::default()
        };
        assert_eq!(d.validate(&bed).unwrap_err().field, "parts[0].x_mm");
        let d = PrintDefects {
            hopping: Some(Hopping {
                from_layer: 0,
                to_layer: None,
                frequency_hz: f64::NAN,
                amplitude_um: 1.0,
            }),
            ..PrintDefects::default()
        };
        assert_eq!(d.validate(&bed).unwrap_err().field, "hopping.frequency_hz");
        let part = Part {
            x_mm: 150.0,
            y: 0.0,
            length_mm: 3.0,
            top_um: 0.0,
            rise_um_per_layer: 0.0,
        };
        let d = PrintDefects {
            parts: vec![part; MAX_PARTS + 1],
            ..PrintDefects::default()
        };
        assert_eq!(d.validate(&bed).unwrap_err().field, "parts");
        let piece = Debris {
            layer: 3,
            x_mm: 150.0,
            y: 0.0,
            height_um: 60.0,
            length_mm: 1.0,
        };
        let d = PrintDefects {
            debris: vec![piece; MAX_PARTS + 1],
            ..PrintDefects::default()
        };
        let e = d.validate(&bed).unwrap_err();
        assert_eq!(e.field, "debris");
        assert!(e.why.contains("layer 3"), "{e}");
    }

    #[test]
    fn drag_drift_and_dose_apply_from_their_layers() {
        let bed = PowderBed::default();
        let d = PrintDefects {
            dose_factor: Some(0.6),
            dose_from_layer: 5,
            drag_drift: Some(DragDrift {
                from_layer: 10,
                per_layer: 0.1,
                layers: Some(3),
            }),
            ..PrintDefects::default()
        };
        assert_eq!(d.at_layer(4, &bed).dose_factor, None);
        assert_eq!(d.at_layer(5, &bed).dose_factor, Some(0.6));
        assert_eq!(d.at_layer(9, &bed).drag_scale, 1.0);
        assert!((d.at_layer(12, &bed).drag_scale - 1.2).abs() < 1e-12);
        assert!((d.at_layer(20, &bed).drag_scale - 1.3).abs() < 1e-12);
    }
}
