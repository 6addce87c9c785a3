//! `mocomp sweep`: experiments re-run over parameter sets (a grid, one
//! axis at a time, a Latin hypercube, or sets listed in a file), seeds per
//! set, shardable over machines; a table per set and experiment, plots per
//! axis, and, when the five paper experiments are in the sweep, which sets
//! reproduce the paper (`mocomp_experiment::paper_fit`).

use crate::sweep_header::{short, Header};
use crate::{set_controller, user, CtrlArg, SegOpts};
use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use mocomp_experiment::paper_fit::{self, Role, Summary};
use mocomp_experiment::sweep::{self, Axis, Design, Point};
use mocomp_experiment::{ExperimentConfig, Metrics};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The five paper experiments (`paper` on the command line).
const PAPER: [&str; 5] = [
    "paper-fig4a",
    "paper-fig4b",
    "paper-fig4c",
    "paper-fig4d",
    "paper-injection",
];

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub(crate) enum DesignArg {
    /// Every combination of the values.
    Grid,
    /// The config as is, then each axis alone.
    OneAtATime,
    /// A Latin hypercube over the axes' ranges (--samples sets).
    Lhs,
}

/// `mocomp sweep` arguments.
#[derive(Args, Debug)]
pub(crate) struct SweepArgs {
    /// Presets or TOML configs, comma-separated; `paper` stands for the
    /// five paper experiments (fig4a-d and the injections).
    #[arg(required = true, value_delimiter = ',')]
    experiments: Vec<String>,
    /// A swept setting: PATH=LO:HI:N or PATH=V1,V2,... (repeat for more).
    #[arg(long = "param")]
    params: Vec<String>,
    /// Parameter sets from a file instead (one per line, PATH=V,PATH=V or
    /// `defaults`; `#` starts a comment), e.g. a sweep's consistent-sets.txt.
    #[arg(long, conflicts_with = "params")]
    sets: Option<PathBuf>,
    /// How the --param axes combine.
    #[arg(long, value_enum, default_value = "one-at-a-time")]
    design: DesignArg,
    /// Sets of a Latin hypercube.
    #[arg(long, default_value_t = 20)]
    samples: usize,
    /// Seed of the Latin hypercube's draw.
    #[arg(long, default_value_t = 1)]
    design_seed: u64,
    /// Seeds per set and experiment.
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// First seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Controller (default: each experiment's own).
    #[arg(long, value_enum)]
    controller: Option<CtrlArg>,
    #[command(flatten)]
    seg: SegOpts,
    /// Simulated duration of the hold runs (s).
    #[arg(long)]
    duration: Option<f64>,
    /// Checks of the paper criterion a set need not pass to be listed in
    /// consistent-sets.txt (comma-separated names, as in region.csv): for
    /// observations no set reproduces, said so in the summary.
    #[arg(long, value_delimiter = ',')]
    ignore_checks: Vec<String>,
    /// Run only shard K of N (`K/N`, K from 0); merge with --merge.
    #[arg(long)]
    shard: Option<String>,
    /// Run nothing: aggregate the runs files already in --out.
    #[arg(long)]
    merge: bool,
    /// Output folder.
    #[arg(long, default_value = "out/sweep")]
    out: PathBuf,
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
}

/// One finished run (a line of a runs file).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RunRow {
    point: usize,
    experiment: usize,
    seed: u64,
    metrics: Metrics,
}

fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let bad = || user(format!("--shard `{s}`: expected K/N with 0 <= K < N"));
    let (k, n) = s.split_once('/').ok_or_else(bad)?;
    let (k, n): (usize, usize) = (
        k.trim().parse().map_err(|_| bad())?,
        n.trim().parse().map_err(|_| bad())?,
    );
    if n == 0 || k >= n {
        return Err(bad());
    }
    Ok((k, n))
}

