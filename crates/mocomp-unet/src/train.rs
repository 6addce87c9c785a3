//! Training: cross-entropy + soft Dice (the authors trained with Dice or
//! Dice+Focal, `../shared/reference/authors-setup.md`), Adam, validation
//! per epoch, checkpoint/resume and early stopping.
//!
//! The master weights and Adam's moments live in plain `StateDict`s keyed by
//! MONAI names, so a checkpoint is two safetensors files and a JSON, resume
//! is exact (the data of step `s` of epoch `e` is a pure function of the
//! seed, `e` and `s`), and nothing depends on burn's record format.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use burn::tensor::activation::log_softmax;
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::weights::{for_each_param, ParamRef};
use crate::{
    read_state_dict, safetensors_bytes, RawTensor, StateDict, Unet, UnetConfig, UnetError,
};

/// A batch of single-channel images and their label maps, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    pub n: usize,
    pub rows: usize,
    pub cols: usize,
    /// Raw intensities (0..255) as f32, `n * rows * cols`.
    pub x: Vec<f32>,
    /// Labels 0..out_channels, `n * rows * cols`.
    pub y: Vec<u8>,
}

impl Batch {
    fn check(&self, classes: usize, multiple: usize) -> Result<(), UnetError> {
        let len = self.n * self.rows * self.cols;
        if self.n == 0 || self.x.len() != len || self.y.len() != len {
            return Err(UnetError::Train(format!(
                "batch of {} x {} x {} with {} pixels and {} labels",
                self.n,
                self.rows,
                self.cols,
                self.x.len(),
                self.y.len()
            )));
        }
        if !self.rows.is_multiple_of(multiple) || !self.cols.is_multiple_of(multiple) {
            return Err(UnetError::Train(format!(
                "batch images are {} x {}; both must be multiples of {multiple}",
                self.rows, self.cols
            )));
        }
        if let Some(bad) = self.y.iter().find(|&&v| v as usize >= classes) {
            return Err(UnetError::Train(format!(
                "label {bad} outside 0..{classes}"
            )));
        }
        if self.x.iter().any(|v| !v.is_finite()) {
            return Err(UnetError::Train("non-finite pixel in batch".into()));
        }
        Ok(())
    }
}

/// Where training batches come from. Batches must be a pure function of
/// `(epoch, step)` so a resumed run sees the same data.
pub trait TrainData {
    fn train_batch(&mut self, epoch: usize, step: usize) -> Result<Batch, UnetError>;
    /// The fixed validation set.
    fn validation(&mut self) -> Result<Vec<Batch>, UnetError>;
    /// One line for the model card.
    fn describe(&self) -> String;
}

/// Training settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub architecture: UnetConfig,
    pub seed: u64,
    pub epochs: usize,
    pub steps_per_epoch: usize,
    pub learning_rate: f64,
    /// Weight of the soft Dice term next to cross-entropy.
    pub dice_weight: f64,
    /// Stop after this many epochs without a better validation loss.
    pub patience: usize,
}

impl TrainConfig {
    pub fn validate(&self) -> Result<(), UnetError> {
        self.architecture.validate()?;
        let bad = |m: &str| Err(UnetError::Config(m.to_string()));
        if self.epochs == 0 || self.steps_per_epoch == 0 {
            return bad("epochs and steps_per_epoch must be at least 1");
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return bad("learning_rate must be a positive number");
        }
        if !(self.dice_weight.is_finite() && self.dice_weight >= 0.0) {
            return bad("dice_weight must be a non-negative number");
        }
        Ok(())
    }
}

/// Validation figures of one epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochReport {
    pub epoch: usize,
    pub train_loss: f64,
    pub val_loss: f64,
    /// Dice per class: needle, ILM, RPE (null where a class is absent).
    #[serde(with = "nan_null")]
    pub val_dice: [f64; 3],
    /// Median absolute top-surface row error per class (needle, ILM, RPE)
    /// over columns where both have it.
    #[serde(with = "nan_null")]
    pub val_surface_median_rows: [f64; 3],
    #[serde(with = "nan_null")]
    pub val_surface_p95_rows: [f64; 3],
}

