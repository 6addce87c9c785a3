//! Randomised, labelled twin scenes for training and evaluating segmenters.
//!
//! Every scene is a fresh twin (anatomy, depth, tilt, thickness, vessels,
//! intensity, contrast, speckle, attenuation, roll-off, needle angle and
//! column all drawn from `TwinSpec`'s ranges, which come from the authors'
//! annotated dataset: docs/twin.md), with the tip placed above or inside the
//! retina, and one B5-scan rendered with its ground truth. Seed spaces keep
//! training and evaluation apart: training scenes use seeds
//! `TRAIN_SEED_BASE + i`, evaluation scenes `EVAL_SEED_BASE + i`.

use mocomp_core::{B5Scan, LabelMap, Rng, ScanSource};
use mocomp_perception::{Segmenter, SurfaceAnalyzer, Surfaces};
use mocomp_twin::{Motion, MotionSpec, Twin, TwinSpec, TwinTruth};
use serde::Serialize;

use crate::ExperimentError;

/// First scene seed of the training split.
pub const TRAIN_SEED_BASE: u64 = 1_000_000;
/// First scene seed of the held-out evaluation split.
pub const EVAL_SEED_BASE: u64 = 9_000_000;

/// One rendered scene: a B5-scan with ground-truth label maps, and the
/// twin's truth (tip position) at its acquisition.
pub struct Scene {
    pub scan: B5Scan,
    pub truth: TwinTruth,
}

/// Renders the scene for `scene_seed`: the tip from 400 um above the ILM to
/// 80% of the way down to the RPE (about 1 in 3 scenes inside the retina,
/// like the authors' data where most tips are below the ILM).
pub fn render_scene(spec: &TwinSpec, scene_seed: u64) -> Result<Scene, ExperimentError> {
    let motion = Motion::new(
        &MotionSpec::Sinusoid {
            amplitude_um: 50.0,
            period_s: 5.0,
            phase_rad: 0.0,
            random_phase: true,
        },
        scene_seed,
        2.0,
    )
    .map_err(|e| ExperimentError::Config(e.to_string()))?;
    let mut twin = Twin::new(spec, motion, scene_seed, true)
        .map_err(|e| ExperimentError::Config(e.to_string()))?;
    let mut rng = Rng::derive(scene_seed, "scene-tip");
    let thick = twin.eye().thickness_um(spec.geometry.a_scans / 2);
    let h = if rng.uniform() < 0.35 {
        -rng.range(0.1, 0.8) * thick
    } else {
        rng.range(20.0, 400.0)
    };
    twin.place_tip_above_ilm(h);
    let g = spec.geometry;
    let mut scan = B5Scan::allocate(&g, true);
    // One B5-scan takes ~0.1 s; poll until the first is complete.
    let mut t = 0.05;
    loop {
        twin.advance_to(t);
        if twin.poll_scan(t, &mut scan)? {
            break;
        }
        t += 0.05;
        if t > 2.0 {
            return Err(ExperimentError::Twin(mocomp_twin::TwinError::Config(
                "the twin produced no scan in 2 s".into(),
            )));
        }
    }
    Ok(Scene {
        scan,
        truth: twin.truth(),
    })
}

/// Median, p95 and count of absolute errors (rows).
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct ErrorStats {
    pub median: f64,
    pub p95: f64,
    pub max: f64,
    pub n: usize,
}

impl ErrorStats {
    fn of(v: &mut [f64]) -> Self {
        if v.is_empty() {
            return Self {
                median: f64::NAN,
                p95: f64::NAN,
                max: f64::NAN,
                n: 0,
            };
        }
        v.sort_by(|a, b| a.total_cmp(b));
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        Self {
            median: q(0.5),
            p95: q(0.95),
            max: v[v.len() - 1],
            n: v.len(),
        }
    }
}

/// A segmenter's figures on held-out scenes.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SegmenterEval {
    pub segmenter: String,
    pub scenes: usize,
    /// Top-surface row error per A-scan where both prediction and truth
    /// have the class.
    pub ilm_rows: ErrorStats,
    pub rpe_rows: ErrorStats,
    /// Fraction of A-scans with the class in the truth but not predicted.
    pub ilm_missing: f64,
    pub rpe_missing: f64,
    /// Needle-tip depth error (rows), RANSAC tip of the predicted surfaces
    /// vs the twin's tip; scenes where no tip was found count in
    /// `tip_missing`.
    pub tip_rows: ErrorStats,
    pub tip_missing: usize,
    /// Per scene: error of the B5-scan's median ILM row (the paper's
    /// retina measure) against the truth's, over the A-scans where both
    /// have an ILM, and how many scenes are off by more than 3 rows
    /// (~10 um: a "wrongly segmented scan" for the paper's 1 um rule).
    pub median_ilm_rows: ErrorStats,
    pub wrong_scans: usize,
    /// Pixel Dice per class against the twin's label maps (needle, ILM,
    /// RPE). Only meaningful for nets trained on the same label convention.
    pub dice: [f64; 3],
    /// Mean segmentation time per B5-scan, ms (wall clock, informational).
    pub ms_per_scan: f64,
}

