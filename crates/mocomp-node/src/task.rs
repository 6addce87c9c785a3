//! The operator's task interface over ROS: one `std_msgs/String` per
//! request on the node's `~task` topic, its state on `~task_state`
//! (latched). Requests:
//!
//! - `hold`: keep the tip-to-retina distance (the paper's experiment 1);
//! - `insert <depth>`: insert to relative depth `depth` (0 at the ILM, 1 at
//!   the RPE), then compensate there, pump off;
//! - `inject <seconds>`: after an `insert`, run the pump this long while
//!   compensating, then stop;
//! - `inject <depth> <seconds>`: both (the paper's experiment 2);
//! - `retract`: stop compensating and withdraw the needle along Z by the
//!   configured distance at the retraction speed, then stop;
//! - `stop`: zero velocity, nothing runs.
//!
//! Insertion and injection are the twin runner's: the experiment config's
//! injection settings (speed, tolerance, retraction speed, pump rate) or
//! the paper's, with the requested depth and duration.

use mocomp_experiment::{ExperimentConfig, TaskConfig};

/// One operator request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TaskRequest {
    Hold,
    Insert {
        depth: f64,
    },
    /// `depth`: `None` to inject at the depth an `insert` reached.
    Inject {
        depth: Option<f64>,
        seconds: f64,
    },
    Retract,
    Stop,
}

/// Parses a request; the error says what is accepted.
pub fn parse(text: &str) -> Result<TaskRequest, String> {
    let words: Vec<&str> = text.split_whitespace().collect();
    let num = |w: &str, what: &str| -> Result<f64, String> {
        match w.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(format!("{what} `{w}` is not a number")),
        }
    };
    let depth = |w: &str| -> Result<f64, String> {
        let d = num(w, "depth")?;
        if (0.0..1.0).contains(&d) {
            Ok(d)
        } else {
            Err(format!(
                "depth {d} is outside [0, 1) (0 at the ILM, 1 at the RPE)"
            ))
        }
    };
    let seconds = |w: &str| -> Result<f64, String> {
        let s = num(w, "duration")?;
        if s > 0.0 && s <= 600.0 {
            Ok(s)
        } else {
            Err(format!("injection of {s} s: expected (0, 600] s"))
        }
    };
    match words.as_slice() {
        ["hold"] => Ok(TaskRequest::Hold),
        ["insert", d] => Ok(TaskRequest::Insert { depth: depth(d)? }),
        ["inject", s] => Ok(TaskRequest::Inject {
            depth: None,
            seconds: seconds(s)?,
        }),
        ["inject", d, s] => Ok(TaskRequest::Inject {
            depth: Some(depth(d)?),
            seconds: seconds(s)?,
        }),
        ["retract"] => Ok(TaskRequest::Retract),
        ["stop"] => Ok(TaskRequest::Stop),
        _ => Err(format!(
            "`{}`: expected hold | insert DEPTH | inject SECONDS | inject DEPTH SECONDS | retract | stop",
            text.chars().take(80).collect::<String>()
        )),
    }
}

/// The paper's injection settings where the config has none.
fn injection_defaults() -> TaskConfig {
    TaskConfig::Injection {
        trials: 1,
        start_height_um: [150.0, 400.0],
        target_depth: 0.4,
        vmax_mm_per_s: 0.4,
        tolerance: 0.1,
        retract_mm_per_s: 0.2,
        volume_ml: 0.1,
        rate_ml_per_min: 1.0,
        insertion_timeout_s: 30.0,
    }
}

/// The retraction speed of `cfg` (mm/s): its injection's, else the paper's.
pub fn retract_mm_per_s(cfg: &ExperimentConfig) -> f64 {
    match &cfg.task {
        TaskConfig::Injection {
            retract_mm_per_s, ..
        } => *retract_mm_per_s,
        _ => 0.2,
    }
}

/// The experiment config a request runs (`None`: retract and stop are
/// the node's own). An injection of `seconds` pumps `rate x seconds`.
pub fn config_for(base: &ExperimentConfig, r: TaskRequest) -> Option<ExperimentConfig> {
    let mut cfg = base.clone();
    match r {
        TaskRequest::Hold => {
            cfg.task = match &base.task {
                t @ TaskConfig::HoldDistance { .. } => t.clone(),
                TaskConfig::Injection {
                    start_height_um, ..
                } => TaskConfig::HoldDistance {
                    start_height_um: *start_height_um,
                    warmup_s: 1.5,
                    engage: Default::default(),
                },
            };
        }
        TaskRequest::Insert { depth }
        | TaskRequest::Inject {
            depth: Some(depth), ..
        } => {
            let mut t = match &base.task {
                t @ TaskConfig::Injection { .. } => t.clone(),
                TaskConfig::HoldDistance { .. } => injection_defaults(),
            };
            if let TaskConfig::Injection {
                trials,
                target_depth,
                volume_ml,
                rate_ml_per_min,
                ..
            } = &mut t
            {
                *trials = 1;
                *target_depth = depth;
                if let TaskRequest::Inject { seconds, .. } = r {
                    *volume_ml = *rate_ml_per_min * seconds / 60.0;
                }
            }
            cfg.task = t;
        }
        TaskRequest::Inject { depth: None, .. } | TaskRequest::Retract | TaskRequest::Stop => {
            return None
        }
    }
    Some(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_parse_or_say_what_is_accepted() {
        assert_eq!(parse(" hold "), Ok(TaskRequest::Hold));
        assert_eq!(parse("insert 0.4"), Ok(TaskRequest::Insert { depth: 0.4 }));
        assert_eq!(
            parse("inject 0.4 6"),
            Ok(TaskRequest::Inject {
                depth: Some(0.4),
                seconds: 6.0
            })
        );
        assert_eq!(
            parse("inject 6"),
            Ok(TaskRequest::Inject {
                depth: None,
                seconds: 6.0
            })
        );
        for bad in [
            "",
            "fly",
            "insert",
            "insert 1.5",
            "insert nan",
            "inject 0.4 -1",
            "inject 0.4 6 7",
        ] {
            let e = parse(bad).unwrap_err();
            assert!(
                e.contains("expected") || e.contains("outside") || e.contains("number"),
                "{bad}: {e}"
            );
        }
    }

    #[test]
    fn an_injection_request_is_the_runner_s_injection() {
        let base = mocomp_experiment::presets::preset("paper-fig4a").unwrap();
        let c = config_for(
            &base,
            TaskRequest::Inject {
                depth: Some(0.3),
                seconds: 6.0,
            },
        )
        .unwrap();
        match c.task {
            TaskConfig::Injection {
                trials,
                target_depth,
                volume_ml,
                rate_ml_per_min,
                ..
            } => {
                assert_eq!((trials, target_depth), (1, 0.3));
                assert!((60.0 * volume_ml / rate_ml_per_min - 6.0).abs() < 1e-12);
            }
            t => panic!("{t:?}"),
        }
        c.validate().unwrap();
        let h = config_for(&c, TaskRequest::Hold).unwrap();
        assert!(matches!(h.task, TaskConfig::HoldDistance { .. }));
        assert!(config_for(&base, TaskRequest::Stop).is_none());
    }
}