/// Validation loss, Dice, surface median and p95 (needle, ILM, RPE).
pub type ValFigures = (f64, [f64; 3], [f64; 3], [f64; 3]);

/// JSON has no NaN: undefined figures are written as null and read back.
mod nan_null {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};
    pub fn serialize<S: Serializer>(v: &[f64; 3], s: S) -> Result<S::Ok, S::Error> {
        let o: [Option<f64>; 3] = v.map(|x| x.is_finite().then_some(x));
        o.serialize(s)
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 3], D::Error> {
        let o = <[Option<f64>; 3]>::deserialize(d)?;
        Ok(o.map(|x| x.unwrap_or(f64::NAN)))
    }
}

/// Progress of a run, as saved in a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    pub config: TrainConfig,
    /// Epochs completed.
    pub epochs_done: usize,
    pub adam_t: u64,
    pub best_val_loss: f64,
    pub best_epoch: usize,
    pub history: Vec<EpochReport>,
    pub stopped_early: bool,
}

/// The trainer.
pub struct Trainer {
    pub state: TrainState,
    weights: StateDict,
    best: StateDict,
    m: StateDict,
    v: StateDict,
    device: Device,
}

const B1: f64 = 0.9;
const B2: f64 = 0.999;
const EPS: f64 = 1e-8;

fn zeros_like(sd: &StateDict) -> StateDict {
    sd.iter()
        .map(|(k, t)| {
            (
                k.clone(),
                RawTensor {
                    shape: t.shape.clone(),
                    data: vec![0.0; t.data.len()],
                },
            )
        })
        .collect()
}

/// PyTorch's default initialisation, drawn from our own seeded generator
/// (burn's is process-global, so parallel runs would race on it): conv and
/// transposed-conv weights and biases U(-b, b) with b = 1/sqrt(fan_in),
/// fan_in = size(1) * k * k; PReLU slopes 0.25.
pub fn init_weights(shapes: &StateDict, seed: u64) -> StateDict {
    let mut rng = mocomp_core::Rng::derive(seed, "unet-init");
    let mut out = StateDict::new();
    for (k, t) in shapes {
        let data = if k.ends_with(".adn.A.weight") {
            vec![0.25; t.data.len()]
        } else {
            let wshape = if k.ends_with(".bias") {
                let wk = format!("{}.weight", k.trim_end_matches(".bias"));
                shapes.get(&wk).map(|w| w.shape.clone()).unwrap_or_default()
            } else {
                t.shape.clone()
            };
            let fan_in: usize = wshape.iter().skip(1).product::<usize>().max(1);
            let b = 1.0 / (fan_in as f64).sqrt();
            (0..t.data.len()).map(|_| rng.range(-b, b) as f32).collect()
        };
        out.insert(
            k.clone(),
            RawTensor {
                shape: t.shape.clone(),
                data,
            },
        );
    }
    out
}

fn prefixed(sd: &StateDict, p: &str) -> StateDict {
    sd.iter()
        .map(|(k, t)| (format!("{p}{k}"), t.clone()))
        .collect()
}

fn unprefixed(sd: &StateDict, p: &str) -> StateDict {
    sd.iter()
        .filter_map(|(k, t)| k.strip_prefix(p).map(|k| (k.to_string(), t.clone())))
        .collect()
}

impl Trainer {
    /// A new run from a fresh initialisation (seeded) or given weights.
    pub fn new(config: TrainConfig, init: Option<StateDict>) -> Result<Self, UnetError> {
        config.validate()?;
        let plain = crate::cpu();
        let weights = match init {
            Some(sd) => Unet::from_state_dict(&config.architecture, &sd, &plain)?.to_state_dict(),
            None => init_weights(
                &Unet::new(&config.architecture, &plain)?.to_state_dict(),
                config.seed,
            ),
        };
        Ok(Self {
            m: zeros_like(&weights),
            v: zeros_like(&weights),
            best: weights.clone(),
            weights,
            state: TrainState {
                config,
                epochs_done: 0,
                adam_t: 0,
                best_val_loss: f64::INFINITY,
                best_epoch: 0,
                history: Vec::new(),
                stopped_early: false,
            },
            device: crate::cpu().autodiff(),
        })
    }

