//! What a sweep is (`sweep.json`): shared by the sweep's runs, tables and
//! plots.

use mocomp_experiment::sweep::{Axis, Design, Point};
use serde::{Deserialize, Serialize};

/// What a sweep is, written to `sweep.json` so shards and merges can
/// check they belong together.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct Header {
    pub(crate) experiments: Vec<String>,
    pub(crate) axes: Vec<Axis>,
    pub(crate) design: Option<Design>,
    pub(crate) points: Vec<Point>,
    pub(crate) seeds: Vec<u64>,
    pub(crate) controller: Option<String>,
    pub(crate) segmenter: String,
    /// The experiments' own values of each axis (the defaults' abscissa).
    pub(crate) base_values: Vec<Option<f64>>,
}

/// An experiment's name without the `paper-` prefix (table columns).
pub(crate) fn short(name: &str) -> &str {
    name.strip_prefix("paper-").unwrap_or(name)
}
