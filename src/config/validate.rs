//! Validation of a whole configuration, one function per section, each
//! naming the first key found out of range and what it allows. The DAQ
//! section's checks are in `daq`, the simulated machine's in
//! `sim_hal` beside its parameters.

use hal::bridge::SampleRate;

use super::{Backend, Config, ConfigError};

impl Config {
    /// Checks every value against its allowed range.
    ///
    /// # Errors
    /// The first key found out of range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.validate_daemon()?;
        self.validate_axis()?;
        self.validate_piezo()?;
        self.validate_bridges()?;
        self.validate_calibration()?;
        self.validate_recoat()?;
        self.validate_collision()?;
        self.validate_recording()?;
        self.validate_backend()?;
        self.monitor
            .validate()
            .map_err(|(_, why)| ConfigError::Monitor(why))?;
        self.validate_tinyg()
    }

    /// `[auth]`, and `[daemon]` listening beyond loopback only with tokens.
    fn validate_daemon(&self) -> Result<(), ConfigError> {
        let dir = &self.daemon.sequences_dir;
        // A directory that does not exist lists no sequences; anything
        // else in its place is a mistake worth stopping for.
        if dir.as_os_str().is_empty() || dir.exists() && !dir.is_dir() {
            return Err(ConfigError::Invalid {
                key: "daemon.sequences_dir",
                value: format!("{:?}", dir.display().to_string()),
                allowed: "must be a directory (of NAME.toml sequence files)".into(),
            });
        }
        self.auth.validate().map_err(|e| ConfigError::Invalid {
            key: "auth.tokens",
            value: format!("{} token(s)", self.auth.tokens.len()),
            allowed: e.to_string(),
        })?;
        let d = &self.daemon;
        check(
            "daemon.header_timeout_s",
            d.header_timeout_s,
            d.header_timeout_s.is_finite() && (0.5..=300.0).contains(&d.header_timeout_s),
            "must be in 0.5..=300 s",
        )?;
        check(
            "daemon.body_timeout_s",
            d.body_timeout_s,
            (0.5..=3600.0).contains(&d.body_timeout_s),
            "must be in 0.5..=3600 s",
        )?;
        if !(8..=65_536).contains(&d.max_connections) {
            return Err(ConfigError::Invalid {
                key: "daemon.max_connections",
                value: d.max_connections.to_string(),
                allowed: "must be in 8..=65536".into(),
            });
        }
        for h in &d.allowed_hosts {
            if crate::http::guard::host_name(h).is_none() {
                return Err(ConfigError::Invalid {
                    key: "daemon.allowed_hosts",
                    value: format!("{h:?}"),
                    allowed: "a host name or IP address without a port or scheme, e.g. \"recoater.lab\" or \"[fd00::5]\"".into(),
                });
            }
        }
        for o in &d.allowed_origins {
            if crate::http::guard::origin(o).is_none() {
                return Err(ConfigError::Invalid {
                    key: "daemon.allowed_origins",
                    value: format!("{o:?}"),
                    allowed: "an origin `http://host[:port]` or `https://host[:port]`, no path"
                        .into(),
                });
            }
        }
        if !self.daemon.listen.is_loopback() && !self.auth.enabled() {
            return Err(ConfigError::Invalid {
                key: "daemon.listen",
                value: self.daemon.listen.to_string(),
                allowed: "a non-loopback address needs API tokens: add [[auth.tokens]] (see `recoater token new`)".into(),
            });
        }
        Ok(())
    }

    /// `[axis]`: the soft limits, the travel between them, the top speed.
    fn validate_axis(&self) -> Result<(), ConfigError> {
        let a = &self.axis;
        check(
            "axis.soft_min_mm",
            a.soft_min_mm,
            a.soft_min_mm >= 0.0,
            "must be >= 0 mm",
        )?;
        check(
            "axis.soft_max_mm",
            a.soft_max_mm,
            a.soft_max_mm > a.soft_min_mm && a.soft_max_mm <= 1000.0,
            &format!(
                "must be > axis.soft_min_mm ({}) and <= 1000 mm",
                a.soft_min_mm
            ),
        )?;
        check(
            "axis.travel_mm",
            a.travel_mm,
            a.travel_mm > a.soft_min_mm && a.travel_mm <= a.soft_max_mm,
            &format!(
                "must be in {} < travel <= {} mm (the soft limits)",
                a.soft_min_mm, a.soft_max_mm
            ),
        )?;
        check(
            "axis.max_velocity_mm_s",
            a.max_velocity_mm_s,
            a.max_velocity_mm_s > 0.0 && a.max_velocity_mm_s <= 150.0,
            "must be in 0 < v <= 150 mm/s",
        )?;
        check(
            "axis.min_velocity_mm_s",
            a.min_velocity_mm_s,
            a.min_velocity_mm_s > 0.0 && a.min_velocity_mm_s <= a.max_velocity_mm_s,
            &format!(
                "must be in 0 < v <= axis.max_velocity_mm_s ({} mm/s)",
                a.max_velocity_mm_s
            ),
        )?;
        // Shortest pass there is: the configured travel at top speed.
        let shortest = a.travel_mm / a.max_velocity_mm_s;
        if let Some(t) = a.max_pass_s_set {
            check(
                "axis.max_pass_s",
                t,
                t >= shortest && t <= 86_400.0,
                &format!(
                    "must be in {shortest:.3}..=86400 s (at least axis.travel_mm / axis.max_velocity_mm_s)"
                ),
            )?;
        }
        Ok(())
    }

    /// `[piezo]`: gain, slew, strokes and rising transfer functions.
    fn validate_piezo(&self) -> Result<(), ConfigError> {
        let p = &self.piezo;
        check(
            "piezo.amplifier_gain",
            p.amplifier_gain,
            p.amplifier_gain > 0.0 && p.amplifier_gain <= 50.0,
            "must be in 0 < gain <= 50 V/V",
        )?;
        check(
            "piezo.slew_v_per_s",
            p.slew_v_per_s,
            p.slew_v_per_s > 0.0 && p.slew_v_per_s <= 10_000.0,
            "must be in 0 < slew <= 10000 V/s",
        )?;
        for (key, v) in [
            ("piezo.stroke_left_um", p.stroke_left_um),
            ("piezo.stroke_right_um", p.stroke_right_um),
        ] {
            check(
                key,
                v,
                v > 0.0 && v <= 500.0,
                "must be in 0 < stroke <= 500 µm",
            )?;
        }
        for (key, v) in [
            ("piezo.rise_left_um_per_v", p.rise_left_um_per_v),
            ("piezo.rise_right_um_per_v", p.rise_right_um_per_v),
        ] {
            check(key, v, v > 0.0 && v <= 10.0, "must be in 0 < tf <= 10 µm/V")?;
        }
        Ok(())
    }

    /// `[bridges]`: the sample rate divisor and the decimation.
    fn validate_bridges(&self) -> Result<(), ConfigError> {
        let b = &self.bridges;
        check(
            "bridges.sample_rate_divisor",
            f64::from(b.sample_rate_divisor),
            SampleRate::from_divisor(b.sample_rate_divisor).is_some(),
            "must be an integer in 1..=31 (50 kS/s ÷ N)",
        )?;
        check(
            "bridges.decimation",
            b.decimation as f64,
            (1..=100_000).contains(&b.decimation),
            "must be an integer in 1..=100000",
        )?;
        Ok(())
    }

    /// `[calibration]`: the bridge transfer functions.
    fn validate_calibration(&self) -> Result<(), ConfigError> {
        let c = &self.calibration;
        for (key, v) in [
            ("calibration.normal_uv_per_n", c.normal_uv_per_n),
            ("calibration.shear_uv_per_n", c.shear_uv_per_n),
        ] {
            check(
                key,
                v,
                v.abs() >= 1e-3 && v.abs() <= 1e6,
                "must be non-zero, |tf| in 0.001..=1e6 µV/N",
            )?;
        }
        Ok(())
    }

    /// `[recoat]`: the layer range, the blade height the piezos reach, the tare.
    fn validate_recoat(&self) -> Result<(), ConfigError> {
        let r = &self.recoat;
        check(
            "recoat.layer_min_um",
            r.layer_min_um,
            r.layer_min_um > 0.0,
            "must be > 0 µm",
        )?;
        check(
            "recoat.layer_max_um",
            r.layer_max_um,
            r.layer_max_um >= r.layer_min_um && r.layer_max_um <= 1000.0,
            &format!(
                "must be in recoat.layer_min_um ({}) ..= 1000 µm",
                r.layer_min_um
            ),
        )?;
        let reach = self.max_blade_height_um();
        check(
            "recoat.blade_height_um",
            r.blade_height_um,
            r.blade_height_um >= 0.0 && r.blade_height_um <= reach,
            &format!("must be in 0..={reach:.1} µm (what both piezos reach at full scale)"),
        )?;
        check(
            "recoat.tare_s",
            r.tare_s,
            r.tare_s > 0.0 && r.tare_s <= 10.0,
            "must be in 0 < t <= 10 s",
        )?;
        Ok(())
    }

    /// `[collision]`: the force and force-rate limits.
    fn validate_collision(&self) -> Result<(), ConfigError> {
        let c = &self.collision;
        for (key, v) in [
            ("collision.max_fx_n", c.max_fx_n),
            ("collision.max_fz_n", c.max_fz_n),
        ] {
            check(key, v, v > 0.0 && v <= 100.0, "must be in 0 < F <= 100 N")?;
        }
        check(
            "collision.max_rate_n_per_s",
            c.max_rate_n_per_s,
            c.max_rate_n_per_s > 0.0,
            "must be > 0 N/s",
        )?;
        Ok(())
    }

    /// `[recording]`: the flush interval and the queue depths.
    fn validate_recording(&self) -> Result<(), ConfigError> {
        let rec = &self.recording;
        check(
            "recording.flush_interval_s",
            rec.flush_interval_s,
            rec.flush_interval_s > 0.0 && rec.flush_interval_s <= 1.0,
            "must be in 0 < t <= 1 s",
        )?;
        for (key, v) in [
            (
                "recording.recorder_queue_batches",
                rec.recorder_queue_batches,
            ),
            ("recording.live_queue_batches", rec.live_queue_batches),
        ] {
            check(
                key,
                v as f64,
                (1..=100_000).contains(&v),
                "must be an integer in 1..=100000",
            )?;
        }
        Ok(())
    }

    /// The backend's own sections: the simulated machine's parameters, or
    /// `[tinyg]` and `[daq]` for the hardware.
    fn validate_backend(&self) -> Result<(), ConfigError> {
        match self.machine.backend {
            Backend::Sim => self
                .sim
                .validate(&self.axis_limits())
                .map_err(ConfigError::Sim)?,
            Backend::Hardware => {
                if self.tinyg.is_none() {
                    return Err(ConfigError::Invalid {
                        key: "tinyg",
                        value: "missing".into(),
                        allowed: "the hardware backend needs a [tinyg] section with `port`".into(),
                    });
                }
                match &self.daq {
                    None => {
                        return Err(ConfigError::Invalid {
                            key: "daq",
                            value: "missing".into(),
                            allowed: "the hardware backend needs a [daq] section".into(),
                        });
                    }
                    Some(d) => d.validate()?,
                }
            }
        }
        Ok(())
    }

    /// `[tinyg]`, when present: a baud rate the board speaks.
    fn validate_tinyg(&self) -> Result<(), ConfigError> {
        if let Some(t) = &self.tinyg {
            check(
                "tinyg.baud",
                f64::from(t.baud),
                [9600, 19200, 38400, 57600, 115_200, 230_400].contains(&t.baud),
                "must be one of 9600, 19200, 38400, 57600, 115200, 230400",
            )?;
            // settings.h STATUS_REPORT_MIN_MS: the board raises less to 100.
            check(
                "tinyg.status_interval_ms",
                f64::from(t.status_interval_ms),
                (100..=2000).contains(&t.status_interval_ms),
                "must be 100..=2000 ms (the firmware's minimum is 100)",
            )?;
            if let Some(w) = t.watchdog_ms {
                let min = 5 * u64::from(t.status_interval_ms);
                check(
                    "tinyg.watchdog_ms",
                    w as f64,
                    w >= min.max(500) && w <= 30_000,
                    &format!(
                        "must be at least five status intervals ({min} ms) and 500 ms, at most 30000 ms"
                    ),
                )?;
            }
        }
        Ok(())
    }
}

/// `Ok` if `value` is finite and `ok`, else [`ConfigError::Invalid`] for
/// `key`.
pub(super) fn check(
    key: &'static str,
    value: f64,
    ok: bool,
    allowed: &str,
) -> Result<(), ConfigError> {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::Invalid {
            key,
            value: value.to_string(),
            allowed: allowed.to_string(),
        })
    }
}