    /// Files of a checkpoint in `dir`.
    fn files(dir: &Path) -> (PathBuf, PathBuf) {
        (
            dir.join("checkpoint.safetensors"),
            dir.join("checkpoint.json"),
        )
    }

    /// Writes weights, best weights, Adam moments and state (each file
    /// written to a temporary name, then renamed: a kill never leaves a
    /// half-written checkpoint).
    pub fn save_checkpoint(&self, dir: &Path) -> Result<(), UnetError> {
        let io = |p: &Path, e: std::io::Error| UnetError::Io {
            path: p.display().to_string(),
            msg: e.to_string(),
        };
        std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        let (st, js) = Self::files(dir);
        let mut all = prefixed(&self.weights, "w.");
        all.extend(prefixed(&self.best, "best."));
        all.extend(prefixed(&self.m, "m."));
        all.extend(prefixed(&self.v, "v."));
        let bytes = safetensors_bytes(&all, None)?;
        let json = serde_json::to_string_pretty(&self.state)
            .map_err(|e| UnetError::Train(e.to_string()))?;
        for (p, b) in [(&st, bytes), (&js, json.into_bytes())] {
            let tmp = p.with_extension("tmp");
            std::fs::write(&tmp, b).map_err(|e| io(&tmp, e))?;
            std::fs::rename(&tmp, p).map_err(|e| io(p, e))?;
        }
        Ok(())
    }

    /// Resumes from a checkpoint written by [`Trainer::save_checkpoint`].
    pub fn resume(dir: &Path) -> Result<Self, UnetError> {
        let (st, js) = Self::files(dir);
        let text = std::fs::read_to_string(&js).map_err(|e| UnetError::Io {
            path: js.display().to_string(),
            msg: e.to_string(),
        })?;
        let state: TrainState = serde_json::from_str(&text).map_err(|e| UnetError::Io {
            path: js.display().to_string(),
            msg: format!("bad checkpoint state: {e}"),
        })?;
        let all = read_state_dict(&st)?;
        let mut t = Self::new(state.config.clone(), Some(unprefixed(&all, "w.")))?;
        for (name, dst) in [("best.", &mut t.best), ("m.", &mut t.m), ("v.", &mut t.v)] {
            let sd = unprefixed(&all, name);
            if sd.len() != t.weights.len() {
                return Err(UnetError::Io {
                    path: st.display().to_string(),
                    msg: format!("checkpoint lacks the `{name}` tensors"),
                });
            }
            *dst = sd;
        }
        t.state = state;
        Ok(t)
    }

    /// The current weights (after the last step).
    pub fn weights(&self) -> &StateDict {
        &self.weights
    }

    /// The weights of the best validation epoch.
    pub fn best_weights(&self) -> &StateDict {
        &self.best
    }

    fn net(&self, device: &Device) -> Result<Unet, UnetError> {
        Unet::from_state_dict(&self.state.config.architecture, &self.weights, device)
    }

