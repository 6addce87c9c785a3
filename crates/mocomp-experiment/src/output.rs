//! Text outputs of a run. Numbers are printed with fixed precision so the
//! same run always gives byte-identical files.

use crate::runner::RunResult;
use std::fmt::Write;

fn opt(v: Option<f64>, prec: usize) -> String {
    v.filter(|x| x.is_finite())
        .map_or(String::new(), |x| format!("{x:.prec$}"))
}

/// `timeseries.csv`: one row per sample period. Z is depth (downward
/// positive); `stage_z_um` and `needle_tip_z_um` are absolute (zero them at
/// the first row for the paper's Fig. 4 view, as `plot.png` does).
pub fn timeseries_csv(r: &RunResult) -> String {
    let mut s = String::with_capacity(r.samples.len() * 120);
    s.push_str("trial,t_s,phase,stage_z_um,retina_z_um,needle_tip_z_um,distance_um,distance_error_um,relative_depth,command_mm_per_s,scan_seq,ilm_measured_um\n");
    for x in &r.samples {
        let _ = writeln!(
            s,
            "{},{:.3},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.4},{:.4},{},{}",
            x.trial,
            x.t_s,
            x.phase.as_str(),
            x.stage_z_um,
            x.retina_z_um,
            x.needle_tip_z_um,
            x.distance_um,
            x.distance_error_um,
            x.relative_depth,
            x.command_mm_per_s,
            x.scan_seq.map_or(String::new(), |v| v.to_string()),
            opt(x.ilm_measured_um, 3),
        );
    }
    s
}

/// `scans.csv`: one row per processed B5-scan (the scan events).
pub fn scans_csv(r: &RunResult) -> String {
    let mut s = String::with_capacity(r.scans.len() * 160);
    s.push_str("trial,seq,phase,t_start_s,t_end_s,t_processed_s,ilm_median_um,ilm_points,ilm_coverage,rpe_coverage,needle_points,tip_x_um,tip_z_um,relative_depth,command_vx_mm_per_s,command_vz_mm_per_s\n");
    for e in &r.scans {
        let m = &e.m;
        let _ = writeln!(
            s,
            "{},{},{},{:.4},{:.4},{:.4},{},{},{:.4},{:.4},{},{},{},{},{:.4},{:.4}",
            e.trial,
            m.seq,
            e.phase.as_str(),
            e.t_start_s,
            e.t_end_s,
            e.t_processed_s,
            opt(m.ilm_median_um, 3),
            m.ilm_points,
            m.ilm_coverage,
            m.rpe_coverage,
            m.needle_points,
            opt(m.tip.map(|t| t.x_um), 2),
            opt(m.tip.map(|t| t.z_um), 2),
            opt(m.relative_depth, 4),
            e.command.vx_mm_per_s,
            e.command.vz_mm_per_s,
        );
    }
    s
}

/// `trials.csv`: one row per injection.
pub fn trials_csv(r: &RunResult) -> String {
    let mut s = String::from("trial,inserted,insertion_time_s,success,vitreous,rpe_violation,min_relative_depth,max_relative_depth,aborted\n");
    for t in &r.trials {
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{},{}",
            t.trial,
            t.inserted,
            opt(Some(t.insertion_time_s), 3),
            t.success,
            t.vitreous,
            t.rpe_violation,
            opt(Some(t.min_relative_depth), 4),
            opt(Some(t.max_relative_depth), 4),
            t.aborted,
        );
    }
    s
}

/// `metrics.json`.
pub fn metrics_json(r: &RunResult) -> String {
    let mut s = serde_json::to_string_pretty(&r.metrics)
        .unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
    s.push('\n');
    s
}

/// `supervisor.csv`: one row per intervention (when a rule became active).
pub fn interventions_csv(r: &RunResult) -> String {
    let mut s = String::from("trial,t_s,reason\n");
    for i in &r.interventions {
        let _ = writeln!(s, "{},{:.3},{}", i.trial, i.t_s, i.reason);
    }
    s
}
