//! The UNet segmenter for the binary (cargo feature `unet`, on by default).
//! Without the feature, asking for it is a clear error.

use mocomp_experiment::{BuiltinSegmenters, ExperimentError, SegmenterConfig, SegmenterFactory};
use mocomp_perception::Segmenter;

/// The shipped Table I model, relative to this crate's sources.
#[cfg(feature = "unet")]
pub const SHIPPED_MODEL: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../models/unet-table1.safetensors"
);

#[cfg(feature = "unet")]
mod imp {
    use super::*;
    use mocomp_experiment::UnetMode;
    use mocomp_unet::{InferenceMode, ModelCard, Unet, UnetConfig, UnetSegmenter};
    use std::collections::HashMap;
    use std::path::{Path, PathBuf};
    use std::sync::Mutex;

    /// Loaded nets by (file, architecture), so many runs load a model once.
    #[derive(Default)]
    pub struct CliSegmenters {
        cache: Mutex<HashMap<(PathBuf, String), (Unet, UnetConfig)>>,
    }

    fn cfg_err(e: impl std::fmt::Display) -> ExperimentError {
        ExperimentError::Config(e.to_string())
    }

    /// The weights and architecture a config names.
    pub fn resolve(
        model: Option<&str>,
        arch: Option<&str>,
    ) -> Result<(PathBuf, UnetConfig), ExperimentError> {
        let path = PathBuf::from(model.unwrap_or(SHIPPED_MODEL));
        if !path.is_file() {
            return Err(cfg_err(format!(
                "UNet weights {} not found{}",
                path.display(),
                if model.is_none() {
                    " (the shipped model; pass --model FILE)"
                } else {
                    ""
                }
            )));
        }
        let cfg = match arch {
            Some(a) => UnetConfig::preset(a).map_err(cfg_err)?,
            None => {
                let card = ModelCard::path_for(&path);
                if card.is_file() {
                    ModelCard::read(&card).map_err(cfg_err)?.architecture
                } else {
                    return Err(cfg_err(format!(
                        "no model card {} next to the weights: pass --arch (table1, authors)",
                        card.display()
                    )));
                }
            }
        };
        Ok((path, cfg))
    }

    pub fn load(path: &Path, cfg: &UnetConfig) -> Result<Unet, ExperimentError> {
        let sd = mocomp_unet::read_state_dict(path).map_err(cfg_err)?;
        Unet::from_state_dict(cfg, &sd, &mocomp_unet::cpu())
            .map_err(|e| cfg_err(format!("{}: {e}", path.display())))
    }

    impl SegmenterFactory for CliSegmenters {
        fn make(
            &self,
            cfg: &SegmenterConfig,
            seed: u64,
        ) -> Result<Box<dyn Segmenter>, ExperimentError> {
            let SegmenterConfig::Unet { model, arch, mode } = cfg else {
                return BuiltinSegmenters.make(cfg, seed);
            };
            let (path, ucfg) = resolve(model.as_deref(), arch.as_deref())?;
            let key = (path.clone(), format!("{ucfg:?}"));
            let net = {
                let mut cache = self.cache.lock().map_err(|_| {
                    ExperimentError::SegmenterSetup("the model cache is poisoned".into())
                })?;
                match cache.get(&key) {
                    Some((n, _)) => n.clone(),
                    None => {
                        let n = load(&path, &ucfg)?;
                        cache.insert(key, (n.clone(), ucfg.clone()));
                        n
                    }
                }
            };
            let m = match mode {
                UnetMode::Realtime => InferenceMode::REALTIME,
                UnetMode::Full => InferenceMode::Full,
                UnetMode::Band => InferenceMode::Realtime {
                    band_rows: 352,
                    rows_above: 160,
                    decimate: 1,
                    refine_tip: false,
                    refine_ilm: false,
                },
            };
            Ok(Box::new(UnetSegmenter::new(net, ucfg, m).map_err(cfg_err)?))
        }
    }

    pub fn factory() -> &'static dyn SegmenterFactory {
        static F: std::sync::OnceLock<CliSegmenters> = std::sync::OnceLock::new();
        F.get_or_init(CliSegmenters::default)
    }
}

#[cfg(feature = "unet")]
pub use imp::factory;

#[cfg(not(feature = "unet"))]
pub fn factory() -> &'static dyn SegmenterFactory {
    struct NoUnet;
    impl SegmenterFactory for NoUnet {
        fn make(
            &self,
            cfg: &SegmenterConfig,
            seed: u64,
        ) -> Result<Box<dyn Segmenter>, ExperimentError> {
            if matches!(cfg, SegmenterConfig::Unet { .. }) {
                return Err(ExperimentError::Config(
                    "this mocomp was built without the `unet` feature; rebuild with `--features unet`"
                        .into(),
                ));
            }
            BuiltinSegmenters.make(cfg, seed)
        }
    }
    &NoUnet
}
