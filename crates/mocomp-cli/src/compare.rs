//! `mocomp compare`: the same experiment, seeds and segmenter for several
//! controllers; a table of mean ± sd per metric, `compare.json` and an
//! overlay plot of the first seed.

use crate::batch::mean_sd;
use crate::{set_controller, CtrlArg};
use anyhow::{Context, Result};
use mocomp_experiment::{ExperimentConfig, Metrics, Phase, RunResult};
use mocomp_plot::{render_png, Panel, Series, BLUE, GREY, ORANGE, RED};
use serde_json::{json, Map, Value};
use std::path::Path;

/// The metrics compared, with how to read them.
/// Reads one figure of merit from a run's metrics.
type Field = fn(&Metrics) -> Option<f64>;

const FIELDS: [(&str, Field); 13] = [
    ("max_abs_error_um", |m| Some(m.max_abs_error_um)),
    ("rms_error_um", |m| Some(m.rms_error_um)),
    ("abs_drift_um", |m| Some(m.drift_um.abs())),
    ("phase_lag_s", |m| Some(m.phase_lag_s)),
    ("tracking_gain", |m| Some(m.tracking_gain)),
    ("scan_period_mean_s", |m| Some(m.scan_period_mean_s)),
    ("scans_without_ilm", |m| Some(m.scans_without_ilm as f64)),
    ("successes", |m| m.successes.map(|v| v as f64)),
    ("vitreous_injections", |m| {
        m.vitreous_injections.map(|v| v as f64)
    }),
    ("rpe_violations", |m| m.rpe_violations.map(|v| v as f64)),
    ("insertion_failures", |m| {
        m.insertion_failures.map(|v| v as f64)
    }),
    ("aborted_injections", |m| {
        m.aborted_injections.map(|v| v as f64)
    }),
    ("supervisor_interventions", |m| {
        m.supervisor_interventions.map(|v| v as f64)
    }),
];

/// Runs the command.
pub fn run(
    base: &ExperimentConfig,
    seeds: u64,
    controllers: &[CtrlArg],
    out: &Path,
    quiet: bool,
) -> Result<()> {
    let first_seed = base.seed;
    let mut cfgs = Vec::new();
    for &c in controllers {
        for s in 0..seeds {
            let mut cfg = base.clone();
            set_controller(&mut cfg, c);
            cfg.seed = first_seed + s;
            cfg.validate().map_err(crate::user)?;
            cfgs.push(cfg);
        }
    }
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create output folder {}", out.display()))?;
    let n = cfgs.len();
    let per_ctrl = seeds as usize;
    let (metrics, full, wall) = crate::batch::run_all(&cfgs, |i| i % per_ctrl == 0, quiet)?;
    let mut per: Vec<Vec<Metrics>> = vec![Vec::new(); controllers.len()];
    for (i, m) in metrics.into_iter().enumerate() {
        per[i / per_ctrl].push(m);
    }
    // The first seed's full results, per controller, for the overlay plot.
    let firsts: Vec<Option<RunResult>> = full.into_iter().step_by(per_ctrl).collect();
    let names: Vec<&str> = cfgs
        .iter()
        .step_by(seeds as usize)
        .map(|c| c.controller.kind_name())
        .collect();

    // Table.
    let mut table = format!(
        "{} — {} seeds ({}..={}), segmenter {}\n",
        base.name,
        seeds,
        first_seed,
        first_seed + seeds - 1,
        per.first()
            .and_then(|v| v.first())
            .map_or("?", |m| m.segmenter.as_str())
    );
    table.push_str(&format!("{:<26}", "metric"));
    for n in &names {
        table.push_str(&format!(" {:>24}", n));
    }
    table.push('\n');
    let mut json_ctrl = Map::new();
    let mut aggregates: Vec<Map<String, Value>> = vec![Map::new(); names.len()];
    for (fname, f) in FIELDS {
        let cols: Vec<Vec<f64>> = per
            .iter()
            .map(|ms| ms.iter().filter_map(f).collect())
            .collect();
        if cols.iter().all(|c| c.is_empty()) {
            continue;
        }
        table.push_str(&format!("{fname:<26}"));
        for (k, c) in cols.iter().enumerate() {
            if c.is_empty() {
                table.push_str(&format!(" {:>24}", "—"));
                continue;
            }
            let (m, s) = mean_sd(c);
            let digits = if fname.ends_with("_s") || fname == "tracking_gain" {
                3
            } else {
                2
            };
            table.push_str(&format!(" {:>24}", format!("{m:.digits$} ± {s:.digits$}")));
            aggregates[k].insert(fname.to_string(), json!({"mean": m, "sd": s, "min": c.iter().copied().fold(f64::INFINITY, f64::min), "max": c.iter().copied().fold(f64::NEG_INFINITY, f64::max)}));
        }
        table.push('\n');
    }
    let ratios = ratio_lines(&names, &per, &mut table);
    for (k, name) in names.iter().enumerate() {
        json_ctrl.insert(
            name.to_string(),
            json!({
                "per_seed": per[k],
                "aggregate": aggregates[k],
            }),
        );
    }
    let doc = json!({
        "experiment": base.name,
        "seeds": (first_seed..first_seed + seeds).collect::<Vec<u64>>(),
        "controllers": json_ctrl,
        "max_error_ratios": ratios,
    });
    let text = serde_json::to_string_pretty(&doc)? + "\n";
    std::fs::write(out.join("compare.json"), text).with_context(|| "cannot write compare.json")?;
    let png = overlay(base, first_seed, &names, &firsts)?;
    std::fs::write(out.join("compare.png"), png).with_context(|| "cannot write compare.png")?;
    print!("{table}");
    println!(
        "{n} runs in {wall:.0} s wall; wrote {0}/compare.json and {0}/compare.png",
        out.display()
    );
    Ok(())
}

