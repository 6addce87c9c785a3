//! `mocomp segment`: segments grey B-scan image files (the authors' dataset
//! is 1000 x 1024 JPEG, `../shared/reference/authors-setup.md`) and writes,
//! per image, an overlay PNG and a per-A-scan CSV of top-surface rows.

use crate::user;
use anyhow::{Context, Result};
use mocomp_core::B5Scan;
use mocomp_core::{BScan, Label, LabelMap, ScanGeometry};
use mocomp_perception::Segmenter;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Overlay colours as in the paper's figures: ILM pink, RPE cyan, needle red.
const ILM_RGB: [u8; 3] = [255, 80, 200];
const RPE_RGB: [u8; 3] = [0, 255, 255];
const NEEDLE_RGB: [u8; 3] = [255, 0, 0];
/// Surface lines are drawn this many rows thick.
const LINE_ROWS: usize = 2;

const IMAGE_EXTS: [&str; 5] = ["png", "jpg", "jpeg", "tif", "tiff"];

fn is_image(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| IMAGE_EXTS.contains(&e.to_ascii_lowercase().as_str()))
}

/// Expands folders into their image files (sorted, not recursive) and
/// rejects missing paths and output-name collisions.
fn collect(inputs: &[PathBuf]) -> Result<Vec<(PathBuf, String)>> {
    let mut files = Vec::new();
    for p in inputs {
        if p.is_dir() {
            let rd = std::fs::read_dir(p)
                .map_err(|e| user(format!("cannot read folder {}: {e}", p.display())))?;
            let mut found: Vec<PathBuf> = rd
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|q| q.is_file() && is_image(q))
                .collect();
            found.sort();
            if found.is_empty() {
                return Err(user(format!(
                    "folder {} holds no PNG, JPEG or TIFF images",
                    p.display()
                )));
            }
            files.extend(found);
        } else if p.is_file() {
            files.push(p.clone());
        } else {
            return Err(user(format!("no such image or folder: {}", p.display())));
        }
    }
    let mut seen: BTreeMap<String, PathBuf> = BTreeMap::new();
    let mut out = Vec::with_capacity(files.len());
    for f in files {
        let stem = f
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("image")
            .to_string();
        if let Some(prev) = seen.insert(stem.clone(), f.clone()) {
            return Err(user(format!(
                "{} and {} would write the same output files ({stem}.csv); segment them into different --out folders",
                prev.display(),
                f.display()
            )));
        }
        out.push((f, stem));
    }
    Ok(out)
}

/// Reads an image file as 8-bit grey (16-bit images are scaled down).
pub(crate) fn read_grey(path: &Path) -> Result<image::GrayImage> {
    let reader = image::ImageReader::open(path)
        .map_err(|e| user(format!("cannot open image {}: {e}", path.display())))?
        .with_guessed_format()
        .map_err(|e| user(format!("cannot read image {}: {e}", path.display())))?;
    let img = reader
        .decode()
        .map_err(|e| user(format!("cannot decode image {}: {e}", path.display())))?;
    Ok(img.to_luma8())
}

/// The CSV: one row per A-scan, empty cells where a class is absent.
pub(crate) fn surfaces_csv(labels: &LabelMap) -> String {
    let mut s = String::with_capacity(labels.a_scans() * 16 + 40);
    s.push_str("a_scan,ilm_row,rpe_row,needle_row\n");
    let cell = |r: Option<usize>| r.map(|r| r.to_string()).unwrap_or_default();
    for c in 0..labels.a_scans() {
        let _ = writeln!(
            s,
            "{c},{},{},{}",
            cell(labels.top_row(c, Label::Ilm)),
            cell(labels.top_row(c, Label::Rpe)),
            cell(labels.top_row(c, Label::Needle))
        );
    }
    s
}