    /// Loss of a batch on `net` (CE + dice_weight * (1 - mean soft Dice)).
    fn loss(&self, net: &Unet, b: &Batch, device: &Device) -> (Tensor<1>, Tensor<4>) {
        let k = self.state.config.architecture.out_channels;
        let (n, h, w) = (b.n, b.rows, b.cols);
        let x = Tensor::<4>::from_data(TensorData::new(b.x.clone(), [n, 1, h, w]), device);
        let mut oh = vec![0f32; n * k * h * w];
        let plane = h * w;
        for (i, &l) in b.y.iter().enumerate() {
            let (bi, p) = (i / plane, i % plane);
            oh[(bi * k + l as usize) * plane + p] = 1.0;
        }
        let onehot = Tensor::<4>::from_data(TensorData::new(oh, [n, k, h, w]), device);
        let logits = net.forward(x);
        let logp = log_softmax(logits.clone(), 1);
        let ce = (onehot.clone() * logp.clone()).sum_dim(1).mean().neg();
        let p = logp.exp();
        let inter = (p.clone() * onehot.clone())
            .sum_dim(0)
            .sum_dim(2)
            .sum_dim(3);
        let denom = (p.sum_dim(0).sum_dim(2).sum_dim(3)) + onehot.sum_dim(0).sum_dim(2).sum_dim(3);
        let dice = ((inter * 2.0 + 1.0) / (denom + 1.0)).mean();
        let loss = ce + (dice.neg() + 1.0) * self.state.config.dice_weight;
        (loss, logits)
    }

    /// One Adam step on a batch; returns the loss.
    pub fn step(&mut self, b: &Batch) -> Result<f64, UnetError> {
        let cfg = &self.state.config.architecture;
        b.check(cfg.out_channels, cfg.size_multiple())?;
        let device = self.device.clone();
        let net = self.net(&device)?;
        let (loss, _) = self.loss(&net, b, &device);
        let lv = scalar(loss.clone())?;
        if !lv.is_finite() {
            return Err(UnetError::Train(format!("loss became {lv}")));
        }
        let grads = loss.backward();
        self.state.adam_t += 1;
        let t = self.state.adam_t as f64;
        let lr = self.state.config.learning_rate;
        let (c1, c2) = (1.0 - B1.powf(t), 1.0 - B2.powf(t));
        let mut err = None;
        let mut gmap: HashMap<String, Vec<f32>> = HashMap::new();
        for_each_param(&net, &mut |key, p| {
            let g = match p {
                ParamRef::W4(p) => p.val().grad(&grads).map(|g| g.into_data()),
                ParamRef::W1(p) => p.val().grad(&grads).map(|g| g.into_data()),
            };
            match g.map(|d| d.convert::<f32>().try_into_vec::<f32>()) {
                Some(Ok(v)) => {
                    gmap.insert(key, v);
                }
                Some(Err(e)) => err = Some(UnetError::Train(format!("{key}: {e:?}"))),
                None => err = Some(UnetError::Train(format!("no gradient for `{key}`"))),
            }
        });
        if let Some(e) = err {
            return Err(e);
        }
        for (key, w) in self.weights.iter_mut() {
            let g = gmap
                .get(key)
                .ok_or_else(|| UnetError::Train(format!("no gradient for `{key}`")))?;
            let (m, v) = (
                &mut self
                    .m
                    .get_mut(key)
                    .ok_or_else(|| UnetError::Train(key.clone()))?
                    .data,
                &mut self
                    .v
                    .get_mut(key)
                    .ok_or_else(|| UnetError::Train(key.clone()))?
                    .data,
            );
            for i in 0..w.data.len() {
                let gi = g[i] as f64;
                let mi = B1 * m[i] as f64 + (1.0 - B1) * gi;
                let vi = B2 * v[i] as f64 + (1.0 - B2) * gi * gi;
                m[i] = mi as f32;
                v[i] = vi as f32;
                let upd = lr * (mi / c1) / ((vi / c2).sqrt() + EPS);
                w.data[i] = (w.data[i] as f64 - upd) as f32;
            }
        }
        Ok(lv)
    }

