//! `mocomp`: the command-line front end (a thin adapter: parsing arguments,
//! reading and writing files, progress bars).

mod batch;
mod compare;
mod credibility;
mod figures;
mod segment;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use mocomp_experiment::{
    output, presets, ControllerConfig, ExperimentConfig, ExperimentError, SegmenterConfig,
};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

#[derive(Parser)]
#[command(
    name = "mocomp",
    version,
    about = "OCT-guided motion compensation for robotic subretinal injection: digital twin, pipeline, controllers"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
enum SegArg {
    Classical,
    Oracle,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub(crate) enum CtrlArg {
    Paper,
    Predictive,
}

/// The experiment and the settings `run` and `compare` may override.
#[derive(Args)]
struct Overrides {
    /// A preset name (see `mocomp presets`) or a TOML config file.
    experiment: String,
    /// Master seed, or first seed of a comparison (overrides the config).
    #[arg(long)]
    seed: Option<u64>,
    /// Segmenter (overrides the config).
    #[arg(long, value_enum)]
    segmenter: Option<SegArg>,
    /// Wrong-scan rate of the oracle segmenter.
    #[arg(long)]
    error_rate: Option<f64>,
    /// Simulated duration of a hold-distance run (s).
    #[arg(long)]
    duration: Option<f64>,
}

impl Overrides {
    /// Loads the experiment and applies the overrides (not yet validated).
    fn load(&self) -> Result<ExperimentConfig> {
        let mut cfg = load_experiment(&self.experiment)?;
        if let Some(s) = self.seed {
            cfg.seed = s;
        }
        if let Some(d) = self.duration {
            cfg.duration_s = d;
        }
        apply_segmenter(&mut cfg, self.segmenter, self.error_rate)?;
        Ok(cfg)
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// List the built-in experiments.
    Presets,
    /// Run a closed-loop experiment on the digital twin.
    Run {
        #[command(flatten)]
        exp: Overrides,
        /// Controller (overrides the config).
        #[arg(long, value_enum)]
        controller: Option<CtrlArg>,
        /// Output folder.
        #[arg(long, default_value = "out/run")]
        out: PathBuf,
        /// Print the resolved configuration as TOML and exit.
        #[arg(long)]
        print_config: bool,
        /// Hide the progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Segment grey B-scan images (PNG, JPEG, TIFF) and write overlays and
    /// per-A-scan surface rows.
    Segment {
        /// Image files or folders.
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
        /// Segmenter (only the classical one reads real images).
        #[arg(long, value_enum, default_value = "classical")]
        segmenter: SegArg,
        /// Accept any image size (default: the scan geometry, 1000 x 1024).
        #[arg(long)]
        any_size: bool,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
    },
    /// Run several controllers on the same experiment, seeds and segmenter,
    /// and compare their metrics.
    Compare {
        #[command(flatten)]
        exp: Overrides,
        /// Number of seeds (from the config's seed, or --seed, upwards).
        #[arg(long, default_value_t = 5)]
        seeds: u64,
        /// Controllers, comma-separated.
        #[arg(
            long,
            value_enum,
            value_delimiter = ',',
            default_value = "paper,predictive"
        )]
        controllers: Vec<CtrlArg>,
        /// Number of injections (injection experiments).
        #[arg(long)]
        trials: Option<usize>,
        /// Output folder.
        #[arg(long, default_value = "out/compare")]
        out: PathBuf,
        /// Hide the progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Reproduce the paper's outcomes with the paper's controller over many
    /// seeds and write the credibility table (docs/credibility.md).
    Credibility {
        /// Seeds per experiment.
        #[arg(long, default_value_t = 20)]
        seeds: u64,
        /// Segmenter.
        #[arg(long, value_enum, default_value = "classical")]
        segmenter: SegArg,
        /// Markdown file to write.
        #[arg(long, default_value = "docs/credibility.md")]
        out: PathBuf,
    },
}

/// An error the user can fix (bad input): exit code 2.
#[derive(Debug)]
struct UserError(String);
impl std::fmt::Display for UserError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}
impl std::error::Error for UserError {}

fn user<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow::Error::new(UserError(e.to_string()))
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match dispatch(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<UserError>().is_some() {
                ExitCode::from(2)
            } else {
                ExitCode::from(1)
            }
        }
    }
}

