//! The layer monitor: every print layer's force trace read for recoating
//! defects, located on the plate, and acted on.
//!
//! After each layer's pass the print job hands the layer's trace to the
//! print's [`PrintMonitor`], which compares it with what the print's own
//! first layers taught it (docs/monitor.md):
//!
//! - **short feed**: the drag falls to the empty blade's level before the
//!   end of the build platform (where, and how much is left uncovered);
//! - **contact**: the normal force rises above the learnt drag over a
//!   stretch of the travel (a part standing proud, spatter): where along
//!   the travel and along the blade, peak forces and impulse;
//! - **growing contact**: a contact at the same place in consecutive layers
//!   with a rising peak, the precursor of a recoater crash;
//! - **debris**: a contact that does not come back at that place in the
//!   next layer (the earlier layer's verdict is revised then);
//! - **hopping**: a line in the spectrum of the normal force (frequency and
//!   amplitude);
//! - **drag drift**: the layer's drag against the learnt layers'.
//!
//! Each class has a print policy ([`Action`]): record, warn, pause or stop.

mod analyse;

pub use analyse::{LayerFeatures, PrintMonitor};

use serde::{Deserialize, Serialize};

/// What a layer's trace showed, most severe first in [`Verdict::SEVERITY`].
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    Serialize,
    Deserialize,
    utoipa::ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// Nothing found.
    Ok,
    /// The heap ran out before the end of the build platform.
    ShortFeed,
    /// The blade met something standing above the bed.
    Contact,
    /// A contact at the same place as in the layer before, stronger.
    GrowingContact,
    /// A contact that did not come back in the next layer.
    Debris,
    /// A periodic oscillation of the normal force.
    Hopping,
    /// The layer's drag moved away from the learnt layers'.
    DragDrift,
}

impl Verdict {
    /// Every class, most severe first.
    pub const SEVERITY: [Verdict; 7] = [
        Verdict::GrowingContact,
        Verdict::ShortFeed,
        Verdict::Contact,
        Verdict::Debris,
        Verdict::Hopping,
        Verdict::DragDrift,
        Verdict::Ok,
    ];

    /// The class's name as in the API.
    pub fn name(self) -> &'static str {
        match self {
            Verdict::Ok => "ok",
            Verdict::ShortFeed => "short_feed",
            Verdict::Contact => "contact",
            Verdict::GrowingContact => "growing_contact",
            Verdict::Debris => "debris",
            Verdict::Hopping => "hopping",
            Verdict::DragDrift => "drag_drift",
        }
    }

    fn rank(self) -> usize {
        Self::SEVERITY
            .iter()
            .position(|v| *v == self)
            .expect("every class is ranked")
    }
}

/// What the print does when the monitor finds a class.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize, utoipa::ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum Action {
    /// Stored with the layer, nothing more.
    Record,
    /// Stored and logged as a warning; counted.
    Warn,
    /// The print pauses after the layer and says why; `resume` goes on.
    Pause,
    /// The print is stopped (the machine goes to its safe state).
    Stop,
}

/// The action for each class.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields, default)]
pub struct Policy {
    /// Heap ran out early (default pause).
    pub short_feed: Action,
    /// A contact (default warn).
    pub contact: Action,
    /// A contact growing from layer to layer (default pause).
    pub growing_contact: Action,
    /// Debris (default warn).
    pub debris: Action,
    /// Hopping (default warn).
    pub hopping: Action,
    /// Drag drift (default warn).
    pub drag_drift: Action,
}

impl Default for Policy {
    fn default() -> Self {
        Self {
            short_feed: Action::Pause,
            contact: Action::Warn,
            growing_contact: Action::Pause,
            debris: Action::Warn,
            hopping: Action::Warn,
            drag_drift: Action::Warn,
        }
    }
}

impl Policy {
    /// The action for `v` (`ok` is recorded).
    pub fn action(&self, v: Verdict) -> Action {
        match v {
            Verdict::Ok => Action::Record,
            Verdict::ShortFeed => self.short_feed,
            Verdict::Contact => self.contact,
            Verdict::GrowingContact => self.growing_contact,
            Verdict::Debris => self.debris,
            Verdict::Hopping => self.hopping,
            Verdict::DragDrift => self.drag_drift,
        }
    }
}

