//! Parameter sweeps: experiment configs with some numeric settings
//! replaced, laid out as a grid, one axis at a time, or a Latin hypercube.
//!
//! A setting is named by its dotted path in the config's TOML
//! (`twin.robot.latency_s`, `faults.wrong_scan_rate`, `twin.timing.stall_s[1]`).
//! The path must already exist in the resolved config (every default is
//! written out), so a typo is an error rather than a silently unused key,
//! and the changed config is validated like any other.

use crate::{ExperimentConfig, ExperimentError};
use mocomp_core::Rng;
use serde::{Deserialize, Serialize};

/// One swept setting and the values it takes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Axis {
    /// Dotted TOML path, optionally ending in an array index (`a.b[1]`).
    pub path: String,
    /// The values, in the order given (a Latin hypercube spans their range).
    pub values: Vec<f64>,
}

impl Axis {
    /// Parses `path=lo:hi:n` (n values evenly spaced, ends included),
    /// `path=v1,v2,...` or `path=v`.
    pub fn parse(spec: &str) -> Result<Self, ExperimentError> {
        let bad = |why: &str| ExperimentError::Config(format!("--param `{spec}`: {why}"));
        let (path, vals) = spec
            .split_once('=')
            .ok_or_else(|| bad("expected PATH=LO:HI:N or PATH=V1,V2,..."))?;
        let path = path.trim();
        if path.is_empty() || path.split('.').any(|p| p.trim().is_empty()) {
            return Err(bad("the path is empty or has an empty part"));
        }
        let num = |s: &str| -> Result<f64, ExperimentError> {
            let v: f64 = s
                .trim()
                .parse()
                .map_err(|_| bad(&format!("`{s}` is not a number")))?;
            if v.is_finite() {
                Ok(v)
            } else {
                Err(bad("values must be finite"))
            }
        };
        let values = if vals.contains(':') {
            let parts: Vec<&str> = vals.split(':').collect();
            let [lo, hi, n] = parts[..] else {
                return Err(bad("a range is LO:HI:N"));
            };
            let (lo, hi) = (num(lo)?, num(hi)?);
            let n: usize = n
                .trim()
                .parse()
                .map_err(|_| bad("N must be a whole number"))?;
            if !(1..=1000).contains(&n) {
                return Err(bad("N must be 1..=1000"));
            }
            if n == 1 {
                vec![lo]
            } else {
                (0..n)
                    .map(|i| lo + (hi - lo) * i as f64 / (n - 1) as f64)
                    .collect()
            }
        } else {
            vals.split(',').map(num).collect::<Result<Vec<_>, _>>()?
        };
        if values.is_empty() {
            return Err(bad("no values"));
        }
        Ok(Axis {
            path: path.to_string(),
            values,
        })
    }

    fn range(&self) -> (f64, f64) {
        let lo = self.values.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = self
            .values
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        (lo, hi)
    }
}

/// How the axes are combined into parameter sets.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Design {
    /// Every combination of the axes' values.
    Grid,
    /// The config as it is, then each axis's values with the others left
    /// at the config's own (a sensitivity study, one curve per axis).
    OneAtATime,
    /// `samples` sets, each axis's range cut into `samples` strata and
    /// each stratum used once (random point in it, random pairing).
    Latin { samples: usize, seed: u64 },
}

/// A setting and its value in one parameter set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Setting {
    pub path: String,
    pub value: f64,
}

/// One parameter set: the settings it changes (none: the config as is).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Point {
    pub settings: Vec<Setting>,
}

impl Point {
    /// `path=value` pairs, comma-separated (`defaults` when none).
    pub fn label(&self) -> String {
        if self.settings.is_empty() {
            return "defaults".into();
        }
        self.settings
            .iter()
            .map(|s| format!("{}={}", s.path, significant(s.value)))
            .collect::<Vec<_>>()
            .join(",")
    }
    /// The value this set gives `path`, if it changes it.
    pub fn get(&self, path: &str) -> Option<f64> {
        self.settings
            .iter()
            .find(|s| s.path == path)
            .map(|s| s.value)
    }
}

impl Point {
    /// Parses `PATH=V,PATH=V,...` (or `defaults`): one line of a sets file.
    pub fn parse(line: &str) -> Result<Self, ExperimentError> {
        let line = line.trim();
        if line == "defaults" {
            return Ok(Point::default());
        }
        let mut settings = Vec::new();
        for part in line.split(',') {
            let a = Axis::parse(part)?;
            let [value] = a.values[..] else {
                return Err(ExperimentError::Config(format!(
                    "`{part}`: a set gives one value per setting"
                )));
            };
            if settings.iter().any(|s: &Setting| s.path == a.path) {
                return Err(ExperimentError::Config(format!(
                    "`{line}`: {} is given twice",
                    a.path
                )));
            }
            settings.push(Setting {
                path: a.path,
                value,
            });
        }
        Ok(Point { settings })
    }
}