/// Runs the command.
pub(crate) fn run(args: &SweepArgs) -> Result<()> {
    if args.seeds == 0 {
        return Err(user("--seeds must be at least 1"));
    }
    let shard = args.shard.as_deref().map(parse_shard).transpose()?;
    let names: Vec<String> = args
        .experiments
        .iter()
        .flat_map(|e| {
            if e == "paper" {
                PAPER.iter().map(|s| s.to_string()).collect()
            } else {
                vec![e.clone()]
            }
        })
        .collect();
    let mut bases = Vec::with_capacity(names.len());
    for n in &names {
        let mut c = crate::load_experiment(n)?;
        if let Some(d) = args.duration {
            c.duration_s = d;
        }
        crate::apply_segmenter(&mut c, &args.seg)?;
        if let Some(k) = args.controller {
            set_controller(&mut c, k);
        }
        c.validate().map_err(user)?;
        bases.push(c);
    }
    let axes: Vec<Axis> = args
        .params
        .iter()
        .map(|p| Axis::parse(p))
        .collect::<Result<_, _>>()
        .map_err(user)?;
    let (design, points) = match &args.sets {
        Some(file) => (None, read_sets(file)?),
        None => {
            if axes.is_empty() {
                return Err(user(
                    "give --param PATH=LO:HI:N (one or more) or --sets FILE",
                ));
            }
            let d = match args.design {
                DesignArg::Grid => Design::Grid,
                DesignArg::OneAtATime => Design::OneAtATime,
                DesignArg::Lhs => Design::Latin {
                    samples: args.samples,
                    seed: args.design_seed,
                },
            };
            (Some(d), sweep::points(&axes, d).map_err(user)?)
        }
    };
    // The axes of a sets file are the paths it sets.
    let axes: Vec<Axis> = if args.sets.is_some() {
        let mut paths: Vec<String> = Vec::new();
        for p in &points {
            for s in &p.settings {
                if !paths.contains(&s.path) {
                    paths.push(s.path.clone());
                }
            }
        }
        paths
            .into_iter()
            .map(|path| Axis {
                values: points.iter().filter_map(|p| p.get(&path)).collect(),
                path,
            })
            .collect()
    } else {
        axes
    };
    // Every set must make a valid config of every experiment.
    let mut cfgs: Vec<(usize, usize, ExperimentConfig)> = Vec::new();
    let seeds: Vec<u64> = (args.seed..args.seed + args.seeds).collect();
    for (pi, p) in points.iter().enumerate() {
        for (ei, b) in bases.iter().enumerate() {
            let c = sweep::apply(b, p).map_err(|e| user(format!("{}: {e}", names[ei])))?;
            for &s in &seeds {
                let mut c = c.clone();
                c.seed = s;
                cfgs.push((pi, ei, c));
            }
        }
    }
    let header = Header {
        experiments: names.clone(),
        base_values: axes
            .iter()
            .map(|a| sweep::value_at(&bases[0], &a.path))
            .collect(),
        axes,
        design,
        points,
        seeds,
        controller: args.controller.map(|c| format!("{c:?}").to_lowercase()),
        segmenter: bases[0].segmenter.name().to_string(),
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create output folder {}", args.out.display()))?;
    let header_path = args.out.join("sweep.json");
    match std::fs::read_to_string(&header_path) {
        Ok(text) => {
            let old: Header = serde_json::from_str(&text)
                .map_err(|e| user(format!("{}: {e}", header_path.display())))?;
            if old != header {
                return Err(user(format!(
                    "{} holds another sweep (other experiments, sets, seeds, controller or segmenter); use another --out",
                    args.out.display()
                )));
            }
        }
        Err(_) if args.merge => {
            return Err(user(format!(
                "--merge: no sweep.json in {}",
                args.out.display()
            )))
        }
        Err(_) => std::fs::write(&header_path, serde_json::to_string_pretty(&header)? + "\n")
            .with_context(|| format!("cannot write {}", header_path.display()))?,
    }
    if !args.merge {
        let (k, n) = shard.unwrap_or((0, 1));
        let file = args.out.join(match shard {
            Some((k, n)) => format!("runs-{k}-of-{n}.jsonl"),
            None => "runs.jsonl".to_string(),
        });
        // Runs already in the file (an interrupted sweep) are not redone.
        let done = read_runs(std::slice::from_ref(&file))?;
        let mine: Vec<&(usize, usize, ExperimentConfig)> = cfgs
            .iter()
            .enumerate()
            .filter(|(i, (pi, ei, c))| i % n == k && !done.contains_key(&(*pi, *ei, c.seed)))
            .map(|(_, c)| c)
            .collect();
        let (ran, wall) = run_appending(&mine, &file, args.quiet)?;
        println!(
            "{ran} runs in {wall:.0} s wall ({} were there already); wrote {}",
            done.len(),
            file.display()
        );
        if shard.is_some() {
            println!("when every shard is done: the same command with --merge (no --shard)");
            return Ok(());
        }
    }
    aggregate(&header, &args.ignore_checks, &args.out)
}

/// Runs `jobs` on the machine's cores, appending each finished run to
/// `file` as one line (so an interrupted sweep keeps what it did); the
/// number run and the wall time.
fn run_appending(
    jobs: &[&(usize, usize, ExperimentConfig)],
    file: &Path,
    quiet: bool,
) -> Result<(usize, f64)> {
    use std::io::Write as _;
    use std::sync::Mutex;
    // A line cut off by a killed sweep is dropped before appending.
    if let Ok(text) = std::fs::read_to_string(file) {
        if !text.is_empty() && !text.ends_with('\n') {
            let keep = text.rfind('\n').map_or(0, |i| i + 1);
            std::fs::write(file, &text[..keep])
                .with_context(|| format!("cannot repair {}", file.display()))?;
        }
    }
    let sink = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(file)
        .with_context(|| format!("cannot open {}", file.display()))?;
    let sink = Mutex::new(sink);
    let failures: Mutex<Vec<String>> = Mutex::new(Vec::new());
    let pb = crate::progress_bar(quiet, &format!("{} runs", jobs.len()));
    pb.set_length(jobs.len() as u64);
    let t0 = std::time::Instant::now();
    mocomp_core::parallel_for_each(jobs.to_vec(), 2, |(pi, ei, c)| {
        let line = mocomp_experiment::run_with(c, crate::segmenters(), &mut |_| {})
            .map_err(|e| format!("set {pi}, {} seed {}: {e}", c.name, c.seed))
            .and_then(|r| {
                serde_json::to_string(&RunRow {
                    point: *pi,
                    experiment: *ei,
                    seed: c.seed,
                    metrics: r.metrics,
                })
                .map_err(|e| e.to_string())
            });
        let written = line.and_then(|l| {
            let mut f = sink
                .lock()
                .map_err(|_| "the runs file's lock".to_string())?;
            writeln!(f, "{l}").map_err(|e| format!("cannot write {}: {e}", file.display()))
        });
        if let (Err(e), Ok(mut v)) = (written, failures.lock()) {
            v.push(e);
        }
        pb.inc(1);
    });
    pb.finish_and_clear();
    let failures = failures
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a run panicked"))?;
    if let Some(first) = failures.first() {
        anyhow::bail!(
            "{} of {} runs failed; the first: {first}",
            failures.len(),
            jobs.len()
        );
    }
    Ok((jobs.len(), t0.elapsed().as_secs_f64()))
}

/// The runs recorded in `files` (missing files hold none).
fn read_runs(files: &[PathBuf]) -> Result<BTreeMap<(usize, usize, u64), Metrics>> {
    let mut runs = BTreeMap::new();
    for file in files {
        let text = match std::fs::read_to_string(file) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
            Err(e) => return Err(anyhow::anyhow!("cannot read {}: {e}", file.display())),
        };
        let lines: Vec<&str> = text.lines().collect();
        for (i, line) in lines.iter().enumerate() {
            match serde_json::from_str::<RunRow>(line) {
                Ok(r) => {
                    runs.insert((r.point, r.experiment, r.seed), r.metrics);
                }
                // A run cut off mid-line by a killed sweep: it is run again.
                Err(_) if i + 1 == lines.len() && !text.ends_with('\n') => {
                    eprintln!(
                        "{}:{}: an unfinished last line (an interrupted sweep); that run is not counted",
                        file.display(),
                        i + 1
                    );
                }
                Err(e) => return Err(user(format!("{}:{}: {e}", file.display(), i + 1))),
            }
        }
    }
    Ok(runs)
}