/// The monitor's thresholds and geometry (config `[monitor]`, and per
/// print in the print request's `monitor` object).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields, default)]
pub struct MonitorSettings {
    /// Whether prints are monitored.
    pub enabled: bool,
    /// Start of the supply platform, mm: before it the blade runs over
    /// nothing, which gives the empty blade's level.
    pub supply_start_mm: f64,
    /// Start of the build platform, mm.
    pub build_start_mm: f64,
    /// End of the build platform, mm.
    pub build_end_mm: f64,
    /// Width of the bins along the travel, mm.
    pub bin_mm: f64,
    /// Layers the expected drag and its noise are learnt from (3–50).
    pub learn_layers: u32,
    /// A contact is reported when the normal force's excess over the
    /// learnt drag, summed over a stretch of the travel, exceeds this many
    /// of its own standard deviations.
    pub event_sigma: f64,
    /// …and its peak exceeds this, N (a floor for very quiet signals).
    pub event_min_n: f64,
    /// A short feed is reported when at least this much of the build
    /// platform is left uncovered, mm.
    pub short_feed_min_mm: f64,
    /// The drag counts as the empty blade's below this share of the
    /// expected drag at that place.
    pub empty_fraction: f64,
    /// Two contacts are at the same place within this distance along the
    /// travel, mm…
    pub same_place_mm: f64,
    /// …and this share of the blade's width along the blade.
    pub same_place_blade: f64,
    /// Lowest frequency searched for hopping, Hz.
    pub hop_min_hz: f64,
    /// Highest frequency searched for hopping, Hz (at most half the trace
    /// rate).
    pub hop_max_hz: f64,
    /// Hopping is reported when a spectral line's power exceeds the median
    /// power around it by this factor.
    pub hop_power_ratio: f64,
    /// …and its amplitude exceeds this share of the mean normal force's
    /// noise per bin.
    pub hop_min_sigma: f64,
    /// Drag drift is reported when the layer's drag differs from the
    /// learnt layers' by more than this share…
    pub drift_fraction: f64,
    /// …and by more than this many of the learnt layers' scatter.
    pub drift_sigma: f64,
    /// What each class makes the print do.
    pub policy: Policy,
}

impl Default for MonitorSettings {
    fn default() -> Self {
        Self {
            enabled: true,
            supply_start_mm: 40.0,
            build_start_mm: 120.0,
            build_end_mm: 260.0,
            bin_mm: 0.5,
            learn_layers: 5,
            event_sigma: 7.0,
            event_min_n: 0.0005,
            short_feed_min_mm: 4.0,
            empty_fraction: 0.2,
            same_place_mm: 2.0,
            same_place_blade: 0.15,
            hop_min_hz: 20.0,
            hop_max_hz: 250.0,
            hop_power_ratio: 40.0,
            hop_min_sigma: 0.5,
            drift_fraction: 0.15,
            drift_sigma: 4.0,
            policy: Policy::default(),
        }
    }
}

impl MonitorSettings {
    /// Checks every field.
    ///
    /// # Errors
    /// `(field, why)` for the first field out of range.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let check = |field: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err((
                    format!("monitor.{field}"),
                    format!("monitor.{field} = {v}: must be in {lo}..={hi}"),
                ))
            }
        };
        check("supply_start_mm", self.supply_start_mm, 0.0, 2000.0)?;
        check("build_start_mm", self.build_start_mm, 0.0, 2000.0)?;
        check("build_end_mm", self.build_end_mm, 0.0, 2000.0)?;
        if self.build_end_mm <= self.build_start_mm + 5.0
            || self.supply_start_mm > self.build_start_mm
        {
            return Err((
                "monitor.build_end_mm".into(),
                format!(
                    "monitor: needs supply_start_mm ({}) <= build_start_mm ({}) and build_end_mm ({}) at least 5 mm beyond it",
                    self.supply_start_mm, self.build_start_mm, self.build_end_mm
                ),
            ));
        }
        check("bin_mm", self.bin_mm, 0.05, 10.0)?;
        check("learn_layers", f64::from(self.learn_layers), 3.0, 50.0)?;
        check("event_sigma", self.event_sigma, 2.0, 100.0)?;
        check("event_min_n", self.event_min_n, 0.0, 100.0)?;
        check("short_feed_min_mm", self.short_feed_min_mm, 0.0, 2000.0)?;
        check("empty_fraction", self.empty_fraction, 0.01, 0.9)?;
        check("same_place_mm", self.same_place_mm, 0.1, 100.0)?;
        check("same_place_blade", self.same_place_blade, 0.01, 1.0)?;
        check("hop_min_hz", self.hop_min_hz, 0.1, 10_000.0)?;
        check("hop_max_hz", self.hop_max_hz, self.hop_min_hz, 10_000.0)?;
        check("hop_power_ratio", self.hop_power_ratio, 2.0, 1e6)?;
        check("hop_min_sigma", self.hop_min_sigma, 0.0, 100.0)?;
        check("drift_fraction", self.drift_fraction, 0.0, 10.0)?;
        check("drift_sigma", self.drift_sigma, 0.0, 100.0)?;
        Ok(())
    }
}

