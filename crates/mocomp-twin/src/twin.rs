use crate::anatomy::{AnatomySpec, Eye};
use crate::motion::Motion;
use crate::render::{NeedlePose, Renderer, SurfacesUm};
use crate::robot::{Axis, RobotSpec};
use crate::timing::TimingSpec;
use crate::TwinError;
use mocomp_core::{B5Scan, Rng, ScanGeometry, ScanSource, TipPosition, TipRobot, TipVelocity};
use serde::{Deserialize, Serialize};

/// The needle and where it starts.
///
/// 42 G cannula (INCYTO, paper Sec. III-A). Its angle is drawn from the
/// authors' annotations (`anatomy.md`: 25.9..40.3 deg from vertical in pixel
/// units, p10..p90 = 28.7..37.9, tip right of entry); the tip column is drawn
/// so that ~30..70% of the width lies right of the needle, as the visible ILM
/// fraction in `anatomy.md` (median 0.51).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NeedleSpec {
    /// Needle angle from vertical in pixel units (degrees), range.
    pub angle_px_deg: [f64; 2],
    /// Tip column range.
    pub tip_col: [f64; 2],
}

impl Default for NeedleSpec {
    fn default() -> Self {
        Self {
            angle_px_deg: [28.7, 37.9],
            tip_col: [300.0, 700.0],
        }
    }
}

/// Tool-tissue interaction while the tip is inside the retina.
///
/// The paper (Sec. V) observes that an inserted needle tethers the retina:
/// "surface adhesion and resistance within the tissue" restrict its motion,
/// "particularly evident during downward movements", so the stage position no
/// longer represents the retina near the tip. The twin drags the tissue
/// around the tip by a fraction of the needle's motion relative to the stage
/// (more when the needle withdraws relative to the tissue, i.e. adhesion, than
/// when it pushes), with a Gaussian lateral footprint, relaxing
/// viscoelastically. The RPE, bonded to Bruch's membrane, follows by half.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TissueSpec {
    /// Fraction of relative needle motion transferred when pushing deeper.
    pub k_push: f64,
    /// Fraction transferred when withdrawing (adhesion).
    pub k_withdraw: f64,
    /// Lateral footprint (SD) of the drag, um.
    pub footprint_um: f64,
    /// Relaxation time of the drag while inserted.
    pub relax_inserted_s: f64,
    /// Relaxation time once the tip is out.
    pub relax_free_s: f64,
}

impl Default for TissueSpec {
    fn default() -> Self {
        Self {
            k_push: 0.25,
            k_withdraw: 0.5,
            footprint_um: 250.0,
            relax_inserted_s: 2.0,
            relax_free_s: 0.3,
        }
    }
}

/// Everything the twin needs besides the motion profile.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct TwinSpec {
    pub geometry: ScanGeometry,
    pub anatomy: AnatomySpec,
    pub needle: NeedleSpec,
    pub timing: TimingSpec,
    pub robot: RobotSpec,
    pub tissue: TissueSpec,
}

impl TwinSpec {
    /// Checks every section.
    pub fn validate(&self) -> Result<(), TwinError> {
        self.geometry
            .validate()
            .map_err(|e| TwinError::Config(e.to_string()))?;
        self.anatomy.validate()?;
        self.timing.validate(self.geometry.n_bscans)?;
        self.robot.validate()?;
        let n = &self.needle;
        let ok_pair = |p: [f64; 2], lo: f64, hi: f64| {
            p.iter().all(|v| v.is_finite() && *v >= lo && *v <= hi) && p[0] <= p[1]
        };
        if !ok_pair(n.angle_px_deg, 1.0, 80.0) {
            return Err(TwinError::Config(format!(
                "needle.angle_px_deg must be an ordered pair in 1..=80 (got {:?})",
                n.angle_px_deg
            )));
        }
        if !ok_pair(n.tip_col, 0.0, self.geometry.a_scans as f64 - 1.0) {
            return Err(TwinError::Config(format!(
                "needle.tip_col must be an ordered pair inside the B-scan (got {:?})",
                n.tip_col
            )));
        }
        let t = &self.tissue;
        for (f, v, lo, hi) in [
            ("k_push", t.k_push, 0.0, 1.0),
            ("k_withdraw", t.k_withdraw, 0.0, 1.0),
            ("footprint_um", t.footprint_um, 1.0, 1e5),
            ("relax_inserted_s", t.relax_inserted_s, 1e-3, 1e5),
            ("relax_free_s", t.relax_free_s, 1e-3, 1e5),
        ] {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return Err(TwinError::Config(format!(
                    "tissue.{f} must be in {lo}..={hi} (got {v})"
                )));
            }
        }
        Ok(())
    }
}