/// The parameter sets of a sets file.
fn read_sets(file: &Path) -> Result<Vec<Point>> {
    let text = std::fs::read_to_string(file)
        .map_err(|e| user(format!("cannot read {}: {e}", file.display())))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        out.push(
            Point::parse(line).map_err(|e| user(format!("{}:{}: {e}", file.display(), i + 1)))?,
        );
    }
    if out.is_empty() {
        return Err(user(format!("{} lists no parameter set", file.display())));
    }
    Ok(out)
}

/// Reads every runs file in `out` and writes the tables and plots.
fn aggregate(h: &Header, ignore: &[String], out: &Path) -> Result<()> {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(out)
        .with_context(|| format!("cannot read {}", out.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("runs") && n.ends_with(".jsonl"))
        })
        .collect();
    entries.sort();
    let runs = read_runs(&entries)?;
    if let Some((pi, ei, _)) = runs
        .keys()
        .find(|(pi, ei, _)| *pi >= h.points.len() || *ei >= h.experiments.len())
    {
        return Err(user(format!(
            "{}: a run (set {pi}, experiment {ei}) of another sweep",
            out.display()
        )));
    }
    let expected = h.points.len() * h.experiments.len() * h.seeds.len();
    if runs.len() < expected {
        println!(
            "incomplete: {} of {expected} runs are in {} (the table covers those)",
            runs.len(),
            out.display()
        );
    }
    // Summaries per (set, experiment).
    let mut cells: Vec<Vec<Option<Summary>>> =
        vec![vec![None; h.experiments.len()]; h.points.len()];
    for (pi, row) in cells.iter_mut().enumerate() {
        for (ei, cell) in row.iter_mut().enumerate() {
            let ms: Vec<Metrics> = h
                .seeds
                .iter()
                .filter_map(|&s| runs.get(&(pi, ei, s)).cloned())
                .collect();
            if !ms.is_empty() {
                *cell = Some(Summary::of(&ms));
            }
        }
    }
    let csv = table_csv(h, &cells);
    std::fs::write(out.join("sweep.csv"), csv).context("cannot write sweep.csv")?;
    let mut report = String::new();
    let _ = writeln!(
        report,
        "{} sets x {} experiments x {} seeds ({}..={}), controller {}, segmenter {}",
        h.points.len(),
        h.experiments.len(),
        h.seeds.len(),
        h.seeds.first().copied().unwrap_or(0),
        h.seeds.last().copied().unwrap_or(0),
        h.controller.as_deref().unwrap_or("as configured"),
        h.segmenter
    );
    let _ = writeln!(report, "median over seeds: max |e| / RMS (um)");
    for (pi, p) in h.points.iter().enumerate() {
        if cells[pi].iter().all(Option::is_none) {
            continue;
        }
        let _ = write!(report, "{:>3} {:<60}", pi, truncate(&p.label(), 60));
        for (ei, e) in h.experiments.iter().enumerate() {
            match &cells[pi][ei] {
                Some(s) => {
                    let _ = write!(
                        report,
                        " {}: {:.1}/{:.1}",
                        short(e),
                        s.max_median_um,
                        s.rms_median_um
                    );
                }
                None => {
                    let _ = write!(report, " {}: -", short(e));
                }
            }
        }
        report.push('\n');
    }
    across_sets(h, &cells, &mut report);
    region(h, &cells, ignore, out, &mut report)?;
    for (ai, a) in h.axes.iter().enumerate() {
        let png = crate::sweep_plot::axis_plot(h, ai, &cells)?;
        let name = format!("sweep-{}.png", file_safe(&a.path));
        std::fs::write(out.join(&name), png).with_context(|| format!("cannot write {name}"))?;
    }
    std::fs::write(out.join("sweep.txt"), &report).context("cannot write sweep.txt")?;
    print!("{report}");
    println!(
        "wrote {0}/sweep.csv, {0}/sweep.txt and a plot per axis ({0}/sweep-*.png)",
        out.display()
    );
    Ok(())
}

