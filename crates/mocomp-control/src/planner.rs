//! Receding-horizon velocity planner with an acceleration limit.
//!
//! Why: a heartbeat's systolic upstroke accelerates the retina faster than
//! the robot can (the seated pulse exceeds 5 mm/s^2 about a tenth of the
//! time). A feedback law that only looks at the error now hits the
//! acceleration limit late and overshoots; a planner that sees the
//! predicted goal over the next few tenths of a second starts accelerating
//! early and spreads the deficit. Every command period it solves
//!
//! ```text
//! min_a  sum_k w_k (z_k(a) - g_k)^2 + lambda sum_k a_k^2,   |a_k| <= a_max
//! ```
//!
//! over `PLAN_STEPS` steps of the command period: `a_k` is the rate of
//! change of the velocity command at step `k`, boxed by the acceleration
//! limit (a first-order velocity loop driven by such a command never
//! accelerates faster, and the supervisor's own limit on the command is
//! never hit); `z_k` is the tip depth the robot model predicts (commands
//! take effect after the robot's latency, then through its first-order
//! velocity response), `g_k` the goal (the predicted retina minus the
//! anchor). The problem is a small box-constrained least-squares problem;
//! projected coordinate descent, warm-started from the previous plan,
//! solves it in a few microseconds. Only the first step is sent.
//!
//! No allocation: fixed-size arrays, matrices precomputed at construction.

// Matrix code reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

/// Most steps of a plan (command periods); `PlannerModel::steps` says how
/// many a planner uses.
pub const PLAN_STEPS: usize = 64;
const N: usize = PLAN_STEPS;
/// Coordinate-descent sweeps per plan.
const SWEEPS: usize = 24;
/// Sweeps per plan over a scenario tree (each costs one plain sweep per
/// scenario).
const SWEEPS_TREE: usize = 12;

/// Robot model and cost of the planner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlannerModel {
    /// Step (the command period), s.
    pub dt_s: f64,
    /// Command latency of the robot, s (rounded to whole steps).
    pub latency_s: f64,
    /// Time constant of the robot's velocity response, s.
    pub tau_s: f64,
    /// Acceleration limit of the command, um/s^2.
    pub accel_max_um_per_s2: f64,
    /// Weights fall off as `exp(-t / trust_s)` along the plan: the
    /// prediction is less certain further ahead.
    pub trust_s: f64,
    /// Cost of using the full acceleration for one step, um^2.
    pub accel_cost_um2: f64,
    /// Steps of the plan (1..=`PLAN_STEPS`; clamped).
    pub steps: usize,
}

/// The planner (see the module docs).
#[derive(Debug, Clone)]
pub struct Planner {
    m: PlannerModel,
    /// Steps in use (`m.steps` clamped).
    n: usize,
    alpha: f64,
    delay: usize,
    w: [f64; N],
    /// `b[k][i]`: change of `z_{k+1}` per unit `a_i`.
    b: [[f64; N]; N],
    /// `B^T W B + lambda I`.
    h: [[f64; N]; N],
    /// The last plan of each scenario (warm start).
    a: [[f64; N]; MAX_SCENARIOS],
}

impl Planner {
    /// A planner for `m` (validated by the caller: positive, finite).
    pub fn new(m: PlannerModel) -> Self {
        let dt = m.dt_s;
        let n = m.steps.clamp(1, N);
        let alpha = 1.0 - (-dt / m.tau_s).exp();
        let delay = ((m.latency_s / dt).round() as usize).min(n - 1);
        // Response of z_{k+1} to a unit command step acting from step 0 on.
        let mut step = [0.0; N];
        let (mut z, mut v) = (0.0, 0.0);
        for s in step.iter_mut() {
            let v1 = v + alpha * (1.0 - v);
            z += dt * 0.5 * (v + v1);
            v = v1;
            *s = z;
        }
        // a_i raises every command from plan step i on by dt; plan step i
        // acts from model step delay + i on.
        let mut b = [[0.0; N]; N];
        for k in 0..n {
            for i in 0..n {
                let start = i + delay;
                if k >= start {
                    b[k][i] = dt * step[k - start];
                }
            }
        }
        let w: [f64; N] = std::array::from_fn(|k| (-((k + 1) as f64) * dt / m.trust_s).exp());
        let lambda = m.accel_cost_um2 / (m.accel_max_um_per_s2 * m.accel_max_um_per_s2);
        let mut h = [[0.0; N]; N];
        for i in 0..n {
            for j in 0..n {
                h[i][j] = (0..n).map(|k| w[k] * b[k][i] * b[k][j]).sum();
            }
            h[i][i] += lambda.max(1e-12);
        }
        Self {
            m,
            n,
            alpha,
            delay,
            w,
            b,
            h,
            a: [[0.0; N]; MAX_SCENARIOS],
        }
    }

