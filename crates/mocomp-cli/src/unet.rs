//! The UNet segmenter for the binary (cargo feature `unet`, on by default).
//! Without the feature, asking for it is a clear error.

use mocomp_experiment::{BuiltinSegmenters, ExperimentError, SegmenterConfig, SegmenterFactory};
use mocomp_perception::Segmenter;

/// The shipped Table I model's file name.
#[cfg(feature = "unet")]
pub const SHIPPED_FILE: &str = "unet-table1.safetensors";

/// The shipped Table I model in this crate's source tree (used when it is
/// still there; the binary also carries a copy).
#[cfg(feature = "unet")]
pub const SHIPPED_MODEL: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../models/unet-table1.safetensors"
);

/// Where the default model comes from.
#[cfg(feature = "unet")]
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum ModelSource {
    File(std::path::PathBuf),
    /// The copy compiled into the binary.
    Embedded,
}

#[cfg(feature = "unet")]
impl std::fmt::Display for ModelSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ModelSource::File(p) => write!(f, "{}", p.display()),
            ModelSource::Embedded => write!(f, "the {SHIPPED_FILE} built into mocomp"),
        }
    }
}

/// Finds the default model, in this order: `$MOCOMP_MODEL` (a weights file),
/// `$MOCOMP_MODEL_DIR/unet-table1.safetensors`, next to the binary
/// (`<exe dir>/unet-table1.safetensors`,
/// `<exe dir>/../share/mocomp/models/unet-table1.safetensors`), the source
/// tree's `models/` (`source_tree`), and last the copy built into the
/// binary (`MOCOMP_MODEL=builtin` asks for it directly). A variable
/// that is set must name something that exists (a typo is an error, not a
/// silent fallback); the error lists where it looked.
#[cfg(feature = "unet")]
pub fn find_shipped_model(
    env: &dyn Fn(&str) -> Option<String>,
    exe: Option<&std::path::Path>,
    source_tree: Option<&std::path::Path>,
) -> Result<ModelSource, String> {
    use std::path::{Path, PathBuf};
    let set = |k: &str| env(k).filter(|v| !v.is_empty());
    if let Some(f) = set("MOCOMP_MODEL") {
        if f == "builtin" {
            return Ok(ModelSource::Embedded);
        }
        let p = PathBuf::from(&f);
        return if p.is_file() {
            Ok(ModelSource::File(p))
        } else {
            Err(format!(
                "MOCOMP_MODEL={f}: no such weights file (unset it to use the shipped model)"
            ))
        };
    }
    if let Some(d) = set("MOCOMP_MODEL_DIR") {
        let p = Path::new(&d).join(SHIPPED_FILE);
        return if p.is_file() {
            Ok(ModelSource::File(p))
        } else {
            Err(format!(
                "MOCOMP_MODEL_DIR={d}: looked for {} and found nothing (unset it to use the \
                 shipped model)",
                p.display()
            ))
        };
    }
    let mut candidates = Vec::new();
    if let Some(dir) = exe.and_then(Path::parent) {
        candidates.push(dir.join(SHIPPED_FILE));
        candidates.push(dir.join("../share/mocomp/models").join(SHIPPED_FILE));
    }
    candidates.extend(source_tree.map(Path::to_path_buf));
    Ok(candidates
        .into_iter()
        .find(|p| p.is_file())
        .map_or(ModelSource::Embedded, ModelSource::File))
}

#[cfg(feature = "unet")]
mod imp {
    use super::*;
    use mocomp_experiment::UnetMode;
    use mocomp_unet::{InferenceMode, ModelCard, Unet, UnetConfig, UnetSegmenter};
    use std::collections::HashMap;
    use std::path::PathBuf;
    use std::sync::Mutex;

    /// Loaded nets by (file, architecture), so many runs load a model once.
    #[derive(Default)]
    pub struct CliSegmenters {
        cache: Mutex<HashMap<(ModelSource, String), (Unet, UnetConfig)>>,
    }

    fn cfg_err(e: impl std::fmt::Display) -> ExperimentError {
        ExperimentError::Config(e.to_string())
    }

    /// The weights and architecture a config names (no model: the shipped
    /// one, found by [`find_shipped_model`]).
    pub fn resolve(
        model: Option<&str>,
        arch: Option<&str>,
    ) -> Result<(ModelSource, UnetConfig), ExperimentError> {
        let src = match model {
            Some(m) => {
                let p = PathBuf::from(m);
                if !p.is_file() {
                    return Err(cfg_err(format!("UNet weights {m} not found")));
                }
                ModelSource::File(p)
            }
            None => {
                let src = find_shipped_model(
                    &|k| std::env::var(k).ok(),
                    std::env::current_exe().ok().as_deref(),
                    Some(std::path::Path::new(SHIPPED_MODEL)),
                )
                .map_err(|e| cfg_err(format!("the UNet model: {e}")))?;
                // Say once which copy runs (stderr: stdout may be data).
                static SAID: std::sync::Once = std::sync::Once::new();
                SAID.call_once(|| eprintln!("UNet model: {src}"));
                src
            }
        };
        let cfg = match (arch, &src) {
            (Some(a), _) => UnetConfig::preset(a).map_err(cfg_err)?,
            (None, ModelSource::Embedded) => {
                ModelCard::from_json(EMBEDDED_CARD, "the built-in model card")
                    .map_err(cfg_err)?
                    .architecture
            }
            (None, ModelSource::File(path)) => {
                let card = ModelCard::path_for(path);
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
        Ok((src, cfg))
    }

    /// The shipped weights and card, built into the binary (the last place
    /// the default model is looked for).
    static EMBEDDED_WEIGHTS: &[u8] = include_bytes!(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../models/unet-table1.safetensors"
    ));
    static EMBEDDED_CARD: &str = include_str!(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../models/unet-table1.json"
    ));

