//! Label post-processing for a segmentation net that sees a band of rows
//! and every `decimate`-th A-scan (the UNet's real-time mode in
//! `mocomp-unet`): where the input window sits ([`Window`],
//! [`realtime_window`]), and how the sampled label columns become a label
//! map at every A-scan ([`refine_decimated_labels`]). Pure functions on
//! B-scans, label maps and logit planes; no network code.

mod layers;
mod needle;
mod window;

pub use layers::{interpolate_layers, refine_ilm_edge, subrow_top, LayerTops, ILM_REFINE_ROWS};
pub use needle::refine_needle;
pub use window::{fill_window, realtime_window, source_col, surface_tops, Window};

use mocomp_core::{BScan, LabelMap};

/// Completes a decimated label map (the net's label columns already copied
/// to the A-scans they stand for) from its B-scan `img`, window `w` and
/// the sampled columns' sub-row layer tops (`tops`, one per input column),
/// in this order: layers interpolated between the samples
/// ([`interpolate_layers`]), the needle redrawn ([`refine_needle`]), then,
/// if `refine_ilm`, the ILM placed on the image's edge
/// ([`refine_ilm_edge`]), which leaves A-scans with the needle just above
/// the ILM alone and so must see the redrawn needle.
pub fn refine_decimated_labels(
    img: &BScan,
    w: &Window,
    tops: &[LayerTops],
    refine_ilm: bool,
    lab: &mut LabelMap,
) {
    interpolate_layers(w, tops, lab);
    refine_needle(img, w, lab);
    if refine_ilm {
        refine_ilm_edge(img, lab);
    }
}