    /// Steps before a command sent now takes effect.
    pub fn delay_steps(&self) -> usize {
        self.delay
    }

    /// A planner for `m` that keeps this one's last plans as its warm start
    /// (a new robot model mid-run should not restart the plan from rest).
    pub fn remodelled(&self, m: PlannerModel) -> Self {
        let mut p = Self::new(m);
        let n = p.n.min(self.n);
        for (new, old) in p.a.iter_mut().zip(&self.a) {
            new[..n].copy_from_slice(&old[..n]);
        }
        p
    }

    /// Steps of the plan.
    pub fn steps(&self) -> usize {
        self.n
    }

    /// Forgets the warm start.
    pub fn reset(&mut self) {
        self.a = [[0.0; N]; MAX_SCENARIOS];
    }

    /// One step of the robot model: first-order response to command `c`.
    pub fn robot_step(&self, v_um_per_s: f64, c_um_per_s: f64) -> f64 {
        v_um_per_s + self.alpha * (c_um_per_s - v_um_per_s)
    }

    /// Plans from tip depth `z0_um` and actual velocity `v0_um_per_s` now,
    /// with `pending[k]` the commands already sent that act during the
    /// first `delay_steps()` steps, `u_prev` the last command sent, and
    /// `goal[k]` the wanted depth at step `k + 1`. Returns the command to
    /// send now (um/s): `u_prev` changed by at most the acceleration limit
    /// times the step.
    pub fn plan(
        &mut self,
        z0_um: f64,
        v0_um_per_s: f64,
        pending: &[f64],
        u_prev: f64,
        goal: &[f64; N],
    ) -> f64 {
        self.plan_tree(z0_um, v0_um_per_s, pending, u_prev, &Scenarios::one(goal))
    }

