//! The plots of `mocomp sweep`: per axis, the figures of every experiment
//! against the axis's value.

use crate::sweep_header::{short, Header};
use anyhow::Result;
use mocomp_experiment::paper_fit::{self, Summary};
use mocomp_experiment::sweep::Design;
use mocomp_plot::{render_png, Panel, Series, BLUE, GREEN, GREY, ORANGE, RED};

/// One plot per axis: median over seeds of max |e|, |drift|, lag and gain
/// against the axis's value, a line per experiment. One-at-a-time sets
/// give the curve through the experiments' own value; other designs are
/// binned (medians of the sets in each of up to 6 bins).
pub(crate) fn axis_plot(h: &Header, ai: usize, cells: &[Vec<Option<Summary>>]) -> Result<Vec<u8>> {
    const COLORS: [[u8; 3]; 6] = [ORANGE, BLUE, GREEN, RED, GREY, [148, 103, 189]];
    let a = &h.axes[ai];
    let oat = h.design == Some(Design::OneAtATime);
    let metrics: [(&str, Figure); 4] = [
        ("max |e| (um), median of seeds", |s| s.max_median_um),
        ("|drift| (um)", |s| s.abs_drift_median_um),
        ("phase lag (s)", |s| s.lag_median_s),
        ("tracking gain", |s| s.gain_median),
    ];
    let mut panels = Vec::new();
    for (mi, (mname, f)) in metrics.iter().enumerate() {
        let mut series = Vec::new();
        for (ei, e) in h.experiments.iter().enumerate() {
            let mut pts: Vec<(f64, f64)> = Vec::new();
            for (pi, p) in h.points.iter().enumerate() {
                let Some(c) = &cells[pi][ei] else { continue };
                let x = if oat {
                    // This axis's sets, and the defaults at the own value.
                    match (p.settings.len(), p.get(&a.path)) {
                        (1, Some(v)) => Some(v),
                        (0, _) => h.base_values[ai],
                        _ => None,
                    }
                } else {
                    p.get(&a.path).or(h.base_values[ai])
                };
                if let Some(x) = x {
                    pts.push((x, f(c)));
                }
            }
            let pts = binned(pts);
            if pts.is_empty() {
                continue;
            }
            series.push(Series {
                label: short(e).to_string(),
                color: COLORS[ei % COLORS.len()],
                x: pts.iter().map(|p| p.0).collect(),
                y: pts.iter().map(|p| p.1).collect(),
                width: 2,
            });
        }
        panels.push(Panel {
            title: if mi == 0 {
                format!(
                    "{} - {} - {} seeds per set{}",
                    a.path,
                    h.controller
                        .as_deref()
                        .unwrap_or("each experiment's controller"),
                    h.seeds.len(),
                    if oat { "" } else { " (binned)" }
                )
            } else {
                String::new()
            },
            x_label: a.path.clone(),
            y_label: mname.to_string(),
            series,
        });
    }
    Ok(render_png(&panels, 1100, 1200)?)
}

/// Reads one figure of a summary.
type Figure = fn(&Summary) -> f64;

/// Medians of y per distinct x (at most 12), else per one of 6 equal bins.
fn binned(mut pts: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    pts.retain(|p| p.0.is_finite() && p.1.is_finite());
    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut xs: Vec<f64> = pts.iter().map(|p| p.0).collect();
    xs.dedup();
    let groups: Vec<(f64, Vec<f64>)> = if xs.len() <= 12 {
        xs.iter()
            .map(|&x| (x, pts.iter().filter(|p| p.0 == x).map(|p| p.1).collect()))
            .collect()
    } else {
        let (lo, hi) = (xs[0], xs[xs.len() - 1]);
        (0..6)
            .map(|b| {
                let (l, r) = (
                    lo + (hi - lo) * b as f64 / 6.0,
                    lo + (hi - lo) * (b + 1) as f64 / 6.0,
                );
                let ys = pts
                    .iter()
                    .filter(|p| p.0 >= l && (p.0 < r || (b == 5 && p.0 <= r)))
                    .map(|p| p.1)
                    .collect();
                (0.5 * (l + r), ys)
            })
            .collect()
    };
    groups
        .into_iter()
        .filter(|(_, ys)| !ys.is_empty())
        .map(|(x, ys)| (x, paper_fit::median(&ys)))
        .collect()
}
