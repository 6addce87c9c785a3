//! `mocomp train`: trains a MONAI UNet on twin scenes or on labelled real
//! scans, with a progress bar, per-epoch validation, checkpoint/resume and
//! early stopping; writes safetensors (MONAI key names) + a model card.

use anyhow::{Context, Result};
use mocomp_core::{BScan, LabelMap};
use mocomp_experiment::scenes::{render_scene, TRAIN_SEED_BASE};
use mocomp_twin::TwinSpec;
use mocomp_unet::{InferenceMode, ModelCard, TrainConfig, Trainer, UnetConfig};

use crate::dataset::{load_supervisely, PoolData};
use crate::{user, TrainArgs};

/// Where the validation scenes of twin training start (apart from both the
/// training scenes and `eval-segmenter`'s held-out scenes).
const VAL_SEED_OFFSET: u64 = 500_000;

fn twin_pool(
    first: u64,
    n: usize,
    pb: &indicatif::ProgressBar,
) -> Result<Vec<(mocomp_core::BScan, mocomp_core::LabelMap)>> {
    let spec = TwinSpec::default();
    let mut out = Vec::with_capacity(n * spec.geometry.n_bscans);
    for i in 0..n {
        let s = render_scene(&spec, first + i as u64).map_err(|e| anyhow::anyhow!("{e}"))?;
        let truth = s
            .scan
            .truth
            .ok_or_else(|| anyhow::anyhow!("twin scene without truth"))?;
        out.extend(s.scan.bscans.into_iter().zip(truth));
        pb.inc(1);
    }
    Ok(out)
}

/// The training and validation pools (twin scenes, or labelled scans from
/// `--data`) and their description for the model card.
struct Pools {
    train: Vec<(BScan, LabelMap)>,
    val: Vec<(BScan, LabelMap)>,
    desc: String,
}

fn training_pools(a: &TrainArgs, band: usize, cols: usize, dec: usize) -> Result<Pools> {
    let pb = crate::progress_bar(false, "rendering training scenes");
    let pools = match &a.data {
        None => {
            pb.set_length((a.scenes + a.val_scenes) as u64);
            let train = twin_pool(TRAIN_SEED_BASE, a.scenes, &pb)?;
            let val = twin_pool(TRAIN_SEED_BASE + VAL_SEED_OFFSET, a.val_scenes, &pb)?;
            let desc = format!(
                "digital twin: {} randomised scenes x 5 B-scans (seeds {}..), validation {} scenes (seeds {}..); \
                 anatomy, depth, tilt, thickness, vessels and shadows, intensity, contrast, speckle, attenuation, \
                 roll-off, needle angle/column/height drawn per scene; crops shaped like the real-time window \
                 ({band} rows x {cols} columns) at lateral decimation {dec} (p 0.5), 8, 4, 2, 1, +-64 rows band \
                 jitter, gain 0.8-1.2, offset +-15",
                a.scenes,
                TRAIN_SEED_BASE,
                a.val_scenes,
                TRAIN_SEED_BASE + VAL_SEED_OFFSET
            );
            Pools { train, val, desc }
        }
        Some(root) => {
            let all = load_supervisely(root)?;
            // Deterministic 90/10 split by index.
            let (mut train, mut val) = (Vec::new(), Vec::new());
            for (i, p) in all.into_iter().enumerate() {
                if i % 10 == 9 {
                    val.push(p);
                } else {
                    train.push(p);
                }
            }
            if val.is_empty() {
                // Fewer than 10 scans: hold out the last one (or, with a
                // single scan, validate on it and say so).
                match train.len() {
                    0 => return Err(user("the dataset holds no labelled scans")),
                    1 => val.push(train[0].clone()),
                    _ => val.extend(train.pop()),
                }
            }
            let desc = format!(
                "labelled scans from {} ({} train, {} validation; every 10th is validation)",
                root.display(),
                train.len(),
                val.len()
            );
            Pools { train, val, desc }
        }
    };
    pb.finish_and_clear();
    Ok(pools)
}

/// A fresh trainer, or one resumed from `--checkpoint`.
fn make_trainer(a: &TrainArgs, cfg: &TrainConfig, arch: &UnetConfig) -> Result<Trainer> {
    Ok(if a.resume {
        let t = Trainer::resume(&a.checkpoint).map_err(user)?;
        if &t.state.config.architecture != arch {
            return Err(user(format!(
                "checkpoint {} is a different architecture",
                a.checkpoint.display()
            )));
        }
        println!(
            "resuming {} after epoch {}",
            a.checkpoint.display(),
            t.state.epochs_done
        );
        let mut t = t;
        t.state.config.epochs = a.epochs;
        t
    } else {
        let init = match &a.init {
            Some(p) => Some(mocomp_unet::read_state_dict(p).map_err(user)?),
            None => None,
        };
        Trainer::new(cfg.clone(), init).map_err(user)?
    })
}

