//! The physical floor: the least max error any controller can reach on a
//! known motion, given only the robot's speed and acceleration limits.
//!
//! Why: a controller's error is only meaningful against what the robot
//! allows. With perfect foresight (the whole motion known in advance) the
//! latency and the velocity loop's time constant can be planned around, so
//! what is left are the limits on the tip's speed and acceleration. The
//! floor is the least `e` for which a tip path exists with
//!
//! ```text
//! |z_k - g_k| <= e,   |v_k| <= v_max,   |a_k| <= a_max,
//! z_{k+1} = z_k + v_k dt + a_k dt^2 / 2,   v_{k+1} = v_k + a_k dt,
//! ```
//!
//! `g_k` the goal (the retina minus the distance to hold) at the samples,
//! the acceleration constant over each sample step, the error zero at the
//! start (as a run's error is measured from its own start) and the initial
//! velocity free (a lower bound: any real run starts at one of them).
//!
//! Exact method: for a given `e` the set of states `(z, v)` reachable at
//! step `k` within the bounds so far is a convex polygon: the previous one
//! through the affine step, widened by the acceleration segment (Minkowski
//! sum), cut by the error strip and the speed band. `e` is feasible iff the
//! polygon never empties; bisection on `e` finds the floor to
//! `FLOOR_TOL_UM`. No approximation beyond the discretisation and the
//! tolerance.

/// Bisection stops when the bracket is this narrow, um.
pub const FLOOR_TOL_UM: f64 = 0.01;

/// The robot's limits for the floor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotLimits {
    pub speed_max_um_per_s: f64,
    pub accel_max_um_per_s2: f64,
}

/// The floor of one motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Floor {
    /// Least achievable max |error|, um (within `FLOOR_TOL_UM` above).
    pub max_error_um: f64,
    /// Max |error| of holding the tip still at its start, um.
    pub still_max_error_um: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct P {
    z: f64,
    v: f64,
}