/// A short feed: where the heap ran out.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ShortFeed {
    /// Where the drag fell to the empty blade's level, mm.
    pub x_mm: f64,
    /// Build platform left uncovered, mm.
    pub uncovered_mm: f64,
}

/// A force event above the expected drag.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Event {
    /// `contact`, `growing_contact` or `debris`.
    pub class: Verdict,
    /// Where along the travel (the excess force's centroid), mm.
    pub x_mm: f64,
    /// Where along the blade, −1 (left flexure) … +1 (right), from the
    /// excess force's moment; absent without a load-position calibration.
    pub y: Option<f64>,
    /// Length of travel over which it acted, mm.
    pub length_mm: f64,
    /// Peak excess shear force, N.
    pub peak_fx_n: f64,
    /// Peak excess normal force, N.
    pub peak_fz_n: f64,
    /// Excess normal force integrated over time, N·s.
    pub impulse_n_s: f64,
    /// Its strength in standard deviations of the noise.
    pub sigma: f64,
    /// Consecutive layers a contact has been seen at this place.
    pub layers_seen: u32,
}

/// A periodic oscillation of the normal force.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Hop {
    /// Its frequency, Hz.
    pub frequency_hz: f64,
    /// Its amplitude, N.
    pub amplitude_n: f64,
    /// Its power over the median power around it.
    pub power_ratio: f64,
}

/// What the monitor found in one layer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct LayerReport {
    /// The layer, from 0.
    pub layer: u32,
    /// The most severe class found (`ok` if none).
    pub verdict: Verdict,
    /// Every class found, most severe first.
    pub classes: Vec<Verdict>,
    /// The expected drag is still being learnt from this print's layers:
    /// only short feeds are looked for.
    pub learning: bool,
    /// Mean shear force over the covered build platform, N.
    pub drag_n: f64,
    /// The drag against the learnt layers' (1: the same).
    pub drag_ratio: Option<f64>,
    /// Where the heap ran out.
    pub short_feed: Option<ShortFeed>,
    /// Contacts and debris.
    pub events: Vec<Event>,
    /// Hopping.
    pub hopping: Option<Hop>,
    /// The bins' start along the travel, mm, and width, mm.
    pub bins: [f64; 2],
    /// The normal force's excess over the learnt drag per bin, mN to
    /// 0.01 (null where nothing was measured), for the dashboard's layer
    /// image.
    pub residual_mn: Vec<Option<f64>>,
    /// Wall time the analysis took, ms.
    pub cost_ms: f64,
}

impl LayerReport {
    /// Sets `classes` and `verdict` from the findings.
    pub(crate) fn classify(&mut self, drift: bool) {
        let mut c = Vec::new();
        if self.short_feed.is_some() {
            c.push(Verdict::ShortFeed);
        }
        for e in &self.events {
            c.push(e.class);
        }
        if self.hopping.is_some() {
            c.push(Verdict::Hopping);
        }
        if drift {
            c.push(Verdict::DragDrift);
        }
        c.sort_by_key(|v| v.rank());
        c.dedup();
        self.verdict = c.first().copied().unwrap_or(Verdict::Ok);
        if c.is_empty() {
            c.push(Verdict::Ok);
        }
        self.classes = c;
    }

