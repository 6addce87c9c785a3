//! `mocomp`: the command-line front end (a thin adapter: parsing arguments,
//! reading and writing files, progress bars).

mod batch;
mod compare;
mod credibility;
#[cfg(feature = "unet")]
mod dataset;
mod eval;
mod figures;
mod floor_cmd;
mod load;
mod replay;
mod report;
mod ros_args;
mod segment;
mod settings;
mod sweep;
mod sweep_header;
mod sweep_plot;
#[cfg(feature = "unet")]
mod train;
mod unet;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use mocomp_experiment::{output, presets, ExperimentConfig, SegmenterConfig};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

pub(crate) use settings::{
    apply_segmenter, load_experiment, segmenter_config, segmenters, set_controller, BscansArg,
};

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
pub(crate) enum SegArg {
    Classical,
    Oracle,
    Unet,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub(crate) enum UnetModeArg {
    Realtime,
    Full,
    Band,
}

/// Segmenter choice shared by every command that segments.
#[derive(Args, Clone, Debug)]
pub(crate) struct SegOpts {
    /// Segmenter (overrides the config).
    #[arg(long, value_enum)]
    pub segmenter: Option<SegArg>,
    /// Wrong-scan rate of the oracle segmenter.
    #[arg(long)]
    pub error_rate: Option<f64>,
    /// UNet weights (safetensors or MONAI .pth; default: the shipped model).
    #[arg(long)]
    pub model: Option<String>,
    /// UNet architecture (table1, authors; default: from the model card).
    #[arg(long)]
    pub arch: Option<String>,
    /// UNet input: real-time band (every 16th A-scan), the full B-scan, or
    /// the band at full lateral resolution.
    #[arg(long, value_enum)]
    pub unet_mode: Option<UnetModeArg>,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub(crate) enum CtrlArg {
    Paper,
    Predictive,
}

/// The experiment and the settings `run` and `compare` may override.
#[derive(Args)]
pub(crate) struct Overrides {
    /// A preset name (see `mocomp presets`) or a TOML config file.
    experiment: String,
    /// Master seed, or first seed of a comparison (overrides the config).
    #[arg(long)]
    seed: Option<u64>,
    #[command(flatten)]
    seg: SegOpts,
    /// Simulated duration of a hold-distance run (s).
    #[arg(long)]
    duration: Option<f64>,
}

impl Overrides {
    /// Loads the experiment and applies the overrides (not yet validated).
    pub(crate) fn load(&self) -> Result<ExperimentConfig> {
        let mut cfg = load_experiment(&self.experiment)?;
        if let Some(s) = self.seed {
            cfg.seed = s;
        }
        if let Some(d) = self.duration {
            cfg.duration_s = d;
        }
        apply_segmenter(&mut cfg, &self.seg)?;
        Ok(cfg)
    }
}

/// `mocomp train` arguments.
#[derive(Args, Debug)]
pub(crate) struct TrainArgs {
    /// Architecture (table1, authors).
    #[arg(long, default_value = "table1")]
    pub arch: String,
    /// Dataset folder in the authors' layout (<session>/img/X.jpg with
    /// <session>/ann/X.jpg.json); default: randomised twin scenes.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Twin training scenes (5 B-scans each).
    #[arg(long, default_value_t = 200)]
    pub scenes: usize,
    /// Twin validation scenes.
    #[arg(long, default_value_t = 8)]
    pub val_scenes: usize,
    #[arg(long, default_value_t = 12)]
    pub epochs: usize,
    /// Steps per epoch.
    #[arg(long, default_value_t = 300)]
    pub steps: usize,
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Early stopping: epochs without a better validation loss.
    #[arg(long, default_value_t = 3)]
    pub patience: usize,
    /// Fraction of the batches that are whole-height crops, so the net also
    /// serves `--unet-mode full`; the rest are real-time bands.
    #[arg(long, default_value_t = 0.0)]
    pub full_crops: f64,
    /// Columns of a whole-height crop (a multiple of 32): wide enough that
    /// the deepest features see a B-scan's context, not the crop's edges.
    #[arg(long, default_value_t = 128)]
    pub full_crop_cols: usize,
    /// Whole-height crops per such batch.
    #[arg(long, default_value_t = 1)]
    pub full_crop_batch: usize,
    /// Start from these weights (fine-tuning).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Checkpoint folder (written after every epoch).
    #[arg(long, default_value = "out/train-checkpoint")]
    pub checkpoint: PathBuf,
    /// Resume from the checkpoint folder.
    #[arg(long)]
    pub resume: bool,
    /// Output weights (the model card goes next to it as .json).
    #[arg(long, default_value = "out/unet.safetensors")]
    pub out: PathBuf,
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
        /// Record the run (B-scans, measurements, commands, robot, supervisor,
        /// truth) to this MCAP file, for viewers and `mocomp replay`.
        #[arg(long)]
        record: Option<PathBuf>,
        /// Which B-scans the recording stores: all (replay re-segments them;
        /// ~2 GB a minute), one-per-scan (the middle B-scan of each B5-scan,
        /// for viewing) or none; replay reproduces the commands with each.
        #[arg(long, value_enum, default_value_t = BscansArg::All, requires = "record")]
        record_bscans: BscansArg,
    },
    /// Re-run the pipeline offline on a recording's scans and timestamps and
    /// compare its commands with the recorded ones.
    Replay {
        /// An MCAP file written by `run --record`, `node --record` or
        /// `twin-node --record`.
        file: PathBuf,
        #[command(flatten)]
        seg: SegOpts,
        /// Controller (default: the recorded one).
        #[arg(long, value_enum)]
        controller: Option<CtrlArg>,
        /// Write the comparison as JSON here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// The pipeline as a ROS 1 node: B-scans and robot pose in, tip
    /// velocities and the pump trigger out (the authors' topics by
    /// default), operator requests on ~task. Also takes ROS arguments as
    /// rospy does: __name:=, __ns:=, __log:=, __ip:=, from:=to remappings,
    /// _key:=value private parameters (docs/ros.md).
    Node(ros_args::NodeArgs),
    /// A bounded CPU and memory-bandwidth load on this machine (every core
    /// by default), stopping by itself: for measuring the loop on a busy
    /// machine (docs/ros.md).
    Load {
        /// Busy threads (default: one per core).
        #[arg(long)]
        threads: Option<usize>,
        /// Stop after this long (s, at most 3600).
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        /// Memory streamed through, in all (MB).
        #[arg(long, default_value_t = 64)]
        memory_mb: usize,
    },
    /// The digital twin as ROS 1 nodes: an OCT publishing B-scans, a robot
    /// taking velocity commands and publishing its pose, and a syringe
    /// pump, in real time. Takes __name:=, __ns:=, __log:= and remappings.
    TwinNode(ros_args::TwinNodeArgs),
    /// Segment grey B-scan images (PNG, JPEG, TIFF) and write overlays and
    /// per-A-scan surface rows.
    Segment {
        /// Image files or folders.
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
        #[command(flatten)]
        seg: SegOpts,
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
    /// Run the standard comparisons (every hold preset, the injections, the
    /// fault campaign; both controllers on the same seeds) and write the
    /// results page (docs/results.md).
    Report {
        /// Seeds per preset and controller.
        #[arg(long, default_value_t = 20)]
        seeds: u64,
        /// First seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Presets (comma-separated; default: the standard set).
        #[arg(long, value_delimiter = ',')]
        presets: Vec<String>,
        /// Injections per run of an injection preset (default: the preset's).
        #[arg(long)]
        trials: Option<usize>,
        /// The page to write.
        #[arg(long, default_value = "docs/results.md")]
        out: PathBuf,
        /// Hide the progress bars.
        #[arg(long)]
        quiet: bool,
    },
    /// Reproduce the paper's outcomes with the paper's controller over many
    /// seeds and write the credibility table (docs/credibility.md).
    Credibility {
        /// Seeds per experiment.
        #[arg(long, default_value_t = 20)]
        seeds: u64,
        #[command(flatten)]
        seg: SegOpts,
        /// The paper-calibrated-* presets (the twin calibrated against the
        /// paper, docs/calibration.md) instead of the sourced twin.
        #[arg(long)]
        calibrated: bool,
        /// Markdown file to write (default: docs/credibility.md, or
        /// docs/credibility-calibrated.md with --calibrated).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Re-run experiments over parameter sets (a grid, one axis at a time,
    /// a Latin hypercube, or sets from a file) and tabulate and plot their
    /// figures; with the paper's experiments, which sets reproduce the
    /// paper.
    Sweep(Box<sweep::SweepArgs>),
    /// The physical floor of an experiment's motion: the least max error
    /// any controller could reach with perfect foresight under the robot's
    /// speed and acceleration limits, beside the achieved error, over a
    /// sweep of the acceleration limit.
    Floor(floor_cmd::FloorArgs),
    /// Train a MONAI UNet (on twin scenes by default, or on labelled scans
    /// in the authors' layout) and write safetensors + a model card.
    Train(TrainArgs),
    /// Segment held-out twin scenes and print per-class surface errors
    /// (median, p95 row error per A-scan), needle-tip error and Dice.
    EvalSegmenter {
        #[command(flatten)]
        seg: SegOpts,
        /// Number of scenes.
        #[arg(long, default_value_t = 20)]
        scenes: usize,
        /// First held-out scene.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Write eval.json (and overlays) here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Overlay PNGs of the first N scenes' centre B-scan (with --out).
        #[arg(long, default_value_t = 4)]
        overlays: usize,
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
    // Like other command-line tools, stop quietly when the reader of our
    // output goes away (`mocomp compare ... | head`) instead of panicking
    // in println!.
    #[cfg(unix)]
    // SAFETY: restoring the default SIGPIPE disposition before any thread
    // starts; no handler runs Rust code.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    // roslaunch appends `__name:=`, `__log:=`, remappings and private
    // parameters to a node's command line: the nodes take them aside.
    let mut argv: Vec<String> = std::env::args().collect();
    let mut ros = mocomp_ros::RosArgs::default();
    if matches!(argv.get(1).map(String::as_str), Some("node" | "twin-node")) {
        match mocomp_ros::RosArgs::split(argv.drain(2..).collect::<Vec<_>>()) {
            Ok((r, rest)) => {
                ros = r;
                argv.extend(rest);
            }
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::from(2);
            }
        }
    }
    let cli = Cli::parse_from(argv);
    match dispatch(cli, ros) {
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

fn dispatch(cli: Cli, ros: mocomp_ros::RosArgs) -> Result<()> {
    match cli.cmd {
        Cmd::Presets => {
            for (name, _) in presets::PRESETS {
                let c = presets::preset(name).map_err(user)?;
                println!("{name:<17} {}", c.description);
            }
            for (name, _) in presets::PROFILES {
                println!(
                    "{name:<17} a twin profile: extends = [\"<preset>\", \"{name}\"] (docs/calibration.md)"
                );
            }
            Ok(())
        }
        Cmd::Run {
            exp,
            controller,
            out,
            print_config,
            quiet,
            record,
            record_bscans,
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
            run_and_write(&cfg, &out, quiet, record.as_deref(), record_bscans.into())
        }
        Cmd::Replay {
            file,
            seg,
            controller,
            out,
        } => replay::run(&file, &seg, controller, out.as_deref()),
        Cmd::Load {
            threads,
            seconds,
            memory_mb,
        } => {
            let n = threads
                .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            eprintln!("load: {n} threads, {memory_mb} MB, {seconds} s");
            let passes = load::run(n, seconds, memory_mb)?;
            eprintln!("load: done ({passes} passes over the buffers)");
            Ok(())
        }
        Cmd::Node(args) => ros_args::node(&args, ros),
        Cmd::TwinNode(args) => ros_args::twin_node(&args, ros),
        Cmd::Compare {
            exp,
            seeds,
            controllers,
            trials,
            out,
            quiet,
        } => compare(&exp, seeds, &controllers, trials, &out, quiet),
        Cmd::Segment {
            inputs,
            seg,
            any_size,
            out,
        } => {
            let cfg = segmenter_config(&seg, SegmenterConfig::Classical)?;
            if matches!(cfg, SegmenterConfig::Oracle { .. }) {
                return Err(user("the oracle segmenter needs the twin's ground truth; real images have none (use classical or unet)"));
            }
            let mut s = segmenters().make(&cfg, 0).map_err(user)?;
            segment::run(&inputs, s.as_mut(), any_size, &out)
        }
        Cmd::Sweep(args) => sweep::run(&args),
        Cmd::Floor(args) => floor_cmd::run(&args),
        Cmd::Train(args) => {
            #[cfg(feature = "unet")]
            {
                train::run(&args, &train::command_line())
            }
            #[cfg(not(feature = "unet"))]
            {
                let _ = args;
                Err(user("this mocomp was built without the `unet` feature; rebuild with `--features unet`"))
            }
        }
        Cmd::EvalSegmenter {
            seg,
            scenes,
            seed,
            out,
            overlays,
        } => {
            if scenes == 0 {
                return Err(user("--scenes must be at least 1"));
            }
            let cfg = segmenter_config(&seg, SegmenterConfig::Classical)?;
            eval::run(&cfg, scenes, seed, out.as_deref(), overlays)
        }
        Cmd::Report {
            seeds,
            seed,
            presets,
            trials,
            out,
            quiet,
        } => report(seeds, seed, presets, trials, &out, quiet),
        Cmd::Credibility {
            seeds,
            seg,
            calibrated,
            out,
        } => {
            if seeds == 0 {
                return Err(user("--seeds must be at least 1"));
            }
            let seg = segmenter_config(&seg, SegmenterConfig::Classical)?;
            let out = out.unwrap_or_else(|| {
                PathBuf::from(if calibrated {
                    "docs/credibility-calibrated.md"
                } else {
                    "docs/credibility.md"
                })
            });
            credibility::run(seeds, seg, calibrated, &out)
        }
    }
}

/// `mocomp compare`.
fn compare(
    exp: &Overrides,
    seeds: u64,
    controllers: &[CtrlArg],
    trials: Option<usize>,
    out: &Path,
    quiet: bool,
) -> Result<()> {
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
    compare::run(&cfg, seeds, controllers, out, quiet)
}

/// `mocomp report`.
fn report(
    seeds: u64,
    seed: u64,
    presets: Vec<String>,
    trials: Option<usize>,
    out: &Path,
    quiet: bool,
) -> Result<()> {
    if seeds == 0 || trials == Some(0) {
        return Err(user("--seeds and --trials must be at least 1"));
    }
    let presets: Vec<String> = if presets.is_empty() {
        report::STANDARD.iter().map(|s| s.to_string()).collect()
    } else {
        presets
    };
    let command = std::iter::once("mocomp".to_string())
        .chain(std::env::args().skip(1))
        .collect::<Vec<_>>()
        .join(" ");
    report::run(&report::ReportArgs {
        presets: &presets,
        first_seed: seed,
        seeds,
        trials,
        out,
        quiet,
        command,
    })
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

fn run_and_write(
    cfg: &ExperimentConfig,
    out: &Path,
    quiet: bool,
    record: Option<&Path>,
    record_bscans: mocomp_record::BscanPolicy,
) -> Result<()> {
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create output folder {}", out.display()))?;
    let pb = progress_bar(quiet, &format!("{} seed {}", cfg.name, cfg.seed));
    let t0 = Instant::now();
    let mut recorder = match record {
        Some(p) => Some(
            mocomp_record::Recorder::create_with(
                p,
                &mocomp_record::RunInfo {
                    source: "twin".into(),
                    config_toml: cfg.to_toml(),
                },
                &mocomp_record::RecordOptions {
                    bscans: record_bscans,
                    ..mocomp_record::RecordOptions::default()
                },
            )
            .map_err(user)?,
        ),
        None => None,
    };
    let mut no = mocomp_experiment::NoObserver;
    let observer: &mut dyn mocomp_experiment::LoopObserver = match recorder.as_mut() {
        Some(r) => r,
        None => &mut no,
    };
    let res = mocomp_experiment::run_observed(cfg, segmenters(), observer, &mut |f| {
        pb.set_position((f * 1000.0) as u64)
    })
    .map_err(|e| {
        if e.is_bad_input() {
            user(e)
        } else {
            anyhow::Error::new(e)
        }
    })?;
    pb.finish_and_clear();
    let recorded = match (recorder, record) {
        (Some(r), Some(p)) => Some((r.finish()?, p)),
        _ => None,
    };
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
    if let Some((n, p)) = recorded {
        println!("  recorded {n} messages to {}", p.display());
    }
    Ok(())
}