/// The floor of goal path `goal_um` sampled every `dt_s` (see the module
/// docs); `None` for fewer than two samples, a non-finite sample or bad
/// limits.
pub fn floor(goal_um: &[f64], dt_s: f64, lim: RobotLimits) -> Option<Floor> {
    let ok = |x: f64| x.is_finite() && x > 0.0;
    if goal_um.len() < 2
        || !ok(dt_s)
        || !ok(lim.speed_max_um_per_s)
        || !ok(lim.accel_max_um_per_s2)
        || goal_um.iter().any(|g| !g.is_finite())
    {
        return None;
    }
    let g0 = goal_um[0];
    let still = goal_um
        .iter()
        .map(|g| (g - g0).abs())
        .fold(0.0_f64, f64::max);
    let (mut lo, mut hi) = (0.0, still);
    if feasible(goal_um, dt_s, lim, 0.0) {
        hi = 0.0;
    }
    while hi - lo > FLOOR_TOL_UM {
        let mid = 0.5 * (lo + hi);
        if feasible(goal_um, dt_s, lim, mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    Some(Floor {
        max_error_um: hi,
        still_max_error_um: still,
    })
}

/// Whether a tip path within `e_um` of the goal exists (module docs).
fn feasible(goal: &[f64], dt: f64, lim: RobotLimits, e_um: f64) -> bool {
    let vmax = lim.speed_max_um_per_s;
    let u = P {
        z: 0.5 * lim.accel_max_um_per_s2 * dt * dt,
        v: lim.accel_max_um_per_s2 * dt,
    };
    // Start: on the goal, any speed within the limit.
    let mut poly = vec![
        P {
            z: goal[0],
            v: -vmax,
        },
        P {
            z: goal[0],
            v: vmax,
        },
    ];
    let mut pts = Vec::with_capacity(64);
    let mut cut = Vec::with_capacity(64);
    for &g in &goal[1..] {
        pts.clear();
        for p in &poly {
            let q = P {
                z: p.z + p.v * dt,
                v: p.v,
            };
            pts.push(P {
                z: q.z + u.z,
                v: q.v + u.v,
            });
            pts.push(P {
                z: q.z - u.z,
                v: q.v - u.v,
            });
        }
        hull(&mut pts, &mut poly);
        // The strip and the speed band: n . p <= c.
        for (nz, nv, c) in [
            (1.0, 0.0, g + e_um),
            (-1.0, 0.0, -(g - e_um)),
            (0.0, 1.0, vmax),
            (0.0, -1.0, vmax),
        ] {
            clip(&poly, nz, nv, c, &mut cut);
            std::mem::swap(&mut poly, &mut cut);
            if poly.is_empty() {
                return false;
            }
        }
    }
    true
}

/// Convex hull of `pts` (sorted in place) into `out`, counter-clockwise,
/// collinear points dropped; a degenerate hull keeps its extreme points.
fn hull(pts: &mut [P], out: &mut Vec<P>) {
    pts.sort_by(|a, b| a.z.total_cmp(&b.z).then(a.v.total_cmp(&b.v)));
    out.clear();
    if pts.len() < 3 {
        out.extend_from_slice(pts);
        return;
    }
    let cross = |o: P, a: P, b: P| (a.z - o.z) * (b.v - o.v) - (a.v - o.v) * (b.z - o.z);
    for &p in pts.iter() {
        while out.len() >= 2 && cross(out[out.len() - 2], out[out.len() - 1], p) <= 0.0 {
            out.pop();
        }
        out.push(p);
    }
    let lower = out.len() + 1;
    for &p in pts.iter().rev().skip(1) {
        while out.len() >= lower && cross(out[out.len() - 2], out[out.len() - 1], p) <= 0.0 {
            out.pop();
        }
        out.push(p);
    }
    out.pop();
}

/// `poly` cut by the half-plane `nz z + nv v <= c` into `out`
/// (Sutherland-Hodgman on a convex polygon; segments and points too).
fn clip(poly: &[P], nz: f64, nv: f64, c: f64, out: &mut Vec<P>) {
    out.clear();
    let n = poly.len();
    let side = |p: P| nz * p.z + nv * p.v - c;
    // Tolerance for points on the line (round-off in um).
    let eps = 1e-9;
    if n == 1 {
        if side(poly[0]) <= eps {
            out.push(poly[0]);
        }
        return;
    }
    let edges = if n == 2 { 1 } else { n };
    for i in 0..edges {
        let a = poly[i];
        let b = poly[(i + 1) % n];
        let (sa, sb) = (side(a), side(b));
        if sa <= eps {
            out.push(a);
        }
        if (sa > eps && sb < -eps) || (sa < -eps && sb > eps) {
            let t = sa / (sa - sb);
            out.push(P {
                z: a.z + t * (b.z - a.z),
                v: a.v + t * (b.v - a.v),
            });
        }
    }
    if n == 2 && side(poly[1]) <= eps {
        out.push(poly[1]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIM: RobotLimits = RobotLimits {
        speed_max_um_per_s: 2000.0,
        accel_max_um_per_s2: 5000.0,
    };

    #[test]
    fn a_reachable_path_has_no_floor() {
        // A slow sine (peak acceleration 50 * (2 pi)^2 / 4 ~ 493 um/s^2).
        let g: Vec<f64> = (0..400)
            .map(|k| 50.0 * (std::f64::consts::PI * k as f64 * 0.01).sin())
            .collect();
        let f = floor(&g, 0.01, LIM).unwrap();
        assert!(f.max_error_um <= FLOOR_TOL_UM, "{f:?}");
        assert!((f.still_max_error_um - 50.0).abs() < 1e-6);
    }

    #[test]
    fn a_step_floor_respects_the_speed_limit_and_falls_with_acceleration() {
        // A step of h at t = 0.5 s: across the step the tip moves at most
        // v_max dt, so the floor is at least (h - v_max dt) / 2; a larger
        // acceleration cannot lower it below that, only towards it.
        let h = 100.0;
        let g: Vec<f64> = (0..200).map(|k| if k < 50 { 0.0 } else { h }).collect();
        let f1 = floor(&g, 0.01, LIM).unwrap().max_error_um;
        let f2 = floor(
            &g,
            0.01,
            RobotLimits {
                accel_max_um_per_s2: 20_000.0,
                ..LIM
            },
        )
        .unwrap()
        .max_error_um;
        let bound = 0.5 * (h - LIM.speed_max_um_per_s * 0.01);
        assert!(f1 >= bound && f1 < h / 2.0 + FLOOR_TOL_UM, "{f1}");
        assert!(f2 >= bound && f2 < f1, "{f2} {f1}");
        assert!(feasible(&g, 0.01, LIM, f1));
        assert!(!feasible(&g, 0.01, LIM, f1 - 2.0 * FLOOR_TOL_UM));
    }

    #[test]
    fn the_floor_of_a_fast_sine_is_its_excess_over_the_limit() {
        // A sine of amplitude A at w whose peak acceleration A w^2 exceeds
        // a_max: the best follower is a smaller sine of amplitude
        // a_max / w^2 in phase (acceleration saturates at the peaks), so
        // the floor is about A - a_max / w^2 (bang-bang does slightly
        // better; the floor must not be above this bound).
        let (amp, w) = (50.0, 2.0 * std::f64::consts::PI * 2.0);
        let g: Vec<f64> = (0..600)
            .map(|k| amp * (w * k as f64 * 0.005).sin())
            .collect();
        let lim = RobotLimits {
            speed_max_um_per_s: 2000.0,
            accel_max_um_per_s2: 2000.0,
        };
        let f = floor(&g, 0.005, lim).unwrap().max_error_um;
        let bound = amp - lim.accel_max_um_per_s2 / (w * w);
        assert!(
            f > 0.5 * bound && f <= bound + 0.5,
            "floor {f}, bound {bound}"
        );
    }

    #[test]
    fn bad_input_gives_none() {
        assert!(floor(&[0.0], 0.01, LIM).is_none());
        assert!(floor(&[0.0, f64::NAN], 0.01, LIM).is_none());
        assert!(floor(&[0.0, 1.0], 0.0, LIM).is_none());
        let bad = RobotLimits {
            accel_max_um_per_s2: -1.0,
            ..LIM
        };
        assert!(floor(&[0.0, 1.0], 0.01, bad).is_none());
    }
}