/// Ground truth at the current instant (um, downward; lab frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwinTruth {
    pub t_s: f64,
    /// Stage (eye) displacement.
    pub stage_z_um: f64,
    /// Needle tip (end of its top surface).
    pub tip_x_um: f64,
    pub tip_z_um: f64,
    /// ILM and RPE depth directly below the tip, tissue drag included.
    pub ilm_under_tip_um: f64,
    pub rpe_under_tip_um: f64,
    /// Tissue drag at the tip.
    pub tether_um: f64,
    /// Robot (true) velocity, um/s.
    pub robot_vz_um_per_s: f64,
}

impl TwinTruth {
    /// Tip-to-ILM distance (positive: tip above the ILM).
    pub fn distance_um(&self) -> f64 {
        self.ilm_under_tip_um - self.tip_z_um
    }
    /// Relative depth of the tip: 0 on the ILM, 1 on the RPE.
    pub fn relative_depth(&self) -> f64 {
        (self.tip_z_um - self.ilm_under_tip_um) / (self.rpe_under_tip_um - self.ilm_under_tip_um)
    }
}

/// Simulation step of the physics.
pub const DT_S: f64 = 1e-3;

struct Snapshot {
    ilm_um: Vec<f64>,
    rpe_um: Vec<f64>,
    needle: NeedlePose,
}

/// The digital twin (see the crate docs).
pub struct Twin {
    g: ScanGeometry,
    spec: TwinSpec,
    seed: u64,
    motion: Motion,
    eye: Eye,
    renderer: Renderer,
    render_pixels: bool,
    /// Needle pose when both robot axes read 0.
    needle0: NeedlePose,
    ax: Axis,
    az: Axis,
    tether_um: f64,
    inside: bool,
    last_rel_um: f64,
    t_s: f64,
    rng_timing: Rng,
    rng_meas: Rng,
    frame_start_s: f64,
    frame_period_s: f64,
    next_b: usize,
    /// B-scans of the frame under way already rendered (handed out by
    /// [`Twin::poll_bscan`]).
    rendered: usize,
    snaps: Vec<Snapshot>,
    seq: u64,
    ready: Option<B5Scan>,
    spare: Option<B5Scan>,
}

