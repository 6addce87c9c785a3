//! Whether a twin reproduces the paper: the criterion a parameter set must
//! meet, fixed before any search, and per-experiment summaries over seeds.
//!
//! The paper reports one run per figure, so each check asks that the
//! *median* seed reproduce it (a typical run, not a lucky one). Numbers the
//! paper prints get a band of +-25 % (one-sided where the text says "over");
//! statements ("performs better", "falls short") become inequalities. The
//! quotes are from `../shared/paper/` (abstract, Results, Discussion).

use crate::Metrics;
use serde::{Deserialize, Serialize};

/// The paper experiments the criterion needs, recognised by the end of a
/// config's name (`paper-fig4a`, `paper-calibrated-fig4a`, ...).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Role {
    Fig4a,
    Fig4b,
    Fig4c,
    Fig4d,
    Injection,
}

impl Role {
    pub const ALL: [Role; 5] = [
        Role::Fig4a,
        Role::Fig4b,
        Role::Fig4c,
        Role::Fig4d,
        Role::Injection,
    ];
    /// The role of an experiment named `name`, if it is a paper experiment.
    pub fn of(name: &str) -> Option<Role> {
        let tail = name.rsplit('-').next()?;
        Some(match tail {
            "fig4a" => Role::Fig4a,
            "fig4b" => Role::Fig4b,
            "fig4c" => Role::Fig4c,
            "fig4d" => Role::Fig4d,
            "injection" => Role::Injection,
            _ => return None,
        })
    }
    /// Stage amplitude of the hold runs (um).
    fn amplitude_um(self) -> f64 {
        match self {
            Role::Fig4a => 100.0,
            Role::Fig4b => 50.0,
            _ => 25.0,
        }
    }
}

/// One experiment's figures over its seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub seeds: usize,
    pub max_median_um: f64,
    pub max_worst_um: f64,
    pub rms_median_um: f64,
    pub rms_worst_um: f64,
    pub max_mean_um: f64,
    pub rms_mean_um: f64,
    pub abs_drift_median_um: f64,
    pub lag_median_s: f64,
    pub gain_median: f64,
    /// Injection experiments: mean successes per run, injections per run,
    /// mean injections into the vitreous per run.
    pub successes_mean: Option<f64>,
    pub injections: Option<usize>,
    pub vitreous_mean: Option<f64>,
}

/// Median, NaNs left out (NaN when nothing is left).
pub fn median(v: &[f64]) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| !x.is_nan()).collect();
    s.sort_by(f64::total_cmp);
    mocomp_core::percentile_sorted(&s, 50.0).unwrap_or(f64::NAN)
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

fn worst(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::NAN, f64::max)
}

impl Summary {
    /// The summary of runs of one experiment (one per seed).
    pub fn of(runs: &[Metrics]) -> Self {
        let col = |f: fn(&Metrics) -> f64| runs.iter().map(f).collect::<Vec<f64>>();
        let max = col(|m| m.max_abs_error_um);
        let rms = col(|m| m.rms_error_um);
        let mean_of = |f: fn(&Metrics) -> Option<usize>| -> Option<f64> {
            let v: Vec<f64> = runs.iter().filter_map(|m| f(m).map(|x| x as f64)).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        Summary {
            seeds: runs.len(),
            max_median_um: median(&max),
            max_worst_um: worst(&max),
            rms_median_um: median(&rms),
            rms_worst_um: worst(&rms),
            max_mean_um: mean(&max),
            rms_mean_um: mean(&rms),
            abs_drift_median_um: median(&col(|m| m.drift_um.abs())),
            lag_median_s: median(&col(|m| m.phase_lag_s)),
            gain_median: median(&col(|m| m.tracking_gain)),
            successes_mean: mean_of(|m| m.successes),
            injections: runs.iter().find_map(|m| m.injections),
            vitreous_mean: mean_of(|m| m.vitreous_injections),
        }
    }
}

/// One observation of the paper and whether a twin reproduces it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Check {
    /// Short name (a column of the region table).
    pub name: String,
    /// What the paper says, and the band it is given here.
    pub paper: String,
    /// The twin's figure.
    pub twin: f64,
    pub pass: bool,
}