    /// Loss and figures on the validation batches with the current weights.
    pub fn validate(&self, val: &[Batch]) -> Result<ValFigures, UnetError> {
        let device = crate::cpu();
        let net = self.net(&device)?;
        let k = self.state.config.architecture.out_channels;
        let (mut loss_sum, mut n) = (0.0, 0usize);
        let mut inter = [0u64; 3];
        let mut sums = [0u64; 3];
        let mut errs: [Vec<f64>; 3] = Default::default();
        for b in val {
            b.check(k, self.state.config.architecture.size_multiple())?;
            let (loss, logits) = self.loss(&net, b, &device);
            loss_sum += scalar(loss)? * b.n as f64;
            n += b.n;
            let lg = logits
                .into_data()
                .try_into_vec::<f32>()
                .map_err(|e| UnetError::Train(format!("{e:?}")))?;
            let plane = b.rows * b.cols;
            let mut pred = vec![0u8; b.n * plane];
            for (i, pv) in pred.iter_mut().enumerate() {
                let (bi, p) = (i / plane, i % plane);
                let mut best = (0usize, f32::NEG_INFINITY);
                for c in 0..k {
                    let v = lg[(bi * k + c) * plane + p];
                    if v > best.1 {
                        best = (c, v);
                    }
                }
                *pv = best.0 as u8;
            }
            for (a, t) in pred.iter().zip(&b.y) {
                for c in 0..3u8 {
                    let (pa, pt) = (*a == c + 1, *t == c + 1);
                    inter[c as usize] += (pa && pt) as u64;
                    sums[c as usize] += pa as u64 + pt as u64;
                }
            }
            for bi in 0..b.n {
                for col in 0..b.cols {
                    for c in 0..3u8 {
                        let top = |lab: &[u8]| {
                            (0..b.rows).find(|&r| lab[bi * plane + r * b.cols + col] == c + 1)
                        };
                        if let (Some(p), Some(t)) = (top(&pred), top(&b.y)) {
                            errs[c as usize].push((p as f64 - t as f64).abs());
                        }
                    }
                }
            }
        }
        let dice = std::array::from_fn(|c| {
            if sums[c] == 0 {
                f64::NAN
            } else {
                2.0 * inter[c] as f64 / sums[c] as f64
            }
        });
        let q = |v: &mut Vec<f64>, p: f64| {
            if v.is_empty() {
                return f64::NAN;
            }
            v.sort_by(|a, b| a.total_cmp(b));
            v[((v.len() - 1) as f64 * p).round() as usize]
        };
        let med = std::array::from_fn(|c| q(&mut errs[c].clone(), 0.5));
        let p95 = std::array::from_fn(|c| q(&mut errs[c], 0.95));
        Ok((loss_sum / n.max(1) as f64, dice, med, p95))
    }

    /// Trains until `epochs` or early stopping, checkpointing after each
    /// epoch into `checkpoint_dir` (when given). `progress(epoch, step,
    /// loss)` is called after every step; `on_epoch` after each validation.
    pub fn train(
        &mut self,
        data: &mut dyn TrainData,
        checkpoint_dir: Option<&Path>,
        progress: &mut dyn FnMut(usize, usize, f64),
        on_epoch: &mut dyn FnMut(&EpochReport),
    ) -> Result<(), UnetError> {
        let val = data.validation()?;
        while self.state.epochs_done < self.state.config.epochs && !self.state.stopped_early {
            let epoch = self.state.epochs_done;
            let mut sum = 0.0;
            for step in 0..self.state.config.steps_per_epoch {
                let b = data.train_batch(epoch, step)?;
                let l = self.step(&b)?;
                sum += l;
                progress(epoch, step, l);
            }
            let (val_loss, dice, med, p95) = self.validate(&val)?;
            let rep = EpochReport {
                epoch,
                train_loss: sum / self.state.config.steps_per_epoch as f64,
                val_loss,
                val_dice: dice,
                val_surface_median_rows: med,
                val_surface_p95_rows: p95,
            };
            if val_loss < self.state.best_val_loss {
                self.state.best_val_loss = val_loss;
                self.state.best_epoch = epoch;
                self.best = self.weights.clone();
            } else if epoch - self.state.best_epoch >= self.state.config.patience {
                self.state.stopped_early = true;
            }
            self.state.history.push(rep.clone());
            self.state.epochs_done += 1;
            on_epoch(&rep);
            if let Some(dir) = checkpoint_dir {
                self.save_checkpoint(dir)?;
            }
        }
        Ok(())
    }
}