    /// Like [`Planner::plan`], over a scenario tree: each scenario `s` is a
    /// possible future goal with weight `p_s`; the plan's first `shared`
    /// steps are common to all (nothing new is known before then), the
    /// rest is each scenario's own (the plan can still react once the next
    /// scan tells the scenarios apart). It minimises the expected cost.
    /// Why: with the acceleration limit binding, a plan that follows only
    /// the expected goal commits the robot to a speed it cannot shed in
    /// time if the beat turns out smaller or earlier; the tree hedges
    /// exactly as much as the limit makes necessary (without a binding
    /// limit it reduces to following the expected goal).
    pub fn plan_tree(
        &mut self,
        z0_um: f64,
        v0_um_per_s: f64,
        pending: &[f64],
        u_prev: f64,
        sc: &Scenarios,
    ) -> f64 {
        let n = self.n;
        let ns = sc.n.clamp(1, MAX_SCENARIOS);
        let shared = sc.shared.clamp(1, n);
        // Free response: the pending commands, then `u_prev` held.
        let (mut z, mut v) = (z0_um, v0_um_per_s);
        let mut zf = [0.0; N];
        for k in 0..n {
            let c = match pending.get(k) {
                Some(&c) if k < self.delay => c,
                _ => u_prev,
            };
            let v1 = self.robot_step(v, c);
            z += self.m.dt_s * 0.5 * (v + v1);
            v = v1;
            zf[k] = z;
        }
        let amax = self.m.accel_max_um_per_s2;
        let mut a = [[0.0; N]; MAX_SCENARIOS];
        let mut g = [[0.0; N]; MAX_SCENARIOS];
        let mut fs = [[0.0; N]; MAX_SCENARIOS];
        for s in 0..ns {
            // Linear term f = B^T W r, r the goal minus the free response.
            let mut f = [0.0; N];
            for i in 0..n {
                f[i] = (0..n)
                    .map(|k| self.b[k][i] * self.w[k] * (sc.goal[s][k] - zf[k]))
                    .sum();
            }
            // Warm start: the previous plan shifted by one step.
            a[s][..n - 1].copy_from_slice(&self.a[s][1..n]);
            a[s][n - 1] = 0.0;
            for i in 0..n {
                a[s][i] = a[s][i].clamp(-amax, amax);
            }
            fs[s] = f;
        }
        let psum: f64 = sc.p[..ns].iter().sum();
        // The common steps start common: the scenarios' weighted mean.
        for i in 0..shared {
            let m = (0..ns).map(|s| sc.p[s] * a[s][i]).sum::<f64>() / psum;
            for s in 0..ns {
                a[s][i] = m;
            }
        }
        for s in 0..ns {
            // Gradient g = H a - f, kept up to date.
            for i in 0..n {
                g[s][i] = (0..n).map(|j| self.h[i][j] * a[s][j]).sum::<f64>() - fs[s][i];
            }
        }
        let sweeps = if ns == 1 { SWEEPS } else { SWEEPS_TREE };
        for _ in 0..sweeps {
            for i in 0..n {
                let hii = self.h[i][i];
                if i < shared {
                    // A common step: the expected gradient over scenarios
                    // (all start from the same common value).
                    let gc: f64 = (0..ns).map(|s| sc.p[s] * g[s][i]).sum::<f64>() / psum;
                    let new = (a[0][i] - gc / hii).clamp(-amax, amax);
                    let d = new - a[0][i];
                    if d != 0.0 {
                        for s in 0..ns {
                            a[s][i] += d;
                            for j in 0..n {
                                g[s][j] += self.h[j][i] * d;
                            }
                        }
                    }
                } else {
                    for s in 0..ns {
                        let new = (a[s][i] - g[s][i] / hii).clamp(-amax, amax);
                        let d = new - a[s][i];
                        if d != 0.0 {
                            a[s][i] = new;
                            for j in 0..n {
                                g[s][j] += self.h[j][i] * d;
                            }
                        }
                    }
                }
            }
        }
        if a[..ns].iter().all(|x| x.iter().all(|y| y.is_finite())) {
            self.a[..ns].copy_from_slice(&a[..ns]);
        } else {
            self.a = [[0.0; N]; MAX_SCENARIOS];
        }
        u_prev + self.m.dt_s * self.a[0][0]
    }
}

/// Most scenarios a [`Scenarios`] tree holds.
pub const MAX_SCENARIOS: usize = 5;

/// The goals of a scenario tree for [`Planner::plan_tree`].
#[derive(Debug, Clone, Copy)]
pub struct Scenarios {
    /// Scenarios in use (1..=`MAX_SCENARIOS`).
    pub n: usize,
    /// Goal of each scenario at steps 1..=N.
    pub goal: [[f64; N]; MAX_SCENARIOS],
    /// Weights (need not sum to 1; positive).
    pub p: [f64; MAX_SCENARIOS],
    /// Plan steps common to all scenarios.
    pub shared: usize,
}