/// Runs `seg` on `n` held-out scenes starting at `EVAL_SEED_BASE + first`.
/// `clock_ms` measures time (the CLI passes the wall clock; tests a fake).
pub fn evaluate_segmenter(
    seg: &mut dyn Segmenter,
    spec: &TwinSpec,
    first: u64,
    n: usize,
    clock_ms: &mut dyn FnMut() -> f64,
    on_scene: &mut dyn FnMut(usize, &B5Scan, &[LabelMap]),
) -> Result<SegmenterEval, ExperimentError> {
    let g = spec.geometry;
    let mut labels: Vec<LabelMap> = (0..g.n_bscans)
        .map(|_| LabelMap::zeros(g.a_scans, g.rows))
        .collect();
    let mut sp = Surfaces::new(g.n_bscans, g.a_scans);
    let mut st = Surfaces::new(g.n_bscans, g.a_scans);
    let (mut ilm, mut rpe, mut tip) = (Vec::new(), Vec::new(), Vec::new());
    let (mut ilm_miss, mut ilm_tot, mut rpe_miss, mut rpe_tot) = (0usize, 0usize, 0usize, 0usize);
    let mut tip_missing = 0;
    let mut med_err = Vec::new();
    let mut inter = [0u64; 3];
    let mut sums = [0u64; 3];
    let mut ms = 0.0;
    for i in 0..n {
        let seed = EVAL_SEED_BASE + first + i as u64;
        let scene = render_scene(spec, seed)?;
        let t0 = clock_ms();
        seg.segment(&scene.scan, &mut labels)?;
        ms += clock_ms() - t0;
        let truth = scene.scan.truth.as_ref().ok_or(ExperimentError::Segmenter(
            mocomp_perception::PerceptionError::NoTruth,
        ))?;
        sp.extract(&labels);
        st.extract(truth);
        for (p, t, out, miss, tot) in [
            (&sp.ilm, &st.ilm, &mut ilm, &mut ilm_miss, &mut ilm_tot),
            (&sp.rpe, &st.rpe, &mut rpe, &mut rpe_miss, &mut rpe_tot),
        ] {
            for (a, b) in p.iter().zip(t.iter()) {
                if *b >= 0 {
                    *tot += 1;
                    if *a >= 0 {
                        out.push((*a as f64 - *b as f64).abs());
                    } else {
                        *miss += 1;
                    }
                }
            }
        }
        // Medians over the A-scans where both have an ILM, so coverage
        // (reported as `ilm_missing`) does not masquerade as depth error.
        let (mut rp, mut rt): (Vec<i16>, Vec<i16>) = sp
            .ilm
            .iter()
            .zip(st.ilm.iter())
            .filter(|(a, b)| **a >= 0 && **b >= 0)
            .map(|(a, b)| (*a, *b))
            .unzip();
        if rt.is_empty() {
            if st.ilm.iter().any(|&x| x >= 0) {
                med_err.push(f64::INFINITY);
            }
        } else {
            rp.sort_unstable();
            rt.sort_unstable();
            med_err.push((rp[rp.len() / 2] as f64 - rt[rt.len() / 2] as f64).abs());
        }
        match SurfaceAnalyzer::new(&g, seed).analyze(&sp, 0, 0.0).tip {
            Some(t) => tip.push((t.z_um - scene.truth.tip_z_um).abs() / g.um_per_row),
            None => tip_missing += 1,
        }
        for (lp, lt) in labels.iter().zip(truth) {
            for c in 0..g.a_scans {
                for (&a, &b) in lp.a_scan(c).iter().zip(lt.a_scan(c)) {
                    for k in 0..3u8 {
                        let (pa, pb) = (a == k + 1, b == k + 1);
                        inter[k as usize] += (pa && pb) as u64;
                        sums[k as usize] += pa as u64 + pb as u64;
                    }
                }
            }
        }
        on_scene(i, &scene.scan, &labels);
    }
    let frac = |m: usize, t: usize| if t == 0 { 0.0 } else { m as f64 / t as f64 };
    let dice = std::array::from_fn(|k| {
        if sums[k] == 0 {
            f64::NAN
        } else {
            2.0 * inter[k] as f64 / sums[k] as f64
        }
    });
    Ok(SegmenterEval {
        segmenter: seg.name().to_string(),
        scenes: n,
        ilm_rows: ErrorStats::of(&mut ilm),
        rpe_rows: ErrorStats::of(&mut rpe),
        ilm_missing: frac(ilm_miss, ilm_tot),
        rpe_missing: frac(rpe_miss, rpe_tot),
        tip_rows: ErrorStats::of(&mut tip),
        tip_missing,
        wrong_scans: med_err.iter().filter(|&&e| e > 3.0).count(),
        median_ilm_rows: ErrorStats::of(&mut med_err),
        dice,
        ms_per_scan: if n == 0 { 0.0 } else { ms / n as f64 },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocomp_perception::ClassicalSegmenter;

    #[test]
    fn scenes_are_deterministic_and_seeds_differ() {
        let spec = TwinSpec::default();
        let a = render_scene(&spec, EVAL_SEED_BASE).unwrap();
        let b = render_scene(&spec, EVAL_SEED_BASE).unwrap();
        let c = render_scene(&spec, EVAL_SEED_BASE + 1).unwrap();
        assert_eq!(a.scan.bscans, b.scan.bscans);
        assert_ne!(a.scan.bscans, c.scan.bscans);
        assert!(a.scan.truth.is_some());
    }

    #[test]
    fn classical_segmenter_evaluates_within_its_targets() {
        let spec = TwinSpec::default();
        let mut seg = ClassicalSegmenter::default();
        let mut t = 0.0;
        let e = evaluate_segmenter(
            &mut seg,
            &spec,
            0,
            3,
            &mut || {
                t += 1.0;
                t
            },
            &mut |_, _, _| {},
        )
        .unwrap();
        assert_eq!(e.scenes, 3);
        assert!(e.ilm_rows.median <= 1.0, "{e:?}");
        assert!(e.rpe_rows.median <= 1.0, "{e:?}");
        assert!(e.dice[1] > 0.8, "{e:?}");
        assert_eq!(e.ms_per_scan, 1.0);
    }
}