/// Per-seed ratio of max errors against the first controller: a line of
/// `table` per other controller, and the JSON of them.
fn ratio_lines(names: &[&str], per: &[Vec<Metrics>], table: &mut String) -> Map<String, Value> {
    let mut ratios = Map::new();
    if names.len() > 1 {
        for k in 1..names.len() {
            let r: Vec<f64> = per[k]
                .iter()
                .zip(&per[0])
                .map(|(a, b)| a.max_abs_error_um / b.max_abs_error_um.max(1e-9))
                .collect();
            let worst = r.iter().copied().fold(0.0f64, f64::max);
            table.push_str(&format!(
                "max-error ratio {} / {} per seed: worst {:.3}, mean {:.3}\n",
                names[k],
                names[0],
                worst,
                mean_sd(&r).0
            ));
            ratios.insert(
                format!("{}_over_{}", names[k], names[0]),
                json!({"per_seed": r, "worst": worst}),
            );
        }
    }
    ratios
}

/// Needle tip of each controller over the retina, and their errors (first
/// seed, first trial).
fn overlay(
    base: &ExperimentConfig,
    seed: u64,
    names: &[&str],
    runs: &[Option<RunResult>],
) -> Result<Vec<u8>> {
    const COLORS: [[u8; 3]; 4] = [ORANGE, BLUE, RED, GREY];
    let mut top = Vec::new();
    let mut bottom = Vec::new();
    for (k, (name, r)) in names.iter().zip(runs).enumerate() {
        let Some(r) = r else { continue };
        let s: Vec<_> = r
            .samples
            .iter()
            .filter(|s| s.trial == 0 && s.phase != Phase::Warmup)
            .collect();
        let t: Vec<f64> = s.iter().map(|x| x.t_s).collect();
        if k == 0 {
            let r0 = s.first().map_or(0.0, |x| x.retina_z_um);
            top.push(Series {
                label: "retina under tip".into(),
                color: [44, 160, 44],
                x: t.clone(),
                y: s.iter().map(|x| x.retina_z_um - r0).collect(),
                width: 2,
            });
        }
        let n0 = s.first().map_or(0.0, |x| x.needle_tip_z_um);
        let color = COLORS[k % COLORS.len()];
        top.push(Series {
            label: format!("needle tip ({name})"),
            color,
            x: t.clone(),
            y: s.iter().map(|x| x.needle_tip_z_um - n0).collect(),
            width: 1,
        });
        bottom.push(Series {
            label: format!(
                "{name}: max |e| {:.1} um, RMS {:.1} um",
                r.metrics.max_abs_error_um, r.metrics.rms_error_um
            ),
            color,
            x: t,
            y: s.iter().map(|x| x.distance_error_um).collect(),
            width: 1,
        });
    }
    let panels = vec![
        Panel {
            title: format!("{} - seed {seed} - controllers compared", base.name),
            x_label: "time (s)".into(),
            y_label: "Z, zeroed at start (um, down is +)".into(),
            series: top,
        },
        Panel {
            title: "tip-to-ILM distance error".into(),
            x_label: "time (s)".into(),
            y_label: "error (um)".into(),
            series: bottom,
        },
    ];
    Ok(render_png(&panels, 1200, 800)?)
}
