//! Settings the commands share: the experiment a name or file gives, the
//! segmenter and controller flags over it, the recording's B-scan policy.

use crate::{unet, user, CtrlArg, SegArg, SegOpts, UnetModeArg};
use anyhow::Result;
use clap::ValueEnum;
use mocomp_experiment::{
    presets, ControllerConfig, ExperimentConfig, ExperimentError, SegmenterConfig,
    SegmenterFactory, UnetMode,
};
use std::path::Path;

/// `--record-bscans`: which B-scans a recording stores.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub(crate) enum BscansArg {
    All,
    OnePerScan,
    None,
}

impl From<BscansArg> for mocomp_record::BscanPolicy {
    fn from(a: BscansArg) -> Self {
        match a {
            BscansArg::All => mocomp_record::BscanPolicy::All,
            BscansArg::OnePerScan => mocomp_record::BscanPolicy::OnePerScan,
            BscansArg::None => mocomp_record::BscanPolicy::None,
        }
    }
}

/// The segmenter `opts` selects, starting from `current` (the config's).
pub(crate) fn segmenter_config(
    opts: &SegOpts,
    current: SegmenterConfig,
) -> Result<SegmenterConfig> {
    let mut cfg = match opts.segmenter {
        None => current,
        Some(SegArg::Classical) => SegmenterConfig::Classical,
        Some(SegArg::Oracle) => match current {
            c @ SegmenterConfig::Oracle { .. } => c,
            _ => SegmenterConfig::Oracle { error_rate: 0.0 },
        },
        Some(SegArg::Unet) => match current {
            c @ SegmenterConfig::Unet { .. } => c,
            _ => SegmenterConfig::Unet {
                model: None,
                arch: None,
                mode: UnetMode::default(),
            },
        },
    };
    match &mut cfg {
        SegmenterConfig::Oracle { error_rate } => {
            if let Some(r) = opts.error_rate {
                *error_rate = r;
            }
        }
        _ if opts.error_rate.is_some() => {
            return Err(user("--error-rate applies to the oracle segmenter only"))
        }
        _ => {}
    }
    match &mut cfg {
        SegmenterConfig::Unet { model, arch, mode } => {
            if opts.model.is_some() {
                model.clone_from(&opts.model);
            }
            if opts.arch.is_some() {
                arch.clone_from(&opts.arch);
            }
            if let Some(m) = opts.unet_mode {
                *mode = match m {
                    UnetModeArg::Realtime => UnetMode::Realtime,
                    UnetModeArg::Full => UnetMode::Full,
                    UnetModeArg::Band => UnetMode::Band,
                };
            }
        }
        _ if opts.model.is_some() || opts.arch.is_some() || opts.unet_mode.is_some() => {
            return Err(user(
                "--model, --arch and --unet-mode apply to --segmenter unet only",
            ))
        }
        _ => {}
    }
    Ok(cfg)
}

/// Applies the segmenter options to a config.
pub(crate) fn apply_segmenter(cfg: &mut ExperimentConfig, opts: &SegOpts) -> Result<()> {
    cfg.segmenter = segmenter_config(opts, cfg.segmenter.clone())?;
    Ok(())
}

/// The segmenters this binary can build (the UNet with the `unet` feature).
pub(crate) fn segmenters() -> &'static dyn SegmenterFactory {
    unet::factory()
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
