//! `mocomp floor`: the physical floor of an experiment's motion
//! (`mocomp_experiment::floor`), beside what its controller achieves, and
//! over a sweep of the robot's acceleration limit.

use crate::{segmenters, set_controller, user, CtrlArg};
use anyhow::Result;
use clap::Args;
use mocomp_experiment::floor::{floor, RobotLimits};
use mocomp_experiment::{run_with, ExperimentConfig, Phase, TaskConfig};

/// Below this floor (um) the ratio achieved / floor is not printed.
const RATIO_FLOOR_MIN_UM: f64 = 0.5;

/// `mocomp floor` arguments.
#[derive(Args)]
pub(crate) struct FloorArgs {
    #[command(flatten)]
    pub exp: crate::Overrides,
    /// Controller whose run gives the motion and the achieved error
    /// (default: the config's).
    #[arg(long, value_enum)]
    pub controller: Option<CtrlArg>,
    /// Seeds, from `--seed` (or the config's) on.
    #[arg(long, default_value_t = 1)]
    pub seeds: u64,
    /// Acceleration limits to sweep, mm/s^2 (besides the twin's own).
    #[arg(long, value_delimiter = ',', default_value = "1,2,5,10,20,50")]
    pub accel: Vec<f64>,
}

/// Runs `mocomp floor`.
pub(crate) fn run(a: &FloorArgs) -> Result<()> {
    let mut cfg = a.exp.load()?;
    if let Some(c) = a.controller {
        set_controller(&mut cfg, c);
    }
    cfg.validate().map_err(user)?;
    if a.seeds == 0 || a.accel.iter().any(|x| !x.is_finite() || *x <= 0.0) {
        return Err(user(
            "--seeds must be >= 1 and every --accel value finite and > 0",
        ));
    }
    let robot = &cfg.twin.robot;
    let own = robot.accel_max_mm_per_s2;
    let speed = robot.speed_max_mm_per_s * 1000.0;
    println!(
        "{}: controller {}, robot speed {} mm/s, acceleration {} mm/s^2; floor = least max |error| with perfect foresight (um)",
        cfg.name,
        cfg.controller.kind_name(),
        robot.speed_max_mm_per_s,
        own
    );
    print!(
        "{:>6} {:>10} {:>10} {:>10} {:>8}",
        "seed", "max", "RMS", "floor", "ratio"
    );
    for x in &a.accel {
        print!(" {:>9}", format!("@{x}"));
    }
    println!(" {:>10}", "still");
    for s in 0..a.seeds {
        let mut c = cfg.clone();
        c.seed = cfg.seed + s;
        let out = run_with(&c, segmenters(), &mut |_| {})?;
        let goal = goal_um(&c, &out.samples);
        let dt = c.output.sample_period_s;
        let at = |accel: f64| {
            floor(
                &goal,
                dt,
                RobotLimits {
                    speed_max_um_per_s: speed,
                    accel_max_um_per_s2: accel * 1000.0,
                },
            )
        };
        let Some(f) = at(own) else {
            return Err(user(format!(
                "seed {}: the run has fewer than two samples to hold",
                c.seed
            )));
        };
        let m = &out.metrics;
        // A ratio to a floor of nearly nothing says nothing.
        let ratio = if f.max_error_um >= RATIO_FLOOR_MIN_UM {
            format!("{:.2}", m.max_abs_error_um / f.max_error_um)
        } else {
            "-".to_string()
        };
        print!(
            "{:>6} {:>10.2} {:>10.2} {:>10.2} {:>8}",
            c.seed, m.max_abs_error_um, m.rms_error_um, f.max_error_um, ratio
        );
        for x in &a.accel {
            print!(" {:>9.2}", at(*x).map_or(f64::NAN, |f| f.max_error_um));
        }
        println!(" {:>10.2}", f.still_max_error_um);
    }
    Ok(())
}

/// The tip's goal over the measured window of the first trial: the retina
/// under the tip in the hold (or injection) phase; the floor does not
/// depend on the distance held, only on how the goal moves.
fn goal_um(cfg: &ExperimentConfig, samples: &[mocomp_experiment::Sample]) -> Vec<f64> {
    let phase = match cfg.task {
        TaskConfig::HoldDistance { .. } => Phase::Hold,
        TaskConfig::Injection { .. } => Phase::Inject,
    };
    samples
        .iter()
        .filter(|s| s.trial == 0 && s.phase == phase)
        .map(|s| s.retina_z_um)
        .collect()
}
