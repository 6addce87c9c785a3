//! `mocomp-fuzz`: runs the fuzz targets for a time or a number of
//! executions each, prints per-target figures, and writes crashing and
//! hanging inputs under `--out`.

use mocomp_fuzz::{fuzz, run_one, summary_line, targets, FuzzOptions, SUMMARY_HEADER};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

const USAGE: &str = "\
usage: mocomp-fuzz [--target NAME|all] [--seconds S] [--execs N] [--seed N]
                   [--out DIR] [--hang-ms MS] [--max-len BYTES] [--in-process]
                   [--list]
       mocomp-fuzz --target NAME --reproduce FILE

  --target     a target (see --list) or `all` (default)
  --seconds    time per target (default 10; with --execs, whichever ends first)
  --execs      executions per target
  --seed       RNG seed (default 0): a run is reproducible given seed and --execs
  --out        where crashes/ and hangs/ are written (default fuzz-out)
  --hang-ms    an input running longer is a hang (default 1000)
  --max-len    longest generated input (default 1048576)
  --reproduce  run one saved input on the target and print its outcome
  --in-process run every target on a thread of this process (an abort in
               the MCAP reader then ends the campaign)
";

fn main() -> ExitCode {
    match real_main() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("mocomp-fuzz: {e}\n\n{USAGE}");
            ExitCode::from(2)
        }
    }
}

fn real_main() -> Result<ExitCode, String> {
    let mut args = std::env::args().skip(1);
    let mut target = "all".to_string();
    let mut seconds: Option<f64> = None;
    let mut execs: Option<u64> = None;
    let mut opts = FuzzOptions {
        out: Some(PathBuf::from("fuzz-out")),
        ..FuzzOptions::default()
    };
    let mut reproduce: Option<PathBuf> = None;
    let mut worker: Option<String> = None;
    opts.worker_exe = std::env::current_exe().ok();
    while let Some(a) = args.next() {
        let mut val = |name: &str| args.next().ok_or(format!("{name} needs a value"));
        let num = |name: &str, v: String| -> Result<f64, String> {
            v.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite() && *x >= 0.0)
                .ok_or(format!("{name}: `{v}` is not a non-negative number"))
        };
        match a.as_str() {
            "--target" => target = val("--target")?,
            "--seconds" => seconds = Some(num("--seconds", val("--seconds")?)?),
            "--execs" => execs = Some(num("--execs", val("--execs")?)? as u64),
            "--seed" => {
                let v = val("--seed")?;
                opts.seed = v.parse().map_err(|_| format!("--seed: `{v}`"))?;
            }
            "--out" => opts.out = Some(PathBuf::from(val("--out")?)),
            "--hang-ms" => {
                opts.hang_after =
                    Duration::from_secs_f64(num("--hang-ms", val("--hang-ms")?)? / 1e3)
            }
            "--max-len" => opts.max_len = num("--max-len", val("--max-len")?)? as usize,
            "--reproduce" => reproduce = Some(PathBuf::from(val("--reproduce")?)),
            "--in-process" => opts.worker_exe = None,
            "--worker" => worker = Some(val("--worker")?),
            "--worker-memory" => {
                opts.worker_memory = num("--worker-memory", val("--worker-memory")?)? as u64
            }
            "--list" => {
                for t in targets() {
                    println!("{:<18} {}", t.name, t.feeds);
                }
                return Ok(ExitCode::SUCCESS);
            }
            "-h" | "--help" => {
                print!("{USAGE}");
                return Ok(ExitCode::SUCCESS);
            }
            other => return Err(format!("unknown argument `{other}`")),
        }
    }
    if let Some(name) = worker {
        let t = mocomp_fuzz::target(&name).ok_or(format!("no target `{name}`"))?;
        mocomp_fuzz::serve_worker(&t, opts.worker_memory).map_err(|e| e.to_string())?;
        return Ok(ExitCode::SUCCESS);
    }
    let all = targets();
    let chosen: Vec<_> = if target == "all" {
        all
    } else {
        let t: Vec<_> = all
            .into_iter()
            .filter(|t| target.split(',').any(|n| n == t.name))
            .collect();
        if t.is_empty() {
            return Err(format!("no target `{target}` (see --list)"));
        }
        t
    };
    if let Some(file) = reproduce {
        let input = std::fs::read(&file).map_err(|e| format!("{}: {e}", file.display()))?;
        for t in &chosen {
            match run_one(t, &input) {
                Ok(class) => println!("{}: no crash ({class})", t.name),
                Err(panic) => println!("{}: CRASH: {panic}", t.name),
            }
        }
        return Ok(ExitCode::SUCCESS);
    }
    opts.max_execs = execs;
    opts.max_time = match (seconds, execs) {
        (Some(s), _) => Some(Duration::from_secs_f64(s)),
        (None, None) => Some(Duration::from_secs(10)),
        (None, Some(_)) => None,
    };
    println!(
        "mocomp-fuzz: seed {}, {} per target, hang after {:?}, out {}",
        opts.seed,
        match (opts.max_time, opts.max_execs) {
            (Some(t), Some(n)) => format!("{:?} or {n} executions", t),
            (Some(t), None) => format!("{t:?}"),
            (None, Some(n)) => format!("{n} executions"),
            (None, None) => unreachable!(),
        },
        opts.hang_after,
        opts.out
            .as_ref()
            .map_or("-".into(), |p| p.display().to_string())
    );
    println!("{SUMMARY_HEADER}");
    let (mut crashes, mut hangs, mut total) = (0, 0, 0u64);
    for t in &chosen {
        let r = fuzz(t, &opts);
        println!("{}", summary_line(&r));
        for f in r.crashes.iter().chain(&r.hangs) {
            println!(
                "    {}: {} ({} bytes{})",
                t.name,
                f.what,
                f.input.len(),
                f.saved
                    .as_ref()
                    .map(|p| format!(", saved to {}", p.display()))
                    .unwrap_or_default()
            );
        }
        crashes += r.crashes.len();
        hangs += r.hangs.len();
        total += r.execs;
    }
    println!("total: {total} executions, {crashes} unique crashes, {hangs} hangs");
    Ok(if crashes + hangs == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