/// The paper's hold-run figures: (role, max |e| band low, high, quote).
const MAX_BANDS: [(Role, f64, f64, &str); 3] = [
    (
        Role::Fig4a,
        150.0,
        250.0,
        "~200 um deviation at 100 um (Results), +-25 %",
    ),
    (
        Role::Fig4c,
        60.0,
        f64::INFINITY,
        "over 80 um at 25 um (abstract), -25 %",
    ),
    (
        Role::Fig4d,
        60.0,
        100.0,
        "max vertical shift 80 um at 1.5x (Results), +-25 %",
    ),
];
/// Phase lag band (s): "slightly delayed" corrections, "about one scan"
/// or more of the ~0.11 s update period, visibly short of a breathing
/// half-period.
const LAG_BAND_S: [f64; 2] = [0.1, 0.5];
/// Drift "in every run": median |drift| at least this share of the stage
/// amplitude.
const DRIFT_SHARE: f64 = 0.25;
/// "Our robot can match" the 100 and 50 um motions: gain at least this.
const GAIN_MATCHES: f64 = 0.7;
/// The 1.0x 25 um run "does not have a similar amplitude": gain at most.
const GAIN_SHORT: f64 = 0.8;
/// "Four of seven" injections succeeded: the mean over seeds within this
/// band (about one binomial SD around 4).
const SUCCESS_BAND: [f64; 2] = [2.5, 5.5];

/// The name of the injections' check (the one the twin's geometric
/// success criterion may not be able to meet: the paper judged blebs).
pub const INJECTION_CHECK: &str = "injection_successes";

/// The criterion's checks for summaries of the paper experiments, in a
/// fixed order (`None` unless the four hold runs are present; the
/// injections' check only when the injections are).
pub fn checks(by_role: &[(Role, Summary)]) -> Option<Vec<Check>> {
    let get = |r: Role| by_role.iter().find(|(k, _)| *k == r).map(|(_, s)| s);
    let (a, b, c, d, inj) = (
        get(Role::Fig4a)?,
        get(Role::Fig4b)?,
        get(Role::Fig4c)?,
        get(Role::Fig4d)?,
        get(Role::Injection),
    );
    let mut out = Vec::new();
    let mut push = |name: String, paper: String, twin: f64, pass: bool| {
        out.push(Check {
            name,
            paper,
            twin,
            pass,
        })
    };
    for (role, lo, hi, quote) in MAX_BANDS {
        let s = get(role)?;
        let band = if hi.is_finite() {
            format!("{lo:.0}..{hi:.0} um")
        } else {
            format!(">= {lo:.0} um")
        };
        push(
            format!("{}_max", role_name(role)),
            format!("{quote}: {band}"),
            s.max_median_um,
            s.max_median_um >= lo && s.max_median_um <= hi,
        );
    }
    push(
        "fig4b_better".into(),
        "50 um \"performs better\" than 100 um: max(b) < max(a)".into(),
        b.max_median_um - a.max_median_um,
        b.max_median_um < a.max_median_um,
    );
    for (role, s) in [
        (Role::Fig4a, a),
        (Role::Fig4b, b),
        (Role::Fig4c, c),
        (Role::Fig4d, d),
    ] {
        let min = DRIFT_SHARE * role.amplitude_um();
        push(
            format!("{}_drift", role_name(role)),
            format!("\"gradual vertical drift\" (Discussion): |drift| >= {min:.1} um"),
            s.abs_drift_median_um,
            s.abs_drift_median_um >= min,
        );
        push(
            format!("{}_lag", role_name(role)),
            format!(
                "phase lag, corrections \"slightly delayed\": {}..{} s",
                LAG_BAND_S[0], LAG_BAND_S[1]
            ),
            s.lag_median_s,
            (LAG_BAND_S[0]..=LAG_BAND_S[1]).contains(&s.lag_median_s),
        );
    }
    for (role, s) in [(Role::Fig4a, a), (Role::Fig4b, b)] {
        push(
            format!("{}_gain", role_name(role)),
            format!("\"our robot can match their movement\": gain >= {GAIN_MATCHES}"),
            s.gain_median,
            s.gain_median >= GAIN_MATCHES,
        );
    }
    push(
        "fig4c_gain".into(),
        format!("0.2 mm/s (1.0x) \"does not have a similar amplitude\": gain <= {GAIN_SHORT}"),
        c.gain_median,
        c.gain_median <= GAIN_SHORT,
    );
    push(
        "fig4d_gain".into(),
        "1.5x \"can better match the amplitude\": gain(d) > gain(c)".into(),
        d.gain_median - c.gain_median,
        d.gain_median > c.gain_median,
    );
    let Some(inj) = inj else {
        return Some(out);
    };
    let succ = inj.successes_mean.unwrap_or(f64::NAN);
    push(
        INJECTION_CHECK.into(),
        format!(
            "four of seven injections succeeded: mean {}..{} of {}",
            SUCCESS_BAND[0],
            SUCCESS_BAND[1],
            inj.injections.unwrap_or(7)
        ),
        succ,
        (SUCCESS_BAND[0]..=SUCCESS_BAND[1]).contains(&succ),
    );
    Some(out)
}