fn dispatch(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Presets => {
            for (name, _) in presets::PRESETS {
                let c = presets::preset(name).map_err(user)?;
                println!("{name:<17} {}", c.description);
            }
            Ok(())
        }
        Cmd::Run {
            exp,
            controller,
            out,
            print_config,
            quiet,
        } => {
            let mut cfg = exp.load()?;
            if let Some(c) = controller {
                set_controller(&mut cfg, c);
            }
            cfg.validate().map_err(user)?;
            if print_config {
                print!("{}", cfg.to_toml());
                return Ok(());
            }
            run_and_write(&cfg, &out, quiet)
        }
        Cmd::Compare {
            exp,
            seeds,
            controllers,
            trials,
            out,
            quiet,
        } => {
            if seeds == 0 || controllers.is_empty() {
                return Err(user(
                    "--seeds must be at least 1 and --controllers must name one",
                ));
            }
            let mut cfg = exp.load()?;
            if let Some(n) = trials {
                match &mut cfg.task {
                    mocomp_experiment::TaskConfig::Injection { trials, .. } => *trials = n,
                    _ => return Err(user("--trials applies to injection experiments only")),
                }
            }
            cfg.validate().map_err(user)?;
            compare::run(&cfg, seeds, &controllers, &out, quiet)
        }
        Cmd::Segment {
            inputs,
            segmenter,
            any_size,
            out,
        } => {
            if segmenter != SegArg::Classical {
                return Err(user("only the classical segmenter reads real images (the oracle needs the twin's ground truth)"));
            }
            segment::run(&inputs, any_size, &out)
        }
        Cmd::Credibility {
            seeds,
            segmenter,
            out,
        } => {
            if seeds == 0 {
                return Err(user("--seeds must be at least 1"));
            }
            let seg = match segmenter {
                SegArg::Classical => SegmenterConfig::Classical,
                SegArg::Oracle => SegmenterConfig::Oracle { error_rate: 0.0 },
            };
            credibility::run(seeds, seg, &out)
        }
    }
}

/// Applies `--segmenter` and `--error-rate`.
fn apply_segmenter(
    cfg: &mut ExperimentConfig,
    segmenter: Option<SegArg>,
    error_rate: Option<f64>,
) -> Result<()> {
    match (segmenter, error_rate) {
        (Some(SegArg::Classical), None) => cfg.segmenter = SegmenterConfig::Classical,
        (Some(SegArg::Classical), Some(_)) => {
            return Err(user("--error-rate applies to the oracle segmenter only"))
        }
        (Some(SegArg::Oracle), r) => {
            cfg.segmenter = SegmenterConfig::Oracle {
                error_rate: r.unwrap_or(0.0),
            }
        }
        (None, Some(r)) => match &mut cfg.segmenter {
            SegmenterConfig::Oracle { error_rate } => *error_rate = r,
            _ => return Err(user("--error-rate applies to the oracle segmenter only")),
        },
        (None, None) => {}
    }
    Ok(())
}

/// Selects a controller, keeping the config's own settings when it already
/// uses that kind.
pub(crate) fn set_controller(cfg: &mut ExperimentConfig, c: CtrlArg) {
    match c {
        CtrlArg::Paper if !matches!(cfg.controller, ControllerConfig::Paper { .. }) => {
            cfg.controller = ControllerConfig::default();
        }
        CtrlArg::Predictive if !matches!(cfg.controller, ControllerConfig::Predictive(_)) => {
            cfg.controller = ControllerConfig::Predictive(Default::default());
        }
        _ => {}
    }
}

