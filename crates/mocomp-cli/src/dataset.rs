//! Labelled B-scans for training: randomised twin scenes, or real scans in
//! the authors' dataset layout (Supervisely: `<session>/img/X.jpg` with
//! `<session>/ann/X.jpg.json`).
//!
//! Polylines become label maps with the twin's convention (mocomp-twin
//! `render.rs`), so both sources train the same thing:
//! - each polyline is interpolated linearly per column; where a polyline
//!   crosses a column more than once (some double back) the topmost row is
//!   its surface;
//! - `ilm`: from the ILM row down to the RPE row (or 8 rows where the RPE
//!   is not annotated in that column);
//! - `rpe`: a band of 8 rows (`RPE_BAND_ROWS`) from the RPE row down;
//! - `tool`: a band of 8 rows (`NEEDLE_BAND_ROWS`) from the needle row down,
//!   drawn last (the needle occludes the tissue under it).
//!   Only the top surface of each class is used downstream, and it is
//!   exactly the polyline.

use anyhow::{Context, Result};
use mocomp_core::{BScan, Label, LabelMap, Rng};
use mocomp_unet::segmenter::{fill_window, realtime_window, Window};
use mocomp_unet::{Batch, TrainData, UnetError};
use serde::Deserialize;
use std::path::{Path, PathBuf};

use crate::user;

const RPE_BAND_ROWS: usize = mocomp_twin::RPE_BAND_ROWS;
const NEEDLE_BAND_ROWS: usize = mocomp_twin::NEEDLE_BAND_ROWS;

#[derive(Deserialize)]
struct Ann {
    size: Size,
    objects: Vec<Obj>,
}
#[derive(Deserialize)]
struct Size {
    height: usize,
    width: usize,
}
#[derive(Deserialize)]
#[serde(rename_all = "camelCase")]
struct Obj {
    class_title: String,
    geometry_type: String,
    points: Points,
}
#[derive(Deserialize)]
struct Points {
    exterior: Vec<[f64; 2]>,
}

/// Topmost row of a polyline at each column (`None` where it does not pass).
fn polyline_rows(points: &[[f64; 2]], width: usize, rows: &mut [Option<f64>]) {
    for seg in points.windows(2) {
        let ([x0, y0], [x1, y1]) = (seg[0], seg[1]);
        let (lo, hi) = (x0.min(x1), x0.max(x1));
        let c0 = lo.ceil().max(0.0) as usize;
        let c1 = (hi.floor() as isize).min(width as isize - 1);
        if c1 < 0 {
            continue;
        }
        for (c, slot) in rows.iter_mut().enumerate().take(c1 as usize + 1).skip(c0) {
            let y = if (x1 - x0).abs() < 1e-9 {
                y0.min(y1)
            } else {
                y0 + (y1 - y0) * (c as f64 - x0) / (x1 - x0)
            };
            *slot = Some(slot.map_or(y, |r: f64| r.min(y)));
        }
    }
}

/// Rasterises a Supervisely annotation into a label map.
pub fn labels_from_annotation(json: &str, source: &str) -> Result<LabelMap> {
    let ann: Ann =
        serde_json::from_str(json).map_err(|e| user(format!("{source}: bad annotation: {e}")))?;
    let (w, h) = (ann.size.width, ann.size.height);
    if w == 0 || h == 0 {
        return Err(user(format!("{source}: annotation size is {w} x {h}")));
    }
    let mut surf = [vec![None; w], vec![None; w], vec![None; w]]; // tool, ilm, rpe
    for o in &ann.objects {
        let k = match o.class_title.as_str() {
            "tool" => 0,
            "ilm" => 1,
            "rpe" => 2,
            other => {
                return Err(user(format!(
                    "{source}: unknown class `{other}` (expected tool, ilm, rpe)"
                )))
            }
        };
        if o.geometry_type != "line" {
            return Err(user(format!(
                "{source}: `{}` is a {}, expected a line (polyline)",
                o.class_title, o.geometry_type
            )));
        }
        if o.points.exterior.iter().flatten().any(|v| !v.is_finite()) {
            return Err(user(format!("{source}: non-finite point")));
        }
        polyline_rows(&o.points.exterior, w, &mut surf[k]);
    }
    let mut lab = LabelMap::zeros(w, h);
    let row = |v: f64| (v.round().max(0.0) as usize).min(h);
    // Three per-column surfaces are read at `c`: an index loop is clearest.
    #[allow(clippy::needless_range_loop)]
    for c in 0..w {
        let a = lab.a_scan_mut(c);
        let rpe = surf[2][c].map(row);
        if let Some(i) = surf[1][c].map(row) {
            let end = rpe.filter(|&r| r > i).unwrap_or((i + RPE_BAND_ROWS).min(h));
            a[i..end].fill(Label::Ilm as u8);
        }
        if let Some(r) = rpe {
            a[r..(r + RPE_BAND_ROWS).min(h)].fill(Label::Rpe as u8);
        }
        if let Some(n) = surf[0][c].map(row) {
            a[n..(n + NEEDLE_BAND_ROWS).min(h)].fill(Label::Needle as u8);
        }
    }
    Ok(lab)
}