impl Twin {
    /// Builds a twin for `seed`. With `render_pixels == false` only the
    /// ground-truth label maps are produced (enough for the oracle
    /// segmenter, and much faster).
    pub fn new(
        spec: &TwinSpec,
        motion: Motion,
        seed: u64,
        render_pixels: bool,
    ) -> Result<Self, TwinError> {
        spec.validate()?;
        let g = spec.geometry;
        let mut rng = Rng::derive(seed, "scene");
        let eye = Eye::draw(&spec.anatomy, &g, &mut rng, 160.0)?;
        let thick_rows = g.row_of(eye.thickness_um(g.a_scans / 2));
        let renderer = Renderer::new(&g, &eye, thick_rows, &mut Rng::derive(seed, "speckle"));
        let ang = rng
            .range(spec.needle.angle_px_deg[0], spec.needle.angle_px_deg[1])
            .to_radians();
        // Pixel angle -> physical slope: dx/dz = tan(angle_px) * (um/col)/(um/row).
        let tan_phys = ang.tan() * g.um_per_col / g.um_per_row;
        let tip_col = rng.range(spec.needle.tip_col[0], spec.needle.tip_col[1]);
        let needle0 = NeedlePose {
            tip_x_um: g.x_um(tip_col),
            tip_z_um: 0.0,
            tan_from_vertical: tan_phys,
        };
        let snaps = (0..g.n_bscans)
            .map(|_| Snapshot {
                ilm_um: vec![0.0; g.a_scans],
                rpe_um: vec![0.0; g.a_scans],
                needle: needle0,
            })
            .collect();
        let mut rng_timing = Rng::derive(seed, "timing");
        let frame_period_s = spec.timing.draw_period(g.n_bscans, &mut rng_timing);
        Ok(Self {
            g,
            spec: spec.clone(),
            seed,
            motion,
            eye,
            renderer,
            render_pixels,
            needle0,
            ax: Axis::new(&spec.robot),
            az: Axis::new(&spec.robot),
            tether_um: 0.0,
            inside: false,
            last_rel_um: 0.0,
            t_s: 0.0,
            rng_timing,
            rng_meas: Rng::derive(seed, "encoder"),
            frame_start_s: 0.0,
            frame_period_s,
            next_b: 0,
            rendered: 0,
            snaps,
            seq: 0,
            ready: None,
            spare: Some(B5Scan::allocate(&g, true)),
        })
    }

    /// Scan geometry.
    pub fn geometry(&self) -> &ScanGeometry {
        &self.g
    }
    /// The drawn eye.
    pub fn eye(&self) -> &Eye {
        &self.eye
    }
    /// The realised motion profile.
    pub fn motion(&self) -> &Motion {
        &self.motion
    }
    /// Current simulated time.
    pub fn now_s(&self) -> f64 {
        self.t_s
    }
    /// The robot's tool axis in the image plane (unit vector towards the
    /// tip, `(x, z)`), known from the robot's kinematics.
    pub fn tool_axis(&self) -> (f64, f64) {
        let t = self.needle0.tan_from_vertical;
        let n = (1.0 + t * t).sqrt();
        (t / n, 1.0 / n)
    }
    /// Places the needle so that its tip is `height_um` above the ILM below
    /// it (negative: inside the tissue). Call before the first step.
    pub fn place_tip_above_ilm(&mut self, height_um: f64) {
        let ilm = self.ilm_at(self.needle0.tip_x_um, 0.0);
        self.needle0.tip_z_um = ilm - height_um;
        self.inside = height_um < 0.0;
        self.last_rel_um = self.needle0.tip_z_um - self.motion.z_um(0.0);
    }

    fn needle_now(&self) -> NeedlePose {
        NeedlePose {
            tip_x_um: self.needle0.tip_x_um + self.ax.position_um(),
            tip_z_um: self.needle0.tip_z_um + self.az.position_um(),
            ..self.needle0
        }
    }

    fn col_at(&self, x_um: f64) -> usize {
        (self.g.col_of(x_um).round().max(0.0) as usize).min(self.g.a_scans - 1)
    }

    /// ILM depth without drag at lateral `x_um`, central B-scan, time `t`.
    fn ilm_at(&self, x_um: f64, t_s: f64) -> f64 {
        let c = self.col_at(x_um);
        self.eye.ilm_rest_um(self.g.n_bscans / 2, c) + self.motion.z_um(t_s)
    }

