//! Counters of the daemon, rendered in the Prometheus text format at
//! `GET /metrics`.

use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};

/// Counters updated by the device task; read by `GET /metrics`.
#[derive(Debug, Default)]
pub struct Metrics {
    /// Bridge samples acquired (per bridge frame of four readings).
    pub bridge_samples: AtomicU64,
    /// Bridge samples the input lost (overruns).
    pub bridge_lost_samples: AtomicU64,
    /// Bridge blocks read.
    pub bridge_blocks: AtomicU64,
    /// Runs ended by the collision monitor.
    pub collision_trips: AtomicU64,
    /// Runs ended because the motion controller's link was lost.
    pub link_losses: AtomicU64,
    /// Device errors that ended a run (`fault`).
    pub device_faults: AtomicU64,
    /// Samples dropped for slow consumers (recorder and live).
    pub consumer_lost_samples: AtomicU64,
    /// Print layers the layer monitor judged, by verdict, in the order of
    /// [`crate::monitor::Verdict::SEVERITY`].
    pub monitor_layers: [AtomicU64; 7],
    /// Defects the layer monitor found, by class (same order).
    pub monitor_findings: [AtomicU64; 7],
}

impl Metrics {
    /// Counts a layer the monitor judged, or (`revised`) a verdict it
    /// changed afterwards (a contact found to be debris).
    pub fn count_layer(&self, report: &crate::monitor::LayerReport, revised: bool) {
        let at = |v: crate::monitor::Verdict| {
            crate::monitor::Verdict::SEVERITY
                .iter()
                .position(|s| *s == v)
                .expect("every class is ranked")
        };
        if revised {
            Self::add(
                &self.monitor_findings[at(crate::monitor::Verdict::Debris)],
                1,
            );
            return;
        }
        Self::add(&self.monitor_layers[at(report.verdict)], 1);
        for c in report
            .classes
            .iter()
            .filter(|c| **c != crate::monitor::Verdict::Ok)
        {
            Self::add(&self.monitor_findings[at(*c)], 1);
        }
    }

    /// Adds `n` to a counter.
    pub fn add(c: &AtomicU64, n: u64) {
        c.fetch_add(n, Ordering::Relaxed);
    }

    /// The text exposition: these counters, the runs per kind and state,
    /// and the gauges given.
    pub fn render(&self, runs: &[(String, String, u64)], gauges: &[(&str, &str, f64)]) -> String {
        let mut out = String::new();
        let counter = |out: &mut String, name: &str, help: &str, v: &AtomicU64| {
            let _ = writeln!(out, "# HELP {name} {help}");
            let _ = writeln!(out, "# TYPE {name} counter");
            let _ = writeln!(out, "{name} {}", v.load(Ordering::Relaxed));
        };
        counter(
            &mut out,
            "recoater_bridge_samples_total",
            "Bridge samples acquired (frames of four bridges).",
            &self.bridge_samples,
        );
        counter(
            &mut out,
            "recoater_bridge_lost_samples_total",
            "Bridge samples lost by the input (overruns).",
            &self.bridge_lost_samples,
        );
        counter(
            &mut out,
            "recoater_bridge_blocks_total",
            "Bridge blocks read.",
            &self.bridge_blocks,
        );
        counter(
            &mut out,
            "recoater_collision_trips_total",
            "Runs ended by the collision monitor.",
            &self.collision_trips,
        );
        counter(
            &mut out,
            "recoater_link_losses_total",
            "Runs ended by a lost motion-controller link.",
            &self.link_losses,
        );
        counter(
            &mut out,
            "recoater_device_faults_total",
            "Runs ended by a device error.",
            &self.device_faults,
        );
        counter(
            &mut out,
            "recoater_consumer_lost_samples_total",
            "Recorded samples dropped for slow consumers (recorder, live subscribers).",
            &self.consumer_lost_samples,
        );
        let labelled = |out: &mut String, name: &str, help: &str, v: &[AtomicU64; 7]| {
            let _ = writeln!(out, "# HELP {name} {help}");
            let _ = writeln!(out, "# TYPE {name} counter");
            for (c, v) in crate::monitor::Verdict::SEVERITY.iter().zip(v) {
                let _ = writeln!(
                    out,
                    "{name}{{class=\"{}\"}} {}",
                    c.name(),
                    v.load(Ordering::Relaxed)
                );
            }
        };
        labelled(
            &mut out,
            "recoater_monitor_layers_total",
            "Print layers the layer monitor judged, by the layer's verdict (its most severe class).",
            &self.monitor_layers,
        );
        labelled(
            &mut out,
            "recoater_monitor_findings_total",
            "Classes the layer monitor found in print layers (a layer may show several).",
            &self.monitor_findings,
        );
        let _ = writeln!(
            out,
            "# HELP recoater_runs Runs in the history by kind and state."
        );
        let _ = writeln!(out, "# TYPE recoater_runs gauge");
        for (kind, state, n) in runs {
            let _ = writeln!(
                out,
                "recoater_runs{{kind=\"{kind}\",state=\"{state}\"}} {n}"
            );
        }
        for (name, help, v) in gauges {
            let _ = writeln!(out, "# HELP {name} {help}");
            let _ = writeln!(out, "# TYPE {name} gauge");
            let _ = writeln!(out, "{name} {v}");
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exposition_has_help_type_and_values() {
        let m = Metrics::default();
        Metrics::add(&m.collision_trips, 2);
        let text = m.render(
            &[("recoat".into(), "completed".into(), 5)],
            &[("recoater_live_subscribers", "Live subscribers.", 3.0)],
        );
        assert!(text.contains(
            "# TYPE recoater_collision_trips_total counter\nrecoater_collision_trips_total 2\n"
        ));
        assert!(text.contains("recoater_runs{kind=\"recoat\",state=\"completed\"} 5\n"));
        assert!(text.contains("recoater_live_subscribers 3\n"));
    }
}
