//! Figures of a run.

use anyhow::Result;
use mocomp_experiment::{ExperimentConfig, Phase, RunResult, TaskConfig};
use mocomp_plot::{render_png, Panel, Series, BLUE, GREEN, ORANGE, RED};

/// The paper's Fig. 4 view: needle tip and stage Z over time, both zeroed at
/// their starting positions, plus the tip-to-ILM distance error. Injection
/// runs show their first trial.
pub fn fig4(cfg: &ExperimentConfig, res: &RunResult) -> Result<Vec<u8>> {
    let s: Vec<_> = res
        .samples
        .iter()
        .filter(|s| s.trial == 0 && s.phase != Phase::Warmup)
        .collect();
    let t: Vec<f64> = s.iter().map(|x| x.t_s).collect();
    let (n0, s0) = s
        .first()
        .map_or((0.0, 0.0), |x| (x.needle_tip_z_um, x.stage_z_um));
    let m = &res.metrics;
    let mut top = vec![
        Series {
            label: "needle tip".into(),
            color: BLUE,
            x: t.clone(),
            y: s.iter().map(|x| x.needle_tip_z_um - n0).collect(),
            width: 2,
        },
        Series {
            label: "linear stage".into(),
            color: ORANGE,
            x: t.clone(),
            y: s.iter().map(|x| x.stage_z_um - s0).collect(),
            width: 2,
        },
    ];
    let injection = matches!(cfg.task, TaskConfig::Injection { .. });
    if injection {
        let r0 = s.first().map_or(0.0, |x| x.retina_z_um);
        top.push(Series {
            label: "retina under tip".into(),
            color: GREEN,
            x: t.clone(),
            y: s.iter().map(|x| x.retina_z_um - r0).collect(),
            width: 1,
        });
    }
    let err = Series {
        label: "distance error".into(),
        color: RED,
        x: t.clone(),
        y: s.iter().map(|x| x.distance_error_um).collect(),
        width: 1,
    };
    let panels = vec![
        Panel {
            title: format!(
                "{} - seed {} - {} controller, {} segmenter",
                cfg.name, cfg.seed, m.controller, m.segmenter
            ),
            x_label: "time (s)".into(),
            y_label: "Z position, zeroed at start (um, depth: down is +)".into(),
            series: top,
        },
        Panel {
            title: format!(
                "max |e| {:.1} um, RMS {:.1} um, drift {:+.1} um, lag {:.3} s",
                m.max_abs_error_um, m.rms_error_um, m.drift_um, m.phase_lag_s
            ),
            x_label: "time (s)".into(),
            y_label: if injection {
                "tip-to-ILM distance error from injection start (um)".into()
            } else {
                "tip-to-ILM distance error (um)".into()
            },
            series: vec![err],
        },
    ];
    Ok(render_png(&panels, 1200, 800)?)
}