    pub fn load(src: &ModelSource, cfg: &UnetConfig) -> Result<Unet, ExperimentError> {
        let sd = match src {
            ModelSource::File(path) => mocomp_unet::read_state_dict(path),
            ModelSource::Embedded => {
                mocomp_unet::state_dict_from_bytes(EMBEDDED_WEIGHTS, &src.to_string())
            }
        }
        .map_err(cfg_err)?;
        Unet::from_state_dict(cfg, &sd, &mocomp_unet::cpu())
            .map_err(|e| cfg_err(format!("{src}: {e}")))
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
            let (src, ucfg) = resolve(model.as_deref(), arch.as_deref())?;
            let key = (src.clone(), format!("{ucfg:?}"));
            let net = {
                let mut cache = self.cache.lock().map_err(|_| {
                    ExperimentError::SegmenterSetup("the model cache is poisoned".into())
                })?;
                match cache.get(&key) {
                    Some((n, _)) => n.clone(),
                    None => {
                        let n = load(&src, &ucfg)?;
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

#[cfg(all(test, feature = "unet"))]
mod tests {
    use super::*;
    use std::path::Path;

    fn env<'a>(vars: &'a [(&'a str, &'a str)]) -> impl Fn(&str) -> Option<String> + 'a {
        move |k| {
            vars.iter()
                .find(|(n, _)| *n == k)
                .map(|(_, v)| v.to_string())
        }
    }

    #[test]
    fn the_default_model_is_looked_for_in_order_and_ends_built_in() {
        let d = std::env::temp_dir().join(format!("mocomp-model-lookup-{}", std::process::id()));
        let share = d.join("share/mocomp/models");
        let bin = d.join("bin");
        std::fs::create_dir_all(&share).unwrap();
        std::fs::create_dir_all(&bin).unwrap();
        let exe = bin.join("mocomp");
        let tree = Path::new(SHIPPED_MODEL);
        let find = |vars: &[(&str, &str)], tree: Option<&Path>| {
            find_shipped_model(&env(vars), Some(&exe), tree)
        };
        // Nothing anywhere: the built-in copy.
        assert_eq!(find(&[], None), Ok(ModelSource::Embedded));
        // The source tree, then next to the binary, which wins.
        assert_eq!(find(&[], Some(tree)), Ok(ModelSource::File(tree.into())));
        std::fs::write(share.join(SHIPPED_FILE), b"w").unwrap();
        let shared = bin.join("../share/mocomp/models").join(SHIPPED_FILE);
        assert_eq!(find(&[], Some(tree)), Ok(ModelSource::File(shared)));
        std::fs::write(bin.join(SHIPPED_FILE), b"w").unwrap();
        let beside = bin.join(SHIPPED_FILE);
        assert_eq!(find(&[], Some(tree)), Ok(ModelSource::File(beside.clone())));
        // The variables come first; a wrong one is an error naming it.
        let dir = d.to_str().unwrap();
        let e = find(&[("MOCOMP_MODEL_DIR", dir)], Some(tree)).unwrap_err();
        assert!(
            e.contains("MOCOMP_MODEL_DIR") && e.contains(SHIPPED_FILE),
            "{e}"
        );
        let share_s = share.to_str().unwrap();
        assert_eq!(
            find(&[("MOCOMP_MODEL_DIR", share_s)], Some(tree)),
            Ok(ModelSource::File(share.join(SHIPPED_FILE)))
        );
        let f = beside.to_str().unwrap();
        assert_eq!(
            find(&[("MOCOMP_MODEL", f), ("MOCOMP_MODEL_DIR", share_s)], None),
            Ok(ModelSource::File(beside.clone()))
        );
        let e = find(&[("MOCOMP_MODEL", "/no/such.safetensors")], None).unwrap_err();
        assert!(e.contains("MOCOMP_MODEL=/no/such.safetensors"), "{e}");
        assert_eq!(
            find(&[("MOCOMP_MODEL", "builtin")], Some(tree)),
            Ok(ModelSource::Embedded)
        );
        // Empty variables count as unset.
        assert_eq!(
            find(&[("MOCOMP_MODEL", ""), ("MOCOMP_MODEL_DIR", "")], None),
            Ok(ModelSource::File(beside))
        );
        let _ = std::fs::remove_dir_all(&d);
    }
}