    /// The one-line account of the layer used in messages and logs.
    pub fn describe(&self) -> String {
        let mut parts = Vec::new();
        if let Some(s) = self.short_feed {
            parts.push(format!(
                "short feed: the heap ran out at x {:.1} mm, {:.1} mm uncovered",
                s.x_mm, s.uncovered_mm
            ));
        }
        for e in &self.events {
            let y =
                e.y.map_or(String::new(), |y| format!(", {y:+.2} along the blade"));
            parts.push(format!(
                "{} at x {:.1} mm{y}: peak Fz {:.1} mN, Fx {:.1} mN{}",
                e.class.name().replace('_', " "),
                e.x_mm,
                e.peak_fz_n * 1e3,
                e.peak_fx_n * 1e3,
                if e.layers_seen > 1 {
                    format!(", {} layers running", e.layers_seen)
                } else {
                    String::new()
                }
            ));
        }
        if let Some(h) = self.hopping {
            parts.push(format!(
                "hopping at {:.1} Hz, {:.1} mN",
                h.frequency_hz,
                h.amplitude_n * 1e3
            ));
        }
        if self.classes.contains(&Verdict::DragDrift) {
            parts.push(format!(
                "drag {:.0} % of the learnt layers'",
                self.drag_ratio.unwrap_or(1.0) * 100.0
            ));
        }
        if parts.is_empty() {
            "ok".into()
        } else {
            format!("layer {}: {}", self.layer, parts.join("; "))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_verdict_is_the_most_severe_class_and_ok_only_alone() {
        let mut r = LayerReport {
            layer: 3,
            verdict: Verdict::Ok,
            classes: Vec::new(),
            learning: false,
            drag_n: 0.02,
            drag_ratio: Some(1.3),
            short_feed: None,
            events: vec![Event {
                class: Verdict::Debris,
                x_mm: 150.0,
                y: Some(0.2),
                length_mm: 1.0,
                peak_fx_n: 0.01,
                peak_fz_n: 0.012,
                impulse_n_s: 1e-4,
                sigma: 9.0,
                layers_seen: 1,
            }],
            hopping: None,
            bins: [120.0, 0.5],
            residual_mn: Vec::new(),
            cost_ms: 0.1,
        };
        r.classify(true);
        assert_eq!(r.verdict, Verdict::Debris);
        assert_eq!(r.classes, [Verdict::Debris, Verdict::DragDrift]);
        assert!(
            r.describe()
                .starts_with("layer 3: debris at x 150.0 mm, +0.20"),
            "{}",
            r.describe()
        );
        r.short_feed = Some(ShortFeed {
            x_mm: 200.0,
            uncovered_mm: 60.0,
        });
        r.classify(false);
        assert_eq!(r.verdict, Verdict::ShortFeed);
        r.short_feed = None;
        r.events.clear();
        r.classify(false);
        assert_eq!(r.classes, [Verdict::Ok]);
        assert_eq!(r.describe(), "ok");
    }

    #[test]
    fn default_policy_pauses_for_growing_contact_and_short_feed_only() {
        let p = Policy::default();
        for v in Verdict::SEVERITY {
            let want = match v {
                Verdict::GrowingContact | Verdict::ShortFeed => Action::Pause,
                Verdict::Ok => Action::Record,
                _ => Action::Warn,
            };
            assert_eq!(p.action(v), want, "{v:?}");
        }
        assert!(Action::Stop > Action::Pause && Action::Pause > Action::Warn);
    }

    #[test]
    fn settings_out_of_range_are_named() {
        MonitorSettings::default().validate().unwrap();
        let bad = |f: fn(&mut MonitorSettings)| {
            let mut s = MonitorSettings::default();
            f(&mut s);
            s.validate().unwrap_err().0
        };
        assert_eq!(bad(|s| s.bin_mm = 0.0), "monitor.bin_mm");
        assert_eq!(bad(|s| s.learn_layers = 2), "monitor.learn_layers");
        assert_eq!(bad(|s| s.event_sigma = f64::NAN), "monitor.event_sigma");
        assert_eq!(bad(|s| s.hop_max_hz = 10.0), "monitor.hop_max_hz");
        assert_eq!(bad(|s| s.build_end_mm = 121.0), "monitor.build_end_mm");
    }
}