/// Image/annotation pairs of a dataset in the authors' layout.
pub fn find_pairs(root: &Path) -> Result<Vec<(PathBuf, PathBuf)>> {
    let mut recordings: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(|e| {
            user(format!(
                "cannot read dataset folder {}: {e}",
                root.display()
            ))
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("ann").is_dir())
        .collect();
    if root.join("ann").is_dir() {
        recordings.push(root.to_path_buf());
    }
    recordings.sort();
    let mut out = Vec::new();
    for s in &recordings {
        let mut anns: Vec<PathBuf> = std::fs::read_dir(s.join("ann"))
            .with_context(|| format!("cannot read {}", s.join("ann").display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.to_string_lossy().ends_with(".json"))
            .collect();
        anns.sort();
        for a in anns {
            let name = a
                .file_name()
                .and_then(|n| n.to_str())
                .and_then(|n| n.strip_suffix(".json"))
                .unwrap_or_default()
                .to_string();
            let img = s.join("img").join(&name);
            if !img.is_file() {
                return Err(user(format!(
                    "annotation {} has no image {}",
                    a.display(),
                    img.display()
                )));
            }
            out.push((img, a));
        }
    }
    if out.is_empty() {
        return Err(user(format!(
            "no <session>/ann/*.json with <session>/img/* under {}",
            root.display()
        )));
    }
    Ok(out)
}

/// Loads a dataset as (B-scan, label map) pairs.
pub fn load_supervisely(root: &Path) -> Result<Vec<(BScan, LabelMap)>> {
    let mut out = Vec::new();
    for (img, ann) in find_pairs(root)? {
        let grey = crate::segment::read_grey(&img)?;
        let text = std::fs::read_to_string(&ann)
            .map_err(|e| user(format!("cannot read {}: {e}", ann.display())))?;
        let lab = labels_from_annotation(&text, &ann.display().to_string())?;
        let (w, h) = (grey.width() as usize, grey.height() as usize);
        if (w, h) != (lab.a_scans(), lab.rows()) {
            return Err(user(format!(
                "{} is {w} x {h} but its annotation says {} x {}",
                img.display(),
                lab.a_scans(),
                lab.rows()
            )));
        }
        out.push((
            BScan::from_row_major(w, h, grey.as_raw()).map_err(user)?,
            lab,
        ));
    }
    Ok(out)
}

/// Training crops from a pool of labelled B-scans, shaped like the
/// real-time inference window: `rows` full-resolution rows around the
/// retina and `cols` columns at a lateral decimation drawn per crop (the
/// loop's in half the crops, else 8, 4, 2 or 1 so the net also sees finer
/// sampling), with intensity gain/offset jitter. A fraction of the batches
/// are whole-height crops instead (`full_rows` rows, `full_cols` columns,
/// decimation 1 in half of them, else 2, 4 or the loop's), so the net also
/// labels a whole B-scan (`--unet-mode full`: vitreous far above the
/// retina, choroid and sclera below it), which the band never shows.
/// Batches are pure functions of (seed, epoch, step).
pub struct PoolData {
    pub train: Vec<(BScan, LabelMap)>,
    pub val: Vec<(BScan, LabelMap)>,
    pub batch: usize,
    pub rows: usize,
    pub cols: usize,
    pub rows_above: usize,
    /// The loop's lateral decimation (half the crops use it).
    pub decimate: usize,
    /// Fraction of batches that are whole-height crops.
    pub full_fraction: f64,
    /// Rows and columns of a whole-height crop (multiples of 32), and the
    /// crops in such a batch.
    pub full_rows: usize,
    pub full_cols: usize,
    pub full_batch: usize,
    pub seed: u64,
    pub desc: String,
}

impl PoolData {
    fn crop(&self, img: &BScan, lab: &LabelMap, w: &Window, x: &mut [f32], y: &mut [u8]) {
        fill_window(img, w, x);
        y.fill(0);
        for j in 0..w.cols {
            let Some(col) = mocomp_unet::segmenter::source_col(w, j, img.a_scans()) else {
                continue;
            };
            let a = lab.a_scan(col);
            let r0 = w.row0[j];
            let r_end = (r0 + w.rows).min(img.rows());
            for (r, &v) in a[r0.min(r_end)..r_end].iter().enumerate() {
                y[r * w.cols + j] = v;
            }
        }
    }
}

impl TrainData for PoolData {
    fn train_batch(&mut self, epoch: usize, step: usize) -> Result<Batch, UnetError> {
        let mut rng = Rng::derive(self.seed, &format!("batch-{epoch}-{step}"));
        // No draw without whole-height crops: band-only runs keep the
        // batches they had before the option existed.
        let full = self.full_fraction > 0.0 && rng.uniform() < self.full_fraction;
        let (h, wc, n) = if full {
            (self.full_rows, self.full_cols, self.full_batch)
        } else {
            (self.rows, self.cols, self.batch)
        };
        let mut x = vec![0f32; n * h * wc];
        let mut y = vec![0u8; n * h * wc];
        for b in 0..n {
            let (img, lab) = &self.train[rng.below(self.train.len())];
            let a_scans = img.a_scans();
            let u = rng.uniform();
            let d = match (full, u) {
                (true, u) if u < 0.5 => 1,
                (true, u) if u < 0.7 => 2,
                (true, u) if u < 0.85 => 4,
                (true, _) => self.decimate,
                (false, u) if u < 0.5 => self.decimate,
                (false, u) if u < 0.65 => 8,
                (false, u) if u < 0.8 => 4,
                (false, u) if u < 0.9 => 2,
                (false, _) => 1,
            };
            let used = a_scans.div_ceil(d);
            // Where the decimated image is wider than the crop, a random
            // window of it (a view shifted by whole decimated columns).
            let shift = if used > wc {
                rng.below(used - wc + 1) * d
            } else {
                0
            };
            let (img, lab) = if shift > 0 {
                (shift_cols(img, shift), shift_label_cols(lab, shift))
            } else {
                (img.clone(), lab.clone())
            };
            let col_offset = if used <= wc { (wc - used) / 2 } else { 0 };
            let row0 = if full {
                vec![rng.below(img.rows().saturating_sub(h) + 1); wc]
            } else {
                // The band as the loop places it, followed column by
                // column, jittered by +-64 rows.
                let base = realtime_window(
                    std::slice::from_ref(&img),
                    h,
                    self.rows_above,
                    self.decimate,
                    32,
                );
                let jit = rng.range(-64.0, 64.0).round() as isize;
                let max0 = img.rows().saturating_sub(h) as isize;
                (0..wc)
                    .map(|j| {
                        let src = (j.saturating_sub(col_offset) * d + d / 2).min(a_scans - 1);
                        let jj = (base.col_offset + src / self.decimate).min(base.cols - 1);
                        (base.row0[jj] as isize + jit).clamp(0, max0) as usize
                    })
                    .collect()
            };
            let w = Window {
                row0,
                rows: h,
                cols: wc,
                col_offset,
                decimate: d,
                col0: 0,
            };
            let plane = h * wc;
            let (xs, ys) = (
                &mut x[b * plane..(b + 1) * plane],
                &mut y[b * plane..(b + 1) * plane],
            );
            self.crop(&img, &lab, &w, xs, ys);
            let gain = rng.range(0.8, 1.2) as f32;
            let off = rng.range(-15.0, 15.0) as f32;
            for v in xs.iter_mut() {
                *v = (*v * gain + off).clamp(0.0, 255.0).round();
            }
        }
        Ok(Batch {
            n,
            rows: h,
            cols: wc,
            x,
            y,
        })
    }

    fn validation(&mut self) -> Result<Vec<Batch>, UnetError> {
        // The loop's own window, band placed by the detector.
        let (h, wc) = (self.rows, self.cols);
        let mut out = Vec::new();
        for chunk in self.val.chunks(5) {
            let mut x = vec![0f32; chunk.len() * h * wc];
            let mut y = vec![0u8; chunk.len() * h * wc];
            for (b, (img, lab)) in chunk.iter().enumerate() {
                let w = realtime_window(
                    std::slice::from_ref(img),
                    h,
                    self.rows_above,
                    self.decimate,
                    32,
                );
                let plane = h * wc;
                if w.cols != wc {
                    return Err(UnetError::Train(format!(
                        "validation window is {} columns wide, the crops {wc}",
                        w.cols
                    )));
                }
                self.crop(
                    img,
                    lab,
                    &w,
                    &mut x[b * plane..(b + 1) * plane],
                    &mut y[b * plane..(b + 1) * plane],
                );
            }
            out.push(Batch {
                n: chunk.len(),
                rows: h,
                cols: wc,
                x,
                y,
            });
        }
        Ok(out)
    }

    fn describe(&self) -> String {
        self.desc.clone()
    }
}

fn shift_cols(img: &BScan, by: usize) -> BScan {
    let (w, h) = (img.a_scans(), img.rows());
    let mut data = Vec::with_capacity(w * h);
    for c in 0..w {
        data.extend_from_slice(img.a_scan((c + by).min(w - 1)));
    }
    BScan::from_a_scan_major(w, h, data).unwrap_or_else(|_| img.clone())
}

fn shift_label_cols(lab: &LabelMap, by: usize) -> LabelMap {
    let (w, h) = (lab.a_scans(), lab.rows());
    let mut out = LabelMap::zeros(w, h);
    for c in 0..w {
        out.a_scan_mut(c)
            .copy_from_slice(lab.a_scan((c + by).min(w - 1)));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const ANN: &str = r#"{"description":"","tags":[],"size":{"height":64,"width":20},
      "objects":[
        {"classTitle":"ilm","geometryType":"line","points":{"exterior":[[0,20],[19,30]],"interior":[]}},
        {"classTitle":"rpe","geometryType":"line","points":{"exterior":[[19,50],[5,45]],"interior":[]}},
        {"classTitle":"tool","geometryType":"line","points":{"exterior":[[2,0],[8,12]],"interior":[]}}
      ]}"#;

    fn scene_pool(full_fraction: f64) -> PoolData {
        let spec = mocomp_twin::TwinSpec::default();
        let s = mocomp_experiment::scenes::render_scene(&spec, 7).unwrap();
        let pairs: Vec<(BScan, LabelMap)> = s
            .scan
            .bscans
            .into_iter()
            .zip(s.scan.truth.unwrap())
            .collect();
        PoolData {
            train: pairs.clone(),
            val: pairs,
            batch: 3,
            rows: 352,
            cols: 64,
            rows_above: 160,
            decimate: 16,
            full_fraction,
            full_rows: 1024,
            full_cols: 32,
            full_batch: 2,
            seed: 3,
            desc: String::new(),
        }
    }

    #[test]
    fn whole_height_crops_show_the_whole_a_scan() {
        let mut all = scene_pool(1.0);
        let b = all.train_batch(0, 0).unwrap();
        assert_eq!((b.n, b.rows, b.cols), (2, 1024, 32));
        // Every column holds the ILM and the RPE below it, at the rows of
        // some A-scan's labels (the crop starts at row 0).
        for j in 0..b.cols {
            let col: Vec<u8> = (0..b.rows).map(|r| b.y[r * b.cols + j]).collect();
            let ilm = col.iter().position(|&v| v == Label::Ilm as u8).unwrap();
            let rpe = col.iter().position(|&v| v == Label::Rpe as u8).unwrap();
            assert!(ilm > 100 && rpe > ilm, "column {j}: ILM {ilm}, RPE {rpe}");
        }
        let mut none = scene_pool(0.0);
        let b = none.train_batch(0, 0).unwrap();
        assert_eq!((b.rows, b.cols), (352, 64));
        // Some batches of a mixed run are whole-height, the same ones again.
        let mut mixed = scene_pool(0.25);
        let shapes: Vec<usize> = (0..16)
            .map(|s| mixed.train_batch(1, s).unwrap().rows)
            .collect();
        assert!(
            shapes.contains(&1024) && shapes.contains(&352),
            "{shapes:?}"
        );
        let again: Vec<usize> = (0..16)
            .map(|s| mixed.train_batch(1, s).unwrap().rows)
            .collect();
        assert_eq!(shapes, again);
    }

    #[test]
    fn polylines_become_top_surfaces() {
        let lab = labels_from_annotation(ANN, "t").unwrap();
        // ILM from (0,20) to (19,30): row at column 10 = 20 + 10*10/19.
        assert_eq!(lab.top_row(10, Label::Ilm), Some(25));
        // RPE runs right to left and starts at column 5.
        assert_eq!(lab.top_row(4, Label::Rpe), None);
        assert_eq!(lab.top_row(12, Label::Rpe), Some(48));
        // Between ILM and RPE it is ILM; the needle band sits at its line.
        assert_eq!(lab.get(12, 40), Label::Ilm as u8);
        assert_eq!(lab.top_row(5, Label::Needle), Some(6));
        assert_eq!(lab.top_row(12, Label::Needle), None);
    }

    #[test]
    fn bad_annotations_are_named() {
        let e = labels_from_annotation("{", "x.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.json"), "{e}");
        let e = labels_from_annotation(&ANN.replace("\"rpe\"", "\"iris\""), "y.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown class `iris`"), "{e}");
    }

    /// The authors' 61 real annotations (when this checkout has them):
    /// every file rasterises, and each class's top surface is on its
    /// polyline.
    #[test]
    fn the_authors_annotations_rasterise() {
        let root =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/authors-annotations");
        let mut files = Vec::new();
        if let Ok(rd) = std::fs::read_dir(&root) {
            for s in rd.flatten() {
                for f in std::fs::read_dir(s.path()).into_iter().flatten().flatten() {
                    files.push(f.path());
                }
            }
        }
        // Without the shared folder, the synthetic annotation stands in.
        let texts: Vec<(String, String)> = if files.is_empty() {
            vec![("synthetic".into(), ANN.into())]
        } else {
            files
                .iter()
                .map(|p| (p.display().to_string(), std::fs::read_to_string(p).unwrap()))
                .collect()
        };
        let mut cols_with_ilm = 0;
        for (name, text) in &texts {
            let lab = labels_from_annotation(text, name).unwrap();
            let ann: Ann = serde_json::from_str(text).unwrap();
            for o in ann.objects.iter().filter(|o| o.class_title == "ilm") {
                let mut rows = vec![None; lab.a_scans()];
                polyline_rows(&o.points.exterior, lab.a_scans(), &mut rows);
                for (c, r) in rows.iter().enumerate() {
                    if let (Some(r), Some(top)) = (r, lab.top_row(c, Label::Ilm)) {
                        // The needle may cover the ILM; elsewhere it is exact
                        // (or a split ILM polyline lies higher).
                        if lab.top_row(c, Label::Needle).is_none() {
                            assert!(top as f64 <= r.round() + 0.5, "{name} column {c}");
                        }
                        cols_with_ilm += 1;
                    }
                }
            }
        }
        assert!(cols_with_ilm > 0);
        println!("{} annotation(s), {cols_with_ilm} ILM columns", texts.len());
    }
}