fn truncate(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        s.chars().take(n - 1).collect::<String>() + "…"
    }
}

fn file_safe(path: &str) -> String {
    path.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

fn table_csv(h: &Header, cells: &[Vec<Option<Summary>>]) -> String {
    let mut s = String::from("set,label");
    for a in &h.axes {
        s.push(',');
        s.push_str(&a.path);
    }
    s.push_str(",experiment,seeds,max_median_um,max_mean_um,max_worst_um,rms_median_um,rms_mean_um,rms_worst_um,abs_drift_median_um,lag_median_s,gain_median,successes_mean,vitreous_mean\n");
    for (pi, p) in h.points.iter().enumerate() {
        for (ei, e) in h.experiments.iter().enumerate() {
            let Some(c) = &cells[pi][ei] else { continue };
            let _ = write!(s, "{pi},\"{}\"", p.label());
            for (ai, a) in h.axes.iter().enumerate() {
                let v = p.get(&a.path).or(h.base_values[ai]);
                let _ = write!(s, ",{}", v.map_or(String::new(), |v| format!("{v}")));
            }
            let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.3}"));
            let _ = writeln!(
                s,
                ",{e},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.4},{:.4},{},{}",
                c.seeds,
                c.max_median_um,
                c.max_mean_um,
                c.max_worst_um,
                c.rms_median_um,
                c.rms_mean_um,
                c.rms_worst_um,
                c.abs_drift_median_um,
                c.lag_median_s,
                c.gain_median,
                opt(c.successes_mean),
                opt(c.vitreous_mean)
            );
        }
    }
    s
}