impl Scenarios {
    /// One scenario: the plain plan.
    pub fn one(goal: &[f64; N]) -> Self {
        let mut g = [[0.0; N]; MAX_SCENARIOS];
        g[0] = *goal;
        let mut p = [0.0; MAX_SCENARIOS];
        p[0] = 1.0;
        Self {
            n: 1,
            goal: g,
            p,
            shared: N,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> PlannerModel {
        PlannerModel {
            dt_s: 0.01,
            latency_s: 0.02,
            tau_s: 0.03,
            accel_max_um_per_s2: 5000.0,
            trust_s: 0.2,
            accel_cost_um2: 0.1,
            steps: 32,
        }
    }

    /// How the planner's robot model followed the goal ([`track`]).
    #[derive(Debug, Clone, Copy)]
    struct Tracking {
        /// Worst error after the first second, um.
        worst_um: f64,
        /// Largest acceleration used, um/s^2.
        accel_used_um_per_s2: f64,
    }

    /// How the finely simulated robot followed the goal ([`track_fine`]),
    /// after the first second.
    #[derive(Debug, Clone, Copy)]
    struct FineTracking {
        /// Worst error, um.
        worst_um: f64,
        /// RMS error, um.
        rms_um: f64,
    }

    /// Simulates the planner's own robot model closed around the planner.
    fn track(goal: &dyn Fn(f64) -> f64, t_end: f64) -> Tracking {
        let m = model();
        let mut p = Planner::new(m);
        let (mut z, mut v) = (goal(0.0), 0.0);
        let d = p.delay_steps();
        let mut sent: Vec<f64> = vec![0.0; d];
        let (mut worst, mut amax_used, mut t) = (0.0f64, 0.0f64, 0.0);
        while t < t_end {
            let g: [f64; N] = std::array::from_fn(|k| goal(t + (k + 1) as f64 * m.dt_s));
            let pending = &sent[sent.len() - d..];
            let u = p.plan(z, v, pending, *sent.last().unwrap(), &g);
            sent.push(u);
            // The robot: the command sent `delay` steps ago acts now.
            let c = sent[sent.len() - 1 - d];
            let v1 = p.robot_step(v, c);
            amax_used = amax_used.max((v1 - v).abs() / m.dt_s);
            z += m.dt_s * 0.5 * (v + v1);
            v = v1;
            t += m.dt_s;
            if t > 1.0 {
                worst = worst.max((z - goal(t)).abs());
            }
        }
        Tracking {
            worst_um: worst,
            accel_used_um_per_s2: amax_used,
        }
    }

    /// Like `track`, but the robot is simulated in 1 ms steps with its
    /// own latency queue and a low-speed deficit (as the twin's axis).
    fn track_fine(goal: &dyn Fn(f64) -> f64, t_end: f64) -> FineTracking {
        let m = model();
        let mut p = Planner::new(m);
        let (mut z, mut v, mut tgt) = (goal(0.0), 0.0, 0.0);
        let mut queue: std::collections::VecDeque<(f64, f64)> = Default::default();
        let mut log: Vec<(f64, f64)> = vec![];
        let (mut worst, mut s2, mut n, mut t) = (0.0f64, 0.0, 0.0, 0.0);
        let mut k = 0usize;
        while t < t_end {
            if k.is_multiple_of(10) {
                let g: [f64; N] = std::array::from_fn(|j| goal(t + (j + 1) as f64 * m.dt_s));
                let d = p.delay_steps();
                let pending: Vec<f64> = (0..d)
                    .map(|i| {
                        let s = t + i as f64 * m.dt_s - m.latency_s + 1e-9;
                        log.iter().rev().find(|e| e.0 <= s).map_or(0.0, |e| e.1)
                    })
                    .collect();
                // The planner's velocity: the true one (best case).
                let u_prev = log.last().map_or(0.0, |e| e.1);
                let u = p.plan(z, v, &pending, u_prev, &g);
                log.push((t, u));
                queue.push_back((t + m.latency_s, u));
            }
            while queue.front().is_some_and(|q| q.0 <= t + 1e-9) {
                tgt = queue.pop_front().unwrap().1;
            }
            let tg: f64 = tgt.signum() * (tgt.abs() - 3.0).max(0.0);
            let dv = ((tg - v) * (0.001 / m.tau_s)).clamp(-5.0, 5.0);
            let v0 = v;
            v += dv;
            z += 0.5 * (v0 + v) * 0.001;
            t += 0.001;
            k += 1;
            if t > 1.0 {
                let e = z - goal(t);
                worst = worst.max(e.abs());
                s2 += e * e;
                n += 1.0;
            }
        }
        FineTracking {
            worst_um: worst,
            rms_um: (s2 / n).sqrt(),
        }
    }

    #[test]
    fn tracks_a_heartbeat_faster_than_the_robot_can_accelerate() {
        // The twin's seated pulse shape, 60 um, 1 Hz: peaks near 7 mm/s^2.
        let wave = |t: f64| {
            let ph = std::f64::consts::TAU * t;
            60.0 * (0.8 * ph.sin() + 0.3 * (2.0 * ph - 0.6).sin() + 0.12 * (3.0 * ph - 1.2).sin())
        };
        let FineTracking {
            worst_um: worst,
            rms_um: rms,
        } = track_fine(&wave, 10.0);
        assert!(
            worst < 8.0 && rms < 3.0,
            "worst {worst:.2} um, RMS {rms:.2} um"
        );
    }

    #[test]
    fn follows_a_slow_sinusoid_without_lag() {
        let worst = track(&|t| 100.0 * (std::f64::consts::TAU * t / 5.0).sin(), 10.0).worst_um;
        assert!(worst < 0.5, "worst error {worst} um");
    }

    #[test]
    fn anticipates_a_step_within_the_acceleration_limit() {
        // A 50 um step at 2 s: the planner starts moving before it (it sees
        // the goal ahead) and never exceeds the acceleration limit.
        let goal = |t: f64| if t < 2.0 { 0.0 } else { 50.0 };
        let Tracking {
            worst_um: worst,
            accel_used_um_per_s2: amax_used,
        } = track(&goal, 4.0);
        assert!(amax_used <= 5000.0 + 1e-6, "{amax_used}");
        // A bang-bang move of 50 um at 5 mm/s^2 takes 0.2 s; centred on the
        // step the error stays below ~25 um.
        assert!(worst < 30.0, "worst error {worst} um");
    }

    /// Drives the planner's own robot model towards `truth`, planning on
    /// `believed(t, tt)` (the goal at `tt` as believed at `t`), with a tree
    /// of the change from now scaled by `1 -+ spread` (0: the plain plan).
    fn track_belief(
        truth: &dyn Fn(f64) -> f64,
        believed: &dyn Fn(f64, f64) -> f64,
        spread: f64,
    ) -> f64 {
        let m = model();
        let mut p = Planner::new(m);
        let (mut z, mut v) = (truth(0.0), 0.0);
        let d = p.delay_steps();
        let mut sent: Vec<f64> = vec![0.0; d];
        let (mut worst, mut t) = (0.0f64, 0.0);
        while t < 2.0 {
            let g: [f64; N] = std::array::from_fn(|k| believed(t, t + (k + 1) as f64 * m.dt_s));
            let mut sc = Scenarios::one(&g);
            if spread > 0.0 {
                let now = believed(t, t);
                sc.p[0] = 2.0;
                sc.shared = 10;
                for f in [1.0 - spread, 1.0 + spread] {
                    sc.goal[sc.n] = g.map(|x| now + f * (x - now));
                    sc.p[sc.n] = 1.0;
                    sc.n += 1;
                }
            }
            let pending = &sent[sent.len() - d..];
            let u = p.plan_tree(z, v, pending, *sent.last().unwrap(), &sc);
            sent.push(u);
            let c = sent[sent.len() - 1 - d];
            let v1 = p.robot_step(v, c);
            z += m.dt_s * 0.5 * (v + v1);
            v = v1;
            t += m.dt_s;
            worst = worst.max((z - truth(t)).abs());
        }
        worst
    }

    /// A fast 100 um stroke at 1 s (faster than the robot can follow from
    /// rest); `size` scales it.
    fn stroke(size: f64, t: f64) -> f64 {
        let x = ((t - 0.8) / 0.6).clamp(0.0, 1.0);
        size * 50.0 * (1.0 - (std::f64::consts::TAU * x).cos())
    }

    #[test]
    fn a_tree_leans_towards_a_stroke_the_robot_could_not_catch() {
        // The expected 100 um stroke needs the full acceleration; one 40 %
        // larger, known only 0.1 s into it, cannot be caught from behind
        // once the plan has committed to the expected one. The tree weighs
        // the larger scenario (which the limit makes costly) more than the
        // smaller one (which the robot can shed): it starts earlier.
        let worst = |size: f64, spread: f64| {
            let truth = |t: f64| stroke(size, t);
            let believed = |t: f64, tt: f64| stroke(if t < 0.9 { 1.0 } else { size }, tt);
            track_belief(&truth, &believed, spread)
        };
        let (plain, tree) = (worst(1.4, 0.0), worst(1.4, 0.6));
        assert!(tree < 0.8 * plain, "tree {tree:.2} um, plain {plain:.2} um");
        // The price, where the expected stroke was right (0.5 um plain):
        // docs/control.md, section 3.
        let right = worst(1.0, 0.6);
        assert!(right < 8.0, "{right:.2} um");
    }

    #[test]
    fn a_tree_without_a_binding_limit_follows_the_expected_goal() {
        // A slow sinusoid never meets the acceleration limit: the tree's
        // scenarios, symmetric about the expected goal, change nothing.
        let goal = |t: f64| 100.0 * (std::f64::consts::TAU * t / 5.0).sin();
        let plain = track_belief(&goal, &|_, tt| goal(tt), 0.0);
        let tree = track_belief(&goal, &|_, tt| goal(tt), 0.6);
        assert!(
            (tree - plain).abs() < 0.05,
            "tree {tree:.3}, plain {plain:.3}"
        );
    }
}
