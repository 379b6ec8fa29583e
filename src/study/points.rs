//! A task's scenario settings from the study's values: the fixed ones, the
//! point's swept ones, then the seed and the threads, each assigned as the
//! command line would take the same flag (`column_height_um = 500` is
//! `--column-height-um 500`), so a value means the same in a study as on
//! the command line.

use dem::Settings;
use dem::setup::Field;

use super::error::{CheckError, ParseError, PointError};
use super::{Study, Task, describe, value_text};

/// Parses a value's text as the command line parses the flag's.
fn parse<T: std::str::FromStr>(flag: &str, text: &str) -> Result<T, PointError>
where
    ParseError: From<T::Err>,
{
    text.parse().map_err(|e| PointError::Invalid {
        flag: flag.into(),
        value: text.into(),
        reason: ParseError::from(e),
    })
}

fn assign(s: &mut Settings, key: &str, value: &toml::Value) -> Result<(), PointError> {
    let flag = key.replace('_', "-");
    // Values go through their text, as an argument would: a study's
    // `0.1` and the command line's `0.1` are the same number.
    let text = value_text(value);
    match s.field(&flag) {
        None => return Err(PointError::Unknown(flag)),
        Some(Field::Number(v)) => *v = parse(&flag, &text)?,
        Some(Field::OptionalNumber(v)) => *v = Some(parse(&flag, &text)?),
        Some(Field::Count(v)) => *v = parse(&flag, &text)?,
        Some(Field::Threads(v)) => *v = parse(&flag, &text)?,
        Some(Field::Text(v)) => *v = text,
        Some(Field::Flag(v)) => *v = parse(&flag, &text)?,
    }
    Ok(())
}

impl Study {
    /// The scenario settings of task `t`: types checked, ranges not (a
    /// value out of range fails its point when it runs).
    ///
    /// # Errors
    /// [`CheckError::Point`] naming the point and the first bad parameter.
    pub fn settings(&self, t: &Task) -> Result<Settings, CheckError> {
        let point = |problem| CheckError::Point {
            point: t.point,
            params: describe(&t.params),
            problem,
        };
        let mut s = Settings::new(self.scenario);
        let mut seen = std::collections::BTreeSet::new();
        for (k, v) in self.fixed.iter().chain(&t.params) {
            let flag = k.replace('_', "-");
            if !seen.insert(flag.clone()) && s.field(&flag).is_some() {
                return Err(point(PointError::Repeated { flag }));
            }
            assign(&mut s, k, v).map_err(point)?;
        }
        let c = s.common_mut();
        c.seed = t.seed;
        c.threads = self.threads;
        Ok(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn study(extra: &str) -> Study {
        toml::from_str(&format!(
            "name = \"t\"\nscenario = \"repose\"\nmetrics = [\"angle_deg\"]\n{extra}"
        ))
        .unwrap()
    }

    fn first_error(s: &Study) -> String {
        let t = &s.tasks().unwrap()[0];
        s.settings(t).unwrap_err().to_string()
    }

    #[test]
    fn values_are_assigned_by_their_flag_names() {
        let s = study(
            "threads = 2\n[fixed]\npowder = \"45-106\"\ncolumn_height_um = 500\n[sweep]\nrolling = [0.05]",
        );
        let t = &s.tasks().unwrap()[0];
        let Settings::Repose(r) = s.settings(t).unwrap() else {
            panic!("a repose study")
        };
        assert_eq!(r.common.powder, "45-106");
        assert_eq!(r.column_height_um, Some(500.0));
        assert_eq!(r.common.rolling, 0.05);
        assert_eq!((r.common.seed, r.common.threads), (1, 2));
    }

    #[test]
    fn mistakes_are_worded_as_the_command_line_words_them() {
        let e = first_error(&study(
            "[fixed]\ncolumn_height = 5\n[sweep]\nrolling = [0.1]",
        ));
        assert_eq!(
            e,
            "point 0 (rolling = 0.1): unexpected argument '--column-height' found"
        );
        let e = first_error(&study("[sweep]\nsurface_energy = [\"lots\"]"));
        assert_eq!(
            e,
            "point 0 (surface_energy = lots): invalid value 'lots' for '--surface-energy <SURFACE_ENERGY>': invalid float literal"
        );
        let e = first_error(&study(
            "[fixed]\nrolling = 0.1\n[sweep]\nrelax-ms = [1]\nrelax_ms = [2]",
        ));
        assert!(
            e.contains("'--relax-ms <RELAX_MS>' cannot be used multiple times"),
            "{e}"
        );
    }
}