/// Per experiment, over the sets: the median and the worst set (mean over
/// its seeds), the worst single run, and the predictive targets.
fn across_sets(h: &Header, cells: &[Vec<Option<Summary>>], report: &mut String) {
    let _ = writeln!(
        report,
        "\nacross the sets (each set: mean over its seeds), um:\n{:<28} {:>10} {:>10} {:>10} {:>10} {:>11} {:>11}  target (RMS/max): sets within",
        "experiment", "max med", "max worst", "RMS med", "RMS worst", "worst run", "worst set"
    );
    for (ei, e) in h.experiments.iter().enumerate() {
        let col: Vec<(usize, &Summary)> = cells
            .iter()
            .enumerate()
            .filter_map(|(pi, r)| r[ei].as_ref().map(|s| (pi, s)))
            .collect();
        if col.is_empty() {
            continue;
        }
        let maxes: Vec<f64> = col.iter().map(|(_, s)| s.max_mean_um).collect();
        let rmss: Vec<f64> = col.iter().map(|(_, s)| s.rms_mean_um).collect();
        let worst_run = col
            .iter()
            .map(|(_, s)| s.max_worst_um)
            .fold(f64::NAN, f64::max);
        let (worst_set, _) = col
            .iter()
            .max_by(|a, b| a.1.max_mean_um.total_cmp(&b.1.max_mean_um))
            .map(|(pi, s)| (*pi, s.max_mean_um))
            .unwrap_or((0, f64::NAN));
        let target = match paper_fit::predictive_target(e) {
            Some((rms, max)) if h.controller.as_deref() == Some("predictive") => {
                let ok = col
                    .iter()
                    .filter(|(_, s)| s.rms_mean_um <= rms && s.max_mean_um <= max)
                    .count();
                format!("  {rms}/{max}: {ok} of {}", col.len())
            }
            _ => String::new(),
        };
        let _ = writeln!(
            report,
            "{:<28} {:>10.2} {:>10.2} {:>10.2} {:>10.2} {:>11.2} {:>11}{target}",
            e,
            paper_fit::median(&maxes),
            maxes.iter().copied().fold(f64::NAN, f64::max),
            paper_fit::median(&rmss),
            rmss.iter().copied().fold(f64::NAN, f64::max),
            worst_run,
            worst_set
        );
    }
}