    /// Ground truth now.
    pub fn truth(&self) -> TwinTruth {
        let n = self.needle_now();
        let c = self.col_at(n.tip_x_um);
        let ilm = self.ilm_at(n.tip_x_um, self.t_s) + self.tether_um;
        TwinTruth {
            t_s: self.t_s,
            stage_z_um: self.motion.z_um(self.t_s),
            tip_x_um: n.tip_x_um,
            tip_z_um: n.tip_z_um,
            ilm_under_tip_um: ilm,
            rpe_under_tip_um: ilm + self.eye.thickness_um(c) - 0.5 * self.tether_um,
            tether_um: self.tether_um,
            robot_vz_um_per_s: self.az.velocity_um_per_s(),
        }
    }

    /// Advances the physics to `t_end_s` in steps of [`DT_S`].
    pub fn advance_to(&mut self, t_end_s: f64) {
        while self.t_s + 0.5 * DT_S < t_end_s {
            self.step();
        }
    }

    fn step(&mut self) {
        let t = self.t_s;
        self.ax.step(t, DT_S);
        self.az.step(t, DT_S);
        self.t_s = t + DT_S;
        // Tissue drag.
        let n = self.needle_now();
        let stage = self.motion.z_um(self.t_s);
        let rel = n.tip_z_um - stage;
        let d_rel = rel - self.last_rel_um;
        self.last_rel_um = rel;
        let ilm = self.ilm_at(n.tip_x_um, self.t_s) + self.tether_um;
        let ts = &self.spec.tissue;
        if self.inside {
            let k = if d_rel < 0.0 {
                ts.k_withdraw
            } else {
                ts.k_push
            };
            self.tether_um += k * d_rel - self.tether_um * DT_S / ts.relax_inserted_s;
            if n.tip_z_um < ilm {
                self.inside = false;
            }
        } else {
            self.tether_um -= self.tether_um * DT_S / ts.relax_free_s;
            if n.tip_z_um > ilm {
                self.inside = true;
            }
        }
        // OCT: snapshot each B-scan at its mid-acquisition time.
        let tb = self.spec.timing.bscan_s;
        while self.next_b < self.g.n_bscans
            && self.frame_start_s + (self.next_b as f64 + 0.5) * tb <= self.t_s
        {
            self.snapshot(
                self.next_b,
                self.frame_start_s + (self.next_b as f64 + 0.5) * tb,
            );
            self.next_b += 1;
        }
        if self.next_b == self.g.n_bscans
            && self.frame_start_s + self.g.n_bscans as f64 * tb <= self.t_s
        {
            self.finish_frame();
        }
    }

    fn snapshot(&mut self, b: usize, t_b: f64) {
        let g = self.g;
        let needle = self.needle_now();
        let s0 = self.motion.z_um(t_b);
        let v0 = self.motion.v_um_per_s(t_b);
        let tb = self.spec.timing.bscan_s;
        let fp = self.spec.tissue.footprint_um;
        let inv2s2 = 1.0 / (2.0 * fp * fp);
        let drag = self.tether_um;
        let snap = &mut self.snaps[b];
        snap.needle = needle;
        for c in 0..g.a_scans {
            // Each A-scan is acquired at its own instant within the B-scan.
            let dt = (c as f64 / (g.a_scans - 1) as f64 - 0.5) * tb;
            let x = g.x_um(c as f64);
            let dx = x - needle.tip_x_um;
            let w = if drag != 0.0 {
                (-dx * dx * inv2s2).exp()
            } else {
                0.0
            };
            let ilm = self.eye.ilm_rest_um(b, c) + s0 + v0 * dt + drag * w;
            snap.ilm_um[c] = ilm;
            snap.rpe_um[c] = ilm + self.eye.thickness_um(c) - 0.5 * drag * w;
        }
    }

    /// The buffer the frame under way is rendered into, its header set.
    fn frame_buffer(&mut self) -> &mut B5Scan {
        let g = self.g;
        let tb = self.spec.timing.bscan_s;
        let out = self.spare.get_or_insert_with(|| B5Scan::allocate(&g, true));
        out.seq = self.seq;
        out.t_start_s = self.frame_start_s;
        out.t_end_s = self.frame_start_s + g.n_bscans as f64 * tb;
        for (b, t) in out.t_bscan_s.iter_mut().enumerate() {
            *t = self.frame_start_s + (b as f64 + 0.5) * tb;
        }
        out.truth.get_or_insert_with(|| {
            (0..g.n_bscans)
                .map(|_| mocomp_core::LabelMap::zeros(g.a_scans, g.rows))
                .collect()
        });
        out
    }