/// `v` to 4 significant digits, as the shortest decimal that reads back
/// to that (labels and sets files stay readable; a Latin hypercube's
/// draws have 16).
pub fn significant(v: f64) -> f64 {
    if v == 0.0 || !v.is_finite() {
        return v;
    }
    let digits = 3 - v.abs().log10().floor() as i32;
    let scale = 10f64.powi(digits);
    (v * scale).round() / scale
}

/// The parameter sets of a design, in a fixed order.
pub fn points(axes: &[Axis], design: Design) -> Result<Vec<Point>, ExperimentError> {
    for (i, a) in axes.iter().enumerate() {
        if axes[..i].iter().any(|b| b.path == a.path) {
            return Err(ExperimentError::Config(format!(
                "--param {} is given twice",
                a.path
            )));
        }
    }
    let set = |path: &str, value: f64| Setting {
        path: path.to_string(),
        value,
    };
    Ok(match design {
        Design::Grid => {
            let total: usize = axes.iter().map(|a| a.values.len()).product();
            if total > 100_000 {
                return Err(ExperimentError::Config(format!(
                    "the grid has {total} sets; use --design lhs"
                )));
            }
            (0..total)
                .map(|mut k| {
                    let mut settings = Vec::with_capacity(axes.len());
                    // The last axis varies fastest.
                    for a in axes.iter().rev() {
                        settings.push(set(&a.path, a.values[k % a.values.len()]));
                        k /= a.values.len();
                    }
                    settings.reverse();
                    Point { settings }
                })
                .collect()
        }
        Design::OneAtATime => std::iter::once(Point::default())
            .chain(axes.iter().flat_map(|a| {
                a.values.iter().map(|&v| Point {
                    settings: vec![set(&a.path, v)],
                })
            }))
            .collect(),
        Design::Latin { samples, seed } => {
            if !(1..=10_000).contains(&samples) {
                return Err(ExperimentError::Config(
                    "--samples must be 1..=10000".into(),
                ));
            }
            let mut rng = Rng::derive(seed, "sweep-latin-hypercube");
            let mut columns: Vec<Vec<f64>> = Vec::with_capacity(axes.len());
            for a in axes {
                let (lo, hi) = a.range();
                let mut strata: Vec<usize> = (0..samples).collect();
                // Fisher-Yates: a random pairing of strata across axes.
                for i in (1..samples).rev() {
                    strata.swap(i, rng.below(i + 1));
                }
                columns.push(
                    strata
                        .into_iter()
                        .map(|s| lo + (hi - lo) * (s as f64 + rng.uniform()) / samples as f64)
                        .collect(),
                );
            }
            (0..samples)
                .map(|k| Point {
                    settings: axes
                        .iter()
                        .zip(&columns)
                        .map(|(a, c)| set(&a.path, c[k]))
                        .collect(),
                })
                .collect()
        }
    })
}

/// `cfg` with the point's settings applied, validated.
pub fn apply(cfg: &ExperimentConfig, point: &Point) -> Result<ExperimentConfig, ExperimentError> {
    if point.settings.is_empty() {
        return Ok(cfg.clone());
    }
    let mut doc = toml::Value::try_from(cfg)
        .map_err(|e| ExperimentError::Config(format!("cannot serialise the config: {e}")))?;
    for s in &point.settings {
        set_path(&mut doc, &s.path, s.value)?;
    }
    let out: ExperimentConfig = doc.try_into().map_err(|e| {
        ExperimentError::Config(format!(
            "{}: the swept config is malformed: {e}",
            point.label()
        ))
    })?;
    out.validate()
        .map_err(|e| ExperimentError::Config(format!("{}: {e}", point.label())))?;
    Ok(out)
}

/// The number `cfg` has at `path` (`None` if there is none).
pub fn value_at(cfg: &ExperimentConfig, path: &str) -> Option<f64> {
    let mut doc = toml::Value::try_from(cfg).ok()?;
    let node = walk(&mut doc, path).ok()?;
    match node {
        toml::Value::Float(v) => Some(*v),
        toml::Value::Integer(v) => Some(*v as f64),
        _ => None,
    }
}

/// The value at `path` inside `doc`.
fn walk<'a>(doc: &'a mut toml::Value, path: &str) -> Result<&'a mut toml::Value, ExperimentError> {
    let unknown = |why: &str| ExperimentError::Config(format!("--param {path}: {why}"));
    let mut node = doc;
    for part in path.split('.') {
        let (key, index) = match part.split_once('[') {
            Some((k, rest)) => {
                let i: usize = rest
                    .strip_suffix(']')
                    .and_then(|s| s.parse().ok())
                    .ok_or_else(|| unknown("an index is written [N]"))?;
                (k, Some(i))
            }
            None => (part, None),
        };
        node = node
            .as_table_mut()
            .and_then(|t| t.get_mut(key))
            .ok_or_else(|| unknown(&format!("no setting `{key}` here (see --print-config)")))?;
        if let Some(i) = index {
            node = node
                .as_array_mut()
                .and_then(|a| a.get_mut(i))
                .ok_or_else(|| unknown(&format!("`{key}` has no element {i}")))?;
        }
    }
    Ok(node)
}