/// The paper criterion per set, when the five paper experiments are in
/// the sweep: `region.csv`, `consistent-sets.txt` and a summary.
fn region(
    h: &Header,
    cells: &[Vec<Option<Summary>>],
    ignore: &[String],
    out: &Path,
    report: &mut String,
) -> Result<()> {
    let roles: Vec<Option<Role>> = h.experiments.iter().map(|e| Role::of(e)).collect();
    if Role::ALL[..4].iter().any(|r| !roles.contains(&Some(*r))) {
        return Ok(());
    }
    let mut csv = String::new();
    let mut consistent = Vec::new();
    let mut hold_consistent = Vec::new();
    let mut fails: BTreeMap<String, usize> = BTreeMap::new();
    let mut closest: Vec<(usize, usize)> = Vec::new();
    for (pi, p) in h.points.iter().enumerate() {
        let by_role: Vec<(Role, Summary)> = roles
            .iter()
            .zip(&cells[pi])
            .filter_map(|(r, c)| Some(((*r)?, c.clone()?)))
            .collect();
        let Some(checks) = paper_fit::checks(&by_role) else {
            continue;
        };
        if csv.is_empty() {
            csv.push_str("set,label");
            for c in &checks {
                let _ = write!(csv, ",{0},{0}_pass", c.name);
            }
            csv.push_str(",passed,hold_consistent,consistent\n");
        }
        if let Some(bad) = ignore
            .iter()
            .find(|n| !checks.iter().any(|c| &c.name == *n))
        {
            return Err(user(format!(
                "--ignore-checks: no check `{bad}` (the checks: {})",
                checks
                    .iter()
                    .map(|c| c.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            )));
        }
        let passed = checks.iter().filter(|c| c.pass).count();
        let _ = write!(csv, "{pi},\"{}\"", p.label());
        for c in &checks {
            let _ = write!(csv, ",{:.4},{}", c.twin, c.pass);
            if !c.pass {
                *fails.entry(c.name.clone()).or_default() += 1;
            }
        }
        let all = checks.iter().all(|c| c.pass || ignore.contains(&c.name));
        let hold = checks
            .iter()
            .all(|c| c.pass || c.name == paper_fit::INJECTION_CHECK || ignore.contains(&c.name));
        let _ = writeln!(csv, ",{passed},{hold},{all}");
        if all {
            consistent.push(pi);
        }
        if hold {
            hold_consistent.push(pi);
        }
        closest.push((checks.len() - passed, pi));
    }
    if csv.is_empty() {
        return Ok(());
    }
    std::fs::write(out.join("region.csv"), &csv).context("cannot write region.csv")?;
    let mut sets = String::from(
        "# parameter sets that reproduce every paper observation (mocomp_experiment::paper_fit)\n",
    );
    for &pi in &consistent {
        let _ = writeln!(sets, "{}", h.points[pi].label());
    }
    std::fs::write(out.join("consistent-sets.txt"), sets)
        .context("cannot write consistent-sets.txt")?;
    let mut sets = String::from("# parameter sets that reproduce every hold-run observation of the paper (all but the injections' success count)\n");
    for &pi in &hold_consistent {
        let _ = writeln!(sets, "{}", h.points[pi].label());
    }
    std::fs::write(out.join("hold-consistent-sets.txt"), sets)
        .context("cannot write hold-consistent-sets.txt")?;
    let _ = writeln!(
        report,
        "\npaper criterion: {} of {} sets reproduce every observation{} (consistent-sets.txt); {} every hold-run one (hold-consistent-sets.txt); per check: region.csv",
        consistent.len(),
        closest.len(),
        if ignore.is_empty() {
            String::new()
        } else {
            format!(" but {}", ignore.join(", "))
        },
        hold_consistent.len()
    );
    let _ = writeln!(report, "checks failed, by how many sets:");
    let mut f: Vec<(&String, &usize)> = fails.iter().collect();
    f.sort_by(|a, b| b.1.cmp(a.1).then(a.0.cmp(b.0)));
    for (name, n) in f {
        let _ = writeln!(report, "  {name:<22} {n}");
    }
    closest.sort();
    let _ = writeln!(report, "closest sets (checks failed, set, parameters):");
    for (nf, pi) in closest.iter().take(5) {
        let _ = writeln!(report, "  {nf}  {pi:>3}  {}", h.points[*pi].label());
    }
    Ok(())
}