    /// Renders B-scans `from..to` of the frame under way (each from its own
    /// snapshot, with its own noise stream: the same pixels whenever it is
    /// rendered).
    fn render_bscans(&mut self, from: usize, to: usize) {
        self.frame_buffer();
        let Some(out) = self.spare.as_mut() else {
            return;
        };
        let renderer = &self.renderer;
        let shadow = &self.eye.shadow_per_col;
        let render_pixels = self.render_pixels;
        let (seed, seq) = (self.seed, self.seq);
        let snaps = &self.snaps;
        let Some(truth) = out.truth.as_mut() else {
            return;
        };
        let jobs: Vec<_> = out
            .bscans
            .iter_mut()
            .zip(truth.iter_mut())
            .zip(snaps.iter())
            .enumerate()
            .skip(from)
            .take(to.saturating_sub(from))
            .collect();
        let work = |(b, ((img, lab), snap)): (
            usize,
            (
                (&mut mocomp_core::BScan, &mut mocomp_core::LabelMap),
                &Snapshot,
            ),
        )| {
            let mut rng = Rng::new(seed ^ (seq.wrapping_mul(0x9E37_79B9) << 8) ^ b as u64 ^ 0x5EED);
            let s = SurfacesUm {
                ilm_um: &snap.ilm_um,
                rpe_um: &snap.rpe_um,
                needle: Some(snap.needle),
            };
            renderer.render(&s, shadow, &mut rng, render_pixels.then_some(img), lab);
        };
        mocomp_core::parallel_for_each(jobs, 2, work);
    }

    fn finish_frame(&mut self) {
        let n = self.g.n_bscans;
        self.render_bscans(self.rendered, n);
        self.ready = self.spare.take();
        self.rendered = 0;
        self.seq += 1;
        self.frame_start_s += self.frame_period_s;
        self.frame_period_s = self
            .spec
            .timing
            .draw_period(self.g.n_bscans, &mut self.rng_timing);
        self.next_b = 0;
    }

    /// The next B-scan of the frame under way whose acquisition has ended
    /// (and that was not handed out yet), rendered: `(b, frame)`, where
    /// only B-scans `..=b` of `frame` (images, truth, times) are valid. For
    /// a pipeline that processes each B-scan as it is acquired; the whole
    /// frame still arrives through [`ScanSource::poll_scan`], with the
    /// B-scans not handed out here (the last one ends with the frame).
    pub fn poll_bscan(&mut self) -> Option<(usize, &B5Scan)> {
        let b = self.rendered;
        let tb = self.spec.timing.bscan_s;
        let ended = self.frame_start_s + (b as f64 + 1.0) * tb <= self.t_s + 1e-9;
        if b >= self.next_b || b >= self.g.n_bscans || !ended {
            return None;
        }
        self.render_bscans(b, b + 1);
        self.rendered = b + 1;
        self.spare.as_ref().map(|f| (b, f))
    }

    /// Draws one processing latency for the pipeline stage (twin timing).
    pub fn draw_processing_s(&mut self) -> f64 {
        self.spec.timing.draw_processing(&mut self.rng_timing)
    }

    /// Returns a consumed scan buffer for reuse (avoids reallocation).
    pub fn recycle(&mut self, scan: B5Scan) {
        if self.rendered == 0 {
            self.spare = Some(scan);
        }
    }
}