fn scalar(t: Tensor<1>) -> Result<f64, UnetError> {
    let v = t
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| UnetError::Train(format!("{e:?}")))?;
    v.first()
        .map(|&x| x as f64)
        .ok_or_else(|| UnetError::Train("empty loss".into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tiny synthetic task: a bright band (class 2) over a dark background.
    struct Bands;
    fn band_batch(seed: usize) -> Batch {
        let (n, rows, cols) = (2, 16, 16);
        let mut x = vec![20f32; n * rows * cols];
        let mut y = vec![0u8; n * rows * cols];
        for b in 0..n {
            let top = 3 + (seed * 7 + b * 3) % 8;
            for r in top..top + 4 {
                for c in 0..cols {
                    x[(b * rows + r) * cols + c] = 200.0 + ((r * 13 + c * 7 + seed) % 17) as f32;
                    y[(b * rows + r) * cols + c] = 2;
                }
            }
        }
        Batch {
            n,
            rows,
            cols,
            x,
            y,
        }
    }
    impl TrainData for Bands {
        fn train_batch(&mut self, epoch: usize, step: usize) -> Result<Batch, UnetError> {
            Ok(band_batch(epoch * 100 + step))
        }
        fn validation(&mut self) -> Result<Vec<Batch>, UnetError> {
            Ok(vec![band_batch(999)])
        }
        fn describe(&self) -> String {
            "bands".into()
        }
    }

    fn tiny() -> TrainConfig {
        TrainConfig {
            architecture: UnetConfig {
                channels: vec![4, 8],
                strides: vec![2],
                ..UnetConfig::table1()
            },
            seed: 3,
            epochs: 4,
            steps_per_epoch: 3,
            learning_rate: 1e-2,
            dice_weight: 1.0,
            patience: 10,
        }
    }

    #[test]
    fn training_lowers_the_loss() {
        let mut t = Trainer::new(tiny(), None).unwrap();
        t.train(&mut Bands, None, &mut |_, _, _| {}, &mut |_| {})
            .unwrap();
        let h = &t.state.history;
        assert_eq!(h.len(), 4);
        assert!(h[3].val_loss < h[0].val_loss, "{h:?}");
    }

    #[test]
    fn resume_reaches_the_same_weights_as_an_uninterrupted_run() {
        let dir = std::env::temp_dir().join(format!("mocomp-unet-resume-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut full = Trainer::new(tiny(), None).unwrap();
        full.train(&mut Bands, None, &mut |_, _, _| {}, &mut |_| {})
            .unwrap();
        let mut again = Trainer::new(tiny(), None).unwrap();
        again
            .train(&mut Bands, None, &mut |_, _, _| {}, &mut |_| {})
            .unwrap();
        assert_eq!(
            again.weights(),
            full.weights(),
            "training is not deterministic"
        );
        // Interrupted after two epochs, then resumed from the checkpoint.
        let mut cfg = tiny();
        cfg.epochs = 2;
        let mut part = Trainer::new(cfg, None).unwrap();
        part.train(&mut Bands, Some(&dir), &mut |_, _, _| {}, &mut |_| {})
            .unwrap();
        let mut resumed = Trainer::resume(&dir).unwrap();
        assert_eq!(resumed.state.epochs_done, 2);
        resumed.state.config.epochs = 4;
        resumed
            .train(&mut Bands, Some(&dir), &mut |_, _, _| {}, &mut |_| {})
            .unwrap();
        assert_eq!(resumed.weights(), full.weights());
        // NaN (no needle in this data) != NaN: compare the JSON.
        let js = |h: &Vec<EpochReport>| serde_json::to_string(h).unwrap();
        assert_eq!(js(&resumed.state.history), js(&full.state.history));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn bad_batches_are_rejected() {
        let mut t = Trainer::new(tiny(), None).unwrap();
        let mut b = band_batch(0);
        b.y[0] = 9;
        assert!(t.step(&b).unwrap_err().to_string().contains("label 9"));
        let mut b = band_batch(0);
        b.rows = 15;
        assert!(t.step(&b).is_err());
    }
}