/// The grey image with each class's top surface drawn in its colour.
pub(crate) fn overlay(img: &BScan, labels: &LabelMap) -> image::RgbImage {
    let (w, h) = (img.a_scans(), img.rows());
    let mut rgb = image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
        let g = img.get(x as usize, y as usize);
        image::Rgb([g, g, g])
    });
    for c in 0..w {
        for (label, colour) in [
            (Label::Rpe, RPE_RGB),
            (Label::Ilm, ILM_RGB),
            (Label::Needle, NEEDLE_RGB),
        ] {
            if let Some(r) = labels.top_row(c, label) {
                for y in r..(r + LINE_ROWS).min(h) {
                    rgb.put_pixel(c as u32, y as u32, image::Rgb(colour));
                }
            }
        }
    }
    rgb
}

/// Runs the command.
pub fn run(inputs: &[PathBuf], seg: &mut dyn Segmenter, any_size: bool, out: &Path) -> Result<()> {
    let files = collect(inputs)?;
    let g = ScanGeometry::default();
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create output folder {}", out.display()))?;
    let (mut n_ilm, mut n_rpe, mut n_needle, mut n_cols) = (0usize, 0usize, 0usize, 0usize);
    for (path, stem) in &files {
        let grey = read_grey(path)?;
        let (w, h) = (grey.width() as usize, grey.height() as usize);
        if !any_size && (w != g.a_scans || h != g.rows) {
            return Err(user(format!(
                "image {} is {w} x {h} pixels; a B-scan is {} A-scans wide and {} rows high (pass --any-size to accept other sizes)",
                path.display(),
                g.a_scans,
                g.rows
            )));
        }
        if w < 8 || h < 64 {
            return Err(user(format!(
                "image {} is {w} x {h} pixels: too small to be a B-scan (at least 8 x 64)",
                path.display()
            )));
        }
        let img = BScan::from_row_major(w, h, grey.as_raw()).map_err(user)?;
        // One image is a one-B-scan "B5-scan" without timing or truth.
        let scan = B5Scan {
            seq: 0,
            t_start_s: 0.0,
            t_end_s: 0.0,
            t_bscan_s: vec![0.0],
            bscans: vec![img],
            truth: None,
        };
        let mut out_labels = [LabelMap::zeros(w, h)];
        seg.segment(&scan, &mut out_labels)
            .map_err(|e| user(format!("{}: {e}", path.display())))?;
        let [labels] = out_labels;
        let img = &scan.bscans[0];
        let csv_path = out.join(format!("{stem}.csv"));
        std::fs::write(&csv_path, surfaces_csv(&labels))
            .with_context(|| format!("cannot write {}", csv_path.display()))?;
        let png_path = out.join(format!("{stem}_overlay.png"));
        overlay(img, &labels)
            .save_with_format(&png_path, image::ImageFormat::Png)
            .with_context(|| format!("cannot write {}", png_path.display()))?;
        let count = |l: Label| (0..w).filter(|&c| labels.top_row(c, l).is_some()).count();
        let (i, r, nd) = (count(Label::Ilm), count(Label::Rpe), count(Label::Needle));
        println!(
            "{}: ILM in {:.0}% of A-scans, RPE {:.0}%, needle {:.0}%",
            path.display(),
            100.0 * i as f64 / w as f64,
            100.0 * r as f64 / w as f64,
            100.0 * nd as f64 / w as f64
        );
        n_ilm += i;
        n_rpe += r;
        n_needle += nd;
        n_cols += w;
    }
    println!(
        "segmented {} image(s): ILM in {:.0}% of A-scans, RPE {:.0}%, needle {:.0}%; wrote <name>.csv and <name>_overlay.png to {}",
        files.len(),
        100.0 * n_ilm as f64 / n_cols.max(1) as f64,
        100.0 * n_rpe as f64 / n_cols.max(1) as f64,
        100.0 * n_needle as f64 / n_cols.max(1) as f64,
        out.display()
    );
    Ok(())
}