pub fn run(a: &TrainArgs, command: &str) -> Result<()> {
    let arch = UnetConfig::preset(&a.arch).map_err(user)?;
    if !(0.0..=1.0).contains(&a.full_crops) {
        return Err(user("--full-crops must be a fraction in 0..1"));
    }
    if a.full_crop_cols == 0 || !a.full_crop_cols.is_multiple_of(32) || a.full_crop_batch == 0 {
        return Err(user(
            "--full-crop-cols must be a positive multiple of 32 and --full-crop-batch at least 1",
        ));
    }
    if a.batch == 0 || a.scenes == 0 || a.val_scenes == 0 {
        return Err(user(
            "--batch, --scenes and --val-scenes must be at least 1",
        ));
    }
    let cfg = TrainConfig {
        architecture: arch.clone(),
        seed: a.seed,
        epochs: a.epochs,
        steps_per_epoch: a.steps,
        learning_rate: a.lr,
        dice_weight: 1.0,
        patience: a.patience,
    };
    cfg.validate().map_err(user)?;
    let InferenceMode::Realtime {
        band_rows: band,
        rows_above,
        decimate: dec,
        ..
    } = InferenceMode::REALTIME
    else {
        return Err(anyhow::anyhow!("the real-time mode has no band"));
    };
    let cols = 1000usize.div_ceil(dec).div_ceil(32) * 32;
    let Pools { train, val, desc } = training_pools(a, band, cols, dec)?;
    // Whole-height crops: the shortest scan's rows, a multiple of the
    // strides' product.
    let full_rows = train.iter().map(|(b, _)| b.rows()).min().unwrap_or(0) / 32 * 32;
    if a.full_crops > 0.0 && full_rows == 0 {
        return Err(user("--full-crops: the scans are shorter than 32 rows"));
    }
    let mut data = PoolData {
        train,
        val,
        batch: a.batch,
        rows: band,
        cols,
        rows_above,
        decimate: dec,
        full_fraction: a.full_crops,
        full_rows,
        full_cols: a.full_crop_cols,
        full_batch: a.full_crop_batch,
        seed: a.seed,
        desc,
    };
    let mut trainer = make_trainer(a, &cfg, &arch)?;
    let total = (a.epochs * a.steps) as u64;
    let pb = indicatif::ProgressBar::new(total);
    pb.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg} [{bar:30}] {pos}/{len} steps {elapsed_precise} (eta {eta})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    pb.set_position((trainer.state.epochs_done * a.steps) as u64);
    let steps = a.steps;
    trainer
        .train(
            &mut data,
            Some(&a.checkpoint),
            &mut |e, s, l| {
                pb.set_position((e * steps + s + 1) as u64);
                pb.set_message(format!("epoch {} loss {l:.3}", e + 1));
            },
            &mut |r| {
                let line = format!(
                    "epoch {:>2}: train loss {:.4}, val loss {:.4}, Dice needle {:.3} ILM {:.3} RPE {:.3}, \
                     surface median/p95 rows needle {:.1}/{:.1} ILM {:.1}/{:.1} RPE {:.1}/{:.1}",
                    r.epoch + 1,
                    r.train_loss,
                    r.val_loss,
                    r.val_dice[0],
                    r.val_dice[1],
                    r.val_dice[2],
                    r.val_surface_median_rows[0],
                    r.val_surface_p95_rows[0],
                    r.val_surface_median_rows[1],
                    r.val_surface_p95_rows[1],
                    r.val_surface_median_rows[2],
                    r.val_surface_p95_rows[2],
                );
                pb.suspend(|| println!("{line}"));
            },
        )
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    pb.finish_and_clear();
    write_model(&trainer, &data, a, command)?;
    Ok(())
}

fn write_model(t: &Trainer, data: &PoolData, a: &TrainArgs, command: &str) -> Result<()> {
    use mocomp_unet::TrainData;
    let s = &t.state;
    if let Some(dir) = a.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let bytes = mocomp_unet::safetensors_bytes(t.best_weights(), None).map_err(user)?;
    std::fs::write(&a.out, bytes).with_context(|| format!("cannot write {}", a.out.display()))?;
    let card = ModelCard {
        architecture: s.config.architecture.clone(),
        input: format!(
            "one B-scan as f32 raw 8-bit intensities (0..255, no normalisation); trained on real-time windows \
             of {} rows x {} columns; labels 0 background, 1 needle, 2 ILM (ILM to RPE), 3 RPE (8-row band); \
             MONAI key names{}",
            data.rows,
            data.cols,
            if data.full_fraction > 0.0 {
                format!(
                    "; {:.0}% of the batches {} whole-height crop(s) of {} rows x {} columns, for full mode",
                    data.full_fraction * 100.0,
                    data.full_batch,
                    data.full_rows,
                    data.full_cols
                )
            } else {
                String::new()
            }
        ),
        data: data.describe(),
        seed: s.config.seed,
        command: command.to_string(),
        training: serde_json::json!({
            "optimizer": "Adam (beta 0.9/0.999, eps 1e-8)",
            "loss": "cross-entropy + soft Dice (mean over the 4 classes)",
            "learning_rate": s.config.learning_rate,
            "batch": a.batch,
            "epochs_run": s.epochs_done,
            "epochs_max": s.config.epochs,
            "steps_per_epoch": s.config.steps_per_epoch,
            "early_stopping_patience": s.config.patience,
            "stopped_early": s.stopped_early,
            "best_epoch": s.best_epoch + 1,
            "best_val_loss": s.best_val_loss,
            // Fine-tuning: where it started, with that model's own card
            // when it has one, so the chain back to a from-scratch run is
            // in this file.
            "init": a.init.as_ref().map(|p| serde_json::json!({
                "weights": p.display().to_string(),
                "card": ModelCard::read(&ModelCard::path_for(p))
                    .ok()
                    .and_then(|c| serde_json::to_value(c).ok()),
            })),
        }),
        validation: s
            .history
            .iter()
            .map(|r| serde_json::to_value(r).unwrap_or_default())
            .collect(),
    };
    let card_path = ModelCard::path_for(&a.out);
    std::fs::write(&card_path, card.to_json())
        .with_context(|| format!("cannot write {}", card_path.display()))?;
    println!(
        "wrote {} (best epoch {}, val loss {:.4}) and {}",
        a.out.display(),
        s.best_epoch + 1,
        s.best_val_loss,
        card_path.display()
    );
    Ok(())
}

/// The command line as typed, for the model card.
pub fn command_line() -> String {
    let args: Vec<String> = std::env::args().skip(1).collect();
    format!("mocomp {}", args.join(" "))
}