impl ScanSource for Twin {
    type Error = TwinError;
    fn poll_scan(&mut self, _now_s: f64, out: &mut B5Scan) -> Result<bool, TwinError> {
        match self.ready.take() {
            Some(mut scan) => {
                if scan.bscans.len() != out.bscans.len() && !out.bscans.is_empty() {
                    return Err(TwinError::Buffer(format!(
                        "{} B-scans vs {}",
                        out.bscans.len(),
                        scan.bscans.len()
                    )));
                }
                std::mem::swap(&mut scan, out);
                // The next frame may already be rendering into a buffer.
                if !scan.bscans.is_empty() && self.spare.is_none() {
                    self.spare = Some(scan);
                }
                Ok(true)
            }
            None => Ok(false),
        }
    }
}

impl TipRobot for Twin {
    type Error = TwinError;
    fn command(&mut self, now_s: f64, v: TipVelocity) -> Result<(), TwinError> {
        let v = if v.is_finite() { v } else { TipVelocity::ZERO };
        self.ax.command(now_s, v.vx_mm_per_s * 1000.0);
        self.az.command(now_s, v.vz_mm_per_s * 1000.0);
        Ok(())
    }
    fn measured(&mut self, now_s: f64) -> Option<TipPosition> {
        Some(TipPosition {
            t_s: now_s,
            x_um: self.ax.measure(&mut self.rng_meas),
            z_um: self.az.measure(&mut self.rng_meas),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::MotionSpec;
    use mocomp_core::Label;

    fn twin(seed: u64, pixels: bool) -> Twin {
        let spec = TwinSpec::default();
        let m = Motion::new(
            &MotionSpec::Sinusoid {
                amplitude_um: 100.0,
                period_s: 5.0,
                phase_rad: 0.0,
                random_phase: false,
            },
            seed,
            10.0,
        )
        .unwrap();
        let mut t = Twin::new(&spec, m, seed, pixels).unwrap();
        t.place_tip_above_ilm(200.0);
        t
    }

    #[test]
    fn scans_arrive_at_the_frame_rate_and_show_the_motion() {
        let mut t = twin(3, false);
        let g = *t.geometry();
        let mut buf = B5Scan::allocate(&g, true);
        let mut ilm_rows = Vec::new();
        let mut times = Vec::new();
        while t.now_s() < 5.2 {
            t.advance_to(t.now_s() + DT_S);
            if t.poll_scan(t.now_s(), &mut buf).unwrap() {
                times.push(buf.t_end_s);
                let lab = &buf.truth.as_ref().unwrap()[2];
                ilm_rows.push(lab.top_row(999, Label::Ilm).unwrap() as f64);
            }
        }
        let n = times.len();
        assert!((42..=50).contains(&n), "{n} scans in 5.2 s");
        // 100 um sine = 60 rows peak to peak.
        let (lo, hi) = ilm_rows
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        assert!((hi - lo - 60.0).abs() < 6.0, "pp {}", hi - lo);
        // The tip starts 200 um above the ILM.
        assert!((t.truth().distance_um() - 200.0).abs() < 110.0);
    }

    #[test]
    fn same_seed_same_pixels() {
        let run = |seed| {
            let mut t = twin(seed, true);
            let mut buf = B5Scan::allocate(t.geometry(), true);
            t.advance_to(0.2);
            assert!(t.poll_scan(0.2, &mut buf).unwrap());
            buf.bscans[1].data().to_vec()
        };
        assert_eq!(run(9), run(9));
        assert_ne!(run(9), run(10));
    }

    #[test]
    fn inserted_needle_drags_the_tissue() {
        let mut t = twin(4, false);
        t.place_tip_above_ilm(-150.0);
        // Pull the needle up fast relative to the tissue: the tissue follows.
        t.command(
            0.0,
            TipVelocity {
                vx_mm_per_s: 0.0,
                vz_mm_per_s: -0.2,
            },
        )
        .unwrap();
        t.advance_to(0.3);
        assert!(t.truth().tether_um < -5.0, "{}", t.truth().tether_um);
    }
}