/// The predictive controller's targets (RMS, max |e|, um; mean over
/// seeds), by the end of the experiment's name: the hold presets' targets
/// the predictive design was accepted against (docs/control.md).
pub const PREDICTIVE_TARGETS: [(&str, f64, f64); 6] = [
    ("fig4a", 5.0, 15.0),
    ("fig4b", 4.0, 12.0),
    ("fig4c", 3.0, 10.0),
    ("fig4d", 3.0, 10.0),
    ("physio-supine", 6.0, 20.0),
    ("physio-seated", 12.0, 35.0),
];

/// The predictive target (RMS, max) of an experiment, if it has one.
pub fn predictive_target(name: &str) -> Option<(f64, f64)> {
    PREDICTIVE_TARGETS
        .iter()
        .find(|(tail, _, _)| name.ends_with(tail))
        .map(|&(_, rms, max)| (rms, max))
}

/// `fig4a`, ... (the name of a role in tables).
pub fn role_name(r: Role) -> &'static str {
    match r {
        Role::Fig4a => "fig4a",
        Role::Fig4b => "fig4b",
        Role::Fig4c => "fig4c",
        Role::Fig4d => "fig4d",
        Role::Injection => "injection",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(max: f64, drift: f64, lag: f64, gain: f64) -> Summary {
        Summary {
            seeds: 3,
            max_median_um: max,
            max_worst_um: max,
            rms_median_um: max / 2.0,
            rms_worst_um: max / 2.0,
            max_mean_um: max,
            rms_mean_um: max / 2.0,
            abs_drift_median_um: drift,
            lag_median_s: lag,
            gain_median: gain,
            successes_mean: None,
            injections: None,
            vitreous_mean: None,
        }
    }

    #[test]
    fn roles_come_from_the_end_of_the_name() {
        assert_eq!(Role::of("paper-fig4a"), Some(Role::Fig4a));
        assert_eq!(Role::of("paper-calibrated-fig4d"), Some(Role::Fig4d));
        assert_eq!(Role::of("paper-injection"), Some(Role::Injection));
        assert_eq!(Role::of("physio-seated"), None);
    }

    #[test]
    fn a_twin_like_the_paper_passes_and_todays_defaults_do_not() {
        let mut inj = summary(100.0, 0.0, 0.0, 0.0);
        inj.successes_mean = Some(4.0);
        inj.injections = Some(7);
        let paper_like = vec![
            (Role::Fig4a, summary(200.0, 60.0, 0.2, 0.9)),
            (Role::Fig4b, summary(120.0, 30.0, 0.2, 0.9)),
            (Role::Fig4c, summary(85.0, 30.0, 0.2, 0.5)),
            (Role::Fig4d, summary(80.0, 30.0, 0.2, 0.9)),
            (Role::Injection, inj.clone()),
        ];
        let c = checks(&paper_like).unwrap();
        assert!(c.iter().all(|k| k.pass), "{c:?}");
        // The sourced defaults' medians (docs/credibility.md, 20 seeds).
        let mut inj7 = inj;
        inj7.successes_mean = Some(6.95);
        let defaults = vec![
            (Role::Fig4a, summary(86.0, 36.0, 0.214, 0.77)),
            (Role::Fig4b, summary(47.9, 20.3, 0.222, 0.70)),
            (Role::Fig4c, summary(31.7, 11.4, 0.23, 0.51)),
            (Role::Fig4d, summary(29.9, 14.8, 0.227, 0.81)),
            (Role::Injection, inj7),
        ];
        let c = checks(&defaults).unwrap();
        let failed: Vec<&str> = c
            .iter()
            .filter(|k| !k.pass)
            .map(|k| k.name.as_str())
            .collect();
        assert_eq!(
            failed,
            ["fig4a_max", "fig4c_max", "fig4d_max", "injection_successes"]
        );
        // Without the injections, the hold-run checks alone.
        let hold = checks(&defaults[..4]).unwrap();
        assert_eq!(hold.len(), c.len() - 1);
        assert!(checks(&defaults[..3]).is_none());
    }
}