/// A preset by name, or a TOML file by path.
pub(crate) fn load_experiment(arg: &str) -> Result<ExperimentConfig> {
    let p = Path::new(arg);
    if arg.ends_with(".toml") || p.is_file() {
        let text = std::fs::read_to_string(p)
            .map_err(|e| user(format!("cannot read config `{arg}`: {e}")))?;
        ExperimentConfig::from_toml(&text).map_err(|e| user(format!("{arg}: {e}")))
    } else {
        presets::preset(arg).map_err(|e| match e {
            ExperimentError::UnknownPreset(_) => {
                user(format!("{e}; or give a path to a .toml config"))
            }
            other => user(other),
        })
    }
}

fn progress_bar(quiet: bool, msg: &str) -> indicatif::ProgressBar {
    if quiet {
        return indicatif::ProgressBar::hidden();
    }
    let pb = indicatif::ProgressBar::new(1000);
    pb.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg} [{bar:40}] {percent:>3}% {elapsed_precise} (eta {eta})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    pb.set_message(msg.to_string());
    pb
}

fn run_and_write(cfg: &ExperimentConfig, out: &Path, quiet: bool) -> Result<()> {
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create output folder {}", out.display()))?;
    let pb = progress_bar(quiet, &format!("{} seed {}", cfg.name, cfg.seed));
    let t0 = Instant::now();
    let res = mocomp_experiment::run(cfg, &mut |f| pb.set_position((f * 1000.0) as u64)).map_err(
        |e| match e {
            ExperimentError::Runtime(_) => anyhow::Error::new(e),
            other => user(other),
        },
    )?;
    pb.finish_and_clear();
    let wall = t0.elapsed().as_secs_f64();
    let write = |name: &str, data: &[u8]| -> Result<()> {
        let p = out.join(name);
        std::fs::write(&p, data).with_context(|| format!("cannot write {}", p.display()))
    };
    write("timeseries.csv", output::timeseries_csv(&res).as_bytes())?;
    write("scans.csv", output::scans_csv(&res).as_bytes())?;
    write("metrics.json", output::metrics_json(&res).as_bytes())?;
    write("config.toml", cfg.to_toml().as_bytes())?;
    if !res.trials.is_empty() {
        write("trials.csv", output::trials_csv(&res).as_bytes())?;
    }
    if res.supervisor_counts.is_some() {
        write("supervisor.csv", output::interventions_csv(&res).as_bytes())?;
    }
    write("plot.png", &figures::fig4(cfg, &res)?)?;
    let m = &res.metrics;
    println!(
        "{} (seed {}, controller {}, segmenter {})",
        m.preset, m.seed, m.controller, m.segmenter
    );
    println!(
        "  distance error: max |e| {:.1} um, RMS {:.1} um, drift {:+.1} um; phase lag {:.3} s; tracking gain {:.2}",
        m.max_abs_error_um, m.rms_error_um, m.drift_um, m.phase_lag_s, m.tracking_gain
    );
    println!(
        "  scans: {} (period mean {:.3} s, p95 {:.3} s, max {:.3} s; {} without ILM)",
        m.scans,
        m.scan_period_mean_s,
        m.scan_period_p95_s,
        m.scan_period_max_s,
        m.scans_without_ilm
    );
    if let (Some(n), Some(s), Some(v), Some(r)) = (
        m.injections,
        m.successes,
        m.vitreous_injections,
        m.rpe_violations,
    ) {
        println!("  injections: {s}/{n} successful, {v} into the vitreous, {r} RPE violations");
    }
    println!(
        "  simulated {:.1} s in {:.2} s wall: {:.1}x real time",
        m.simulated_s,
        wall,
        m.simulated_s / wall.max(1e-9)
    );
    println!(
        "  wrote {}/{{timeseries.csv, scans.csv, metrics.json, plot.png, config.toml}}",
        out.display()
    );
    Ok(())
}