/// Sets the number at `path` (which must exist and be a number).
fn set_path(doc: &mut toml::Value, path: &str, value: f64) -> Result<(), ExperimentError> {
    let unknown = |why: &str| ExperimentError::Config(format!("--param {path}: {why}"));
    let node = walk(doc, path)?;
    *node = match node {
        toml::Value::Float(_) => toml::Value::Float(value),
        toml::Value::Integer(_) if value.fract() == 0.0 && value.abs() < 9.0e15 => {
            toml::Value::Integer(value as i64)
        }
        toml::Value::Integer(_) => return Err(unknown("this setting takes whole numbers")),
        // A switch is swept as 0 (off) and 1 (on).
        toml::Value::Boolean(_) if value == 0.0 || value == 1.0 => {
            toml::Value::Boolean(value == 1.0)
        }
        toml::Value::Boolean(_) => return Err(unknown("a switch takes 0 (off) or 1 (on)")),
        _ => return Err(unknown("not a number")),
    };
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_ranges_and_lists() {
        let a = Axis::parse("twin.robot.latency_s=0.02:0.2:10").unwrap();
        assert_eq!(a.values.len(), 10);
        assert!((a.values[0] - 0.02).abs() < 1e-12 && (a.values[9] - 0.2).abs() < 1e-12);
        let b = Axis::parse("faults.wrong_scan_rate=0,0.1, 0.2").unwrap();
        assert_eq!(b.values, vec![0.0, 0.1, 0.2]);
        for bad in [
            "latency", "x=1:2", "x=1:2:0", "x=a", "=1", "x..y=1", "x=nan",
        ] {
            assert!(Axis::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn designs_have_the_expected_sets() {
        let axes = vec![
            Axis::parse("a=1,2").unwrap(),
            Axis::parse("b=10,20,30").unwrap(),
        ];
        let g = points(&axes, Design::Grid).unwrap();
        assert_eq!(g.len(), 6);
        assert_eq!(g[1].label(), "a=1,b=20");
        assert_eq!(significant(0.083289153), 0.08329);
        assert_eq!(significant(5.897815972), 5.898);
        assert_eq!(significant(-120.0), -120.0);
        let o = points(&axes, Design::OneAtATime).unwrap();
        assert_eq!(o.len(), 6);
        assert_eq!(o[0].label(), "defaults");
        assert_eq!(o[5].get("b"), Some(30.0));
        let l = points(
            &axes,
            Design::Latin {
                samples: 8,
                seed: 3,
            },
        )
        .unwrap();
        assert_eq!(
            l,
            points(
                &axes,
                Design::Latin {
                    samples: 8,
                    seed: 3
                }
            )
            .unwrap()
        );
        // Each of the 8 strata of each axis holds exactly one set.
        for (path, lo, hi) in [("a", 1.0, 2.0), ("b", 10.0, 30.0)] {
            let mut strata: Vec<usize> = l
                .iter()
                .map(|p| (((p.get(path).unwrap() - lo) / (hi - lo)) * 8.0) as usize)
                .collect();
            strata.sort_unstable();
            assert_eq!(strata, (0..8).collect::<Vec<_>>());
        }
        assert!(points(&[axes[0].clone(), axes[0].clone()], Design::Grid).is_err());
    }

    #[test]
    fn applies_settings_and_rejects_unknown_or_invalid_ones() {
        let base = crate::presets::preset("paper-fig4a").unwrap();
        let p = Point {
            settings: vec![
                Setting {
                    path: "twin.robot.latency_s".into(),
                    value: 0.15,
                },
                Setting {
                    path: "twin.timing.stall_s[1]".into(),
                    value: 0.5,
                },
                Setting {
                    path: "twin.geometry.n_bscans".into(),
                    value: 5.0,
                },
            ],
        };
        let c = apply(&base, &p).unwrap();
        assert_eq!(c.twin.robot.latency_s, 0.15);
        assert_eq!(c.twin.timing.stall_s, [0.1, 0.5]);
        let mut pred = base.clone();
        pred.controller = crate::ControllerConfig::Predictive(Default::default());
        let one = |path: &str, value: f64| Point {
            settings: vec![Setting {
                path: path.into(),
                value,
            }],
        };
        let on = apply(&pred, &one("controller.identify_robot", 1.0)).unwrap();
        assert!(
            matches!(on.controller, crate::ControllerConfig::Predictive(p) if p.identify_robot)
        );
        assert!(apply(&pred, &one("controller.identify_robot", 0.5)).is_err());
        for (path, v) in [
            ("twin.robot.latency", 0.1),
            ("twin.robot.latency_s.x", 0.1),
            ("twin.timing.stall_s[2]", 0.1),
            ("twin.geometry.n_bscans", 4.5),
            ("name", 1.0),
            ("twin.robot.tau_s", -1.0),
        ] {
            let e = apply(&base, &one(path, v)).unwrap_err();
            assert!(e.is_bad_input(), "{path}: {e}");
        }
    }
}
