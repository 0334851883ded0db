//! The hidden physics of one grasp: robot motion, contact loads, slip.
//!
//! Frames: the world has z up and the table at z = 0. The gripper frame has x
//! along the closing axis (normal to the pads), z along the approach axis
//! (towards the fingertips) and y completing it; its origin is the centre of
//! the pad contact. At the grasp orientation `R0`, z points down.
//!
//! Contact mechanics, per 1 ms step:
//! - The object loads the pads with `F = m (g − a_com)` (gravity and inertia in
//!   the gripper frame, `a_com` including the wrist's angular motion) and with
//!   a torque about the pad normal `τ = (r × F)_x − I α_x`, `r` the lever arm
//!   from the contact centre to the centre of mass.
//! - `N` is the grip force the fingers actually apply, not the command: a
//!   force-controlled gripper settles around its command (and short of it on
//!   soft objects), see [`Hidden::draw`].
//! - Two pads at normal force `N` resist shear up to `2 μ N` and torsion up to
//!   `2 μ N r_t`, `r_t` the mean distance of the contact pressure from the
//!   patch centre ([`Contact`]: a Hertzian disc on a sphere, a Hertzian strip
//!   on a cylinder, the pad-filling face of a flat object). The load ratio is
//!   the elliptic limit-surface norm `λ = √((|F_t|/2μN)² + (τ/τ_max)²)`.
//! - λ < 1: stick, with an incipient-slip annulus at the rim whose stick radius
//!   is `c = a (1 − λ)^(1/3)` (Cattaneo–Mindlin) — what the GelSight markers show.
//!   λ ≥ 1: gross slip, which continues until λ falls below the kinetic ratio
//!   μ_k/μ_s; slip velocity grows with the excess load; the object slides along
//!   the shear and twists with the torque (turning its lever arm towards the
//!   load, which relieves it: a pendulum settling).
//! - A phase's outcome is `drop` when the object leaves the fingers (cumulative
//!   slide or twist past the drop thresholds), `slip` when the slide or twist
//!   within the phase passes the slip thresholds, else `pass`.

use crate::catalog::{ObjectSpec, PoseSpec, Surface};
use crate::config::{Physics, SimConfig};
use crate::rng::Rng;

pub type V3 = [f64; 3];

pub const G: f64 = 9.81;
/// Physics step.
pub const DT_NS: i64 = 1_000_000;
pub const DT: f64 = 1e-3;
/// Step of the oracle's shake re-simulations (coarser: it runs many times).
pub const ORACLE_DT: f64 = 2e-3;

pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
pub fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
pub fn norm(a: V3) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

/// A rotation matrix, row-major.
pub type M3 = [[f64; 3]; 3];

pub fn mat_vec(m: &M3, v: V3) -> V3 {
    [
        m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
        m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
        m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
    ]
}
pub fn mat_t_vec(m: &M3, v: V3) -> V3 {
    [
        m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2],
        m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2],
        m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2],
    ]
}
pub fn mat_mul(a: &M3, b: &M3) -> M3 {
    let mut r = [[0.0; 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    r
}
pub fn rot_x(t: f64) -> M3 {
    let (s, c) = t.sin_cos();
    [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]
}
pub fn rot_y(t: f64) -> M3 {
    let (s, c) = t.sin_cos();
    [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
}

/// Grasp orientation: closing axis = world x, approach axis = world −z.
pub const R0: M3 = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];

/// Gripper orientation for wrist tilts and the shake roll.
pub fn gripper_rotation(tilt_x: f64, tilt_y: f64, roll: f64) -> M3 {
    mat_mul(&mat_mul(&mat_mul(&R0, &rot_x(tilt_x)), &rot_y(tilt_y)), &rot_x(roll))
}

/// Minimum-jerk profile: s(u), s'(u), s''(u) for u clamped to [0, 1].
fn min_jerk(u: f64) -> (f64, f64, f64) {
    if u <= 0.0 {
        return (0.0, 0.0, 0.0);
    }
    if u >= 1.0 {
        return (1.0, 0.0, 0.0);
    }
    let u2 = u * u;
    let u3 = u2 * u;
    (
        10.0 * u3 - 15.0 * u3 * u + 6.0 * u3 * u2,
        30.0 * u2 - 60.0 * u3 + 30.0 * u3 * u,
        60.0 * u - 180.0 * u2 + 120.0 * u3,
    )
}

/// Timing of one episode, nanoseconds on the robot's sensor clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timing {
    pub start_ns: i64,
    /// Durations of grasping, pose, stability, retract, release.
    pub durations_ns: [i64; 5],
}

impl Timing {
    pub fn phase_start_ns(&self, i: usize) -> i64 {
        self.start_ns + self.durations_ns[..i].iter().sum::<i64>()
    }
    pub fn end_ns(&self) -> i64 {
        self.phase_start_ns(5)
    }
    pub fn duration_ns(&self) -> i64 {
        self.durations_ns.iter().sum()
    }
}

/// Per-rollout shake noise: what the oracle redraws.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shake {
    pub accel_mps2: f64,
    pub roll_rad: f64,
    pub hz: f64,
    pub phase_z: f64,
    pub phase_roll: f64,
}

impl Shake {
    pub fn draw(p: &Physics, rng: &mut Rng) -> Shake {
        Shake {
            accel_mps2: p.shake_accel_mps2 * rng.lognormal(p.shake_sigma),
            roll_rad: p.shake_roll_rad * rng.lognormal(p.shake_sigma),
            hz: rng.range(p.shake_hz_min, p.shake_hz_max),
            phase_z: rng.range(0.0, std::f64::consts::TAU),
            phase_roll: rng.range(0.0, std::f64::consts::TAU),
        }
    }
}

/// Half the side of a GelSight pad (a 20 mm square), metres.
pub const PAD_HALF_M: f64 = 0.01;

/// The contact patch on one pad, in the pad plane (y sideways, z along the
/// approach axis).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Contact {
    /// Half-extents of the patch along y and z, metres (a disc has both equal).
    pub half: [f64; 2],
    /// Ellipsoidal (Hertzian) pressure profile; false: even pressure (a flat face).
    pub hertzian: bool,
    /// Mean distance of the pressure from the centre: the torsional lever, metres.
    pub torsion_radius: f64,
    /// Peak indentation of the gel, metres (what the GelSight's shading shows).
    pub indentation_m: f64,
}

/// The hidden state of an episode that is fixed for its whole run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hidden {
    pub object: ObjectSpec,
    pub pose: PoseSpec,
    /// The commanded grip force (the episode's grasp-force level, [`crate::GraspForce`]), newtons.
    pub force_level_n: f64,
    /// The grip force the fingers actually apply once closed, newtons.
    pub actual_force_n: f64,
    pub friction: f64,
    /// Lever arm at rest, gripper frame: (0, sideways placement, along approach).
    pub lever: V3,
    /// Moment of inertia about the pad normal through the centre of mass.
    pub inertia_x: f64,
    /// Contact height of the grasp point when the object stands on the table.
    pub grasp_height_m: f64,
    /// This episode's effective gel modulus E*, pascals (gel batch, wear, temperature).
    pub gel_modulus_pa: f64,
}

impl Hidden {
    pub fn draw(object: ObjectSpec, pose: PoseSpec, force_level_n: f64, p: &Physics, rng: &mut Rng) -> Hidden {
        let friction = Self::draw_friction(&object, p, rng);
        let (lever, grasp_height_m) = Self::draw_placement(&object, p, rng);
        let inertia_x = object.mass_kg * (object.depth_m.powi(2) + object.length_m.powi(2)) / 12.0;
        let actual_force_n = Self::draw_actual_force(&object, force_level_n, p, rng);
        let gel_modulus_pa = p.gel_modulus_pa * rng.lognormal(p.gel_modulus_sigma);
        Hidden {
            object,
            pose,
            force_level_n,
            actual_force_n,
            friction,
            lever,
            inertia_x,
            grasp_height_m,
            gel_modulus_pa,
        }
    }

    /// The friction coefficient of one grasp: the object's median times a
    /// log-normal spread (surface state, dust, where the pads land).
    pub fn draw_friction(object: &ObjectSpec, p: &Physics, rng: &mut Rng) -> f64 {
        let median = if p.object_friction_share == 1.0 {
            object.friction
        } else {
            object.friction.powf(p.object_friction_share) * catalog_friction_mean().powf(1.0 - p.object_friction_share)
        };
        p.friction_scale * median * rng.lognormal(object.friction_spread)
    }

    /// Where the pads land on the object: the lever arm at rest from the
    /// grasp to the centre of mass — sideways `placement_sigma_m`, along the
    /// object `lever_sigma_m` about its `com_offset_m`, kept on the object's
    /// upper half — and the grasp point's height when the object stands on
    /// the table.
    pub fn draw_placement(object: &ObjectSpec, p: &Physics, rng: &mut Rng) -> (V3, f64) {
        let side = p.placement_sigma_m * rng.normal();
        let along = (object.com_offset_m + p.lever_sigma_m * rng.normal()).clamp(0.0, object.length_m * 0.45);
        ([0.0, side, along], along + object.length_m / 2.0)
    }
}

/// The geometric mean of the catalog's median frictions
/// ([`Physics::object_friction_share`]'s common surface).
pub fn catalog_friction_mean() -> f64 {
    let n = crate::catalog::OBJECTS.len() as f64;
    (crate::catalog::OBJECTS.iter().map(|o| o.friction.ln()).sum::<f64>() / n).exp()
}

impl Hidden {
    /// The grip force one grasp actually applies for a command: the force
    /// loop settles within `force_sigma` (log-normal) of the command, and a
    /// soft object gives way under the fingers so that up to
    /// `soft_force_loss` of the command never builds up.
    pub fn draw_actual_force(object: &ObjectSpec, command_n: f64, p: &Physics, rng: &mut Rng) -> f64 {
        command_n * (1.0 - p.soft_force_loss * object.softness) * rng.lognormal(p.force_sigma)
    }

    /// The same grasp with what no sensor observes — the friction
    /// coefficient and the actual grip force — redrawn from their priors:
    /// one rollout of the observable oracle.
    pub fn redraw_unobservable(&self, p: &Physics, rng: &mut Rng) -> Hidden {
        Hidden {
            friction: Self::draw_friction(&self.object, p, rng),
            actual_force_n: Self::draw_actual_force(&self.object, self.force_level_n, p, rng),
            ..*self
        }
    }

    /// As [`Hidden::redraw_unobservable`], and the grasp's placement on the
    /// object too — the lever arm from the grasp to the centre of mass (its
    /// sideways and along-the-object offsets) drawn again from their priors
    /// ([`Hidden::draw_placement`], as [`Hidden::draw`] draws it): one rollout
    /// of [`lever_blind_oracle`].
    pub fn redraw_unobservable_and_placement(&self, p: &Physics, rng: &mut Rng) -> Hidden {
        let (lever, grasp_height_m) = Self::draw_placement(&self.object, p, rng);
        Hidden { lever, grasp_height_m, ..self.redraw_unobservable(p, rng) }
    }

    /// As [`Hidden::redraw_unobservable`] for an object no model has seen:
    /// the friction is drawn from the prior of another object of `catalog`
    /// (drawn uniformly among those with another name; its median and
    /// spread), because an unseen object's surface is not known from earlier
    /// grasps of it, while its geometry, mass and softness — which the sensors
    /// show — stay this object's. One rollout of [`unseen_object_oracle`].
    pub fn redraw_unobservable_unseen(&self, p: &Physics, catalog: &[ObjectSpec], rng: &mut Rng) -> Hidden {
        let others: Vec<&ObjectSpec> = catalog.iter().filter(|o| o.name != self.object.name).collect();
        let surface = if others.is_empty() { &self.object } else { others[rng.below(others.len() as u64) as usize] };
        Hidden {
            friction: Self::draw_friction(surface, p, rng),
            actual_force_n: Self::draw_actual_force(&self.object, self.force_level_n, p, rng),
            ..*self
        }
    }

    pub fn lever_arm_m(&self) -> f64 {
        norm(self.lever)
    }

    /// The contact patch at normal force `n` (Hertz for curved surfaces,
    /// K. L. Johnson, *Contact Mechanics*, §4.2 and §5.2 — disc radius
    /// `a = (3NR/4E*)^(1/3)`, strip half-width `b = (4NR/πLE*)^(1/2)`; a flat
    /// face fills the pad up to its own extent, conforming a little further
    /// as the force rises). Patches are clipped to the pad.
    pub fn contact(&self, n: f64) -> Contact {
        let n = n.max(0.0);
        let e = self.gel_modulus_pa;
        let o = &self.object;
        // The face under the pad cannot be larger than the object.
        let face = [(o.depth_m / 2.0).min(PAD_HALF_M), (o.length_m / 2.0).min(PAD_HALF_M)];
        match o.surface {
            Surface::Sphere(r) => {
                let a = (3.0 * n * r / (4.0 * e)).cbrt().clamp(1e-4, face[0].min(face[1]));
                Contact { half: [a, a], hertzian: true, torsion_radius: 3.0 * std::f64::consts::PI / 16.0 * a, indentation_m: a * a / r }
            }
            Surface::Cylinder(r) => {
                let len = 2.0 * face[1];
                let b = (4.0 * n * r / (std::f64::consts::PI * len * e)).sqrt().clamp(1e-4, face[0]);
                // A strip of half-length l: the pressure's mean distance from
                // the centre is about l/2 along it, widened by b.
                let l = face[1];
                Contact {
                    half: [b, l],
                    hertzian: true,
                    torsion_radius: 0.5 * l + 0.3 * b,
                    indentation_m: b * b / (2.0 * r),
                }
            }
            Surface::Flat => {
                // Gel conforming to a flat face: 80 % of the face at first
                // touch, all of it by ~20 N.
                let fill = 0.8 + 0.2 * (1.0 - (-n / 10.0).exp());
                let half = [(face[0] * fill).max(1e-4), (face[1] * fill).max(1e-4)];
                // Uniform pressure on a rectangle: mean distance ≈ 0.38 (hy + hz)
                // (0.765 h for a square of half-side h).
                let area = 4.0 * half[0] * half[1];
                Contact { half, hertzian: false, torsion_radius: 0.38 * (half[0] + half[1]), indentation_m: n / area / e * 2e-3 }
            }
        }
    }
}

/// Commanded kinematics at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Kinematics {
    /// Contact-centre position, world, m; its velocity and acceleration.
    pub pos: V3,
    pub vel: V3,
    pub acc: V3,
    pub tilt_x: f64,
    pub tilt_y: f64,
    pub roll: f64,
    pub tilt_x_rate: f64,
    pub tilt_y_rate: f64,
    pub roll_rate: f64,
    /// Angular acceleration about the gripper's closing axis.
    pub alpha_x: f64,
    /// Grip normal force commanded onto the object, N.
    pub normal_n: f64,
    /// 0 = fully open, 1 = closed on the object.
    pub closure: f64,
    /// Fraction of the object's load carried by the pads (0 while it rests on the table).
    pub load_share: f64,
    /// Fingers have released the object for good.
    pub released: bool,
}

const APPROACH_HEIGHT: f64 = 0.35;
const LIFT_HEIGHT: f64 = 0.32;

/// Phase-relative motion program of the robot.
pub fn kinematics(h: &Hidden, timing: &Timing, shake: &Shake, t_ns: i64) -> Kinematics {
    let mut k = Kinematics::default();
    let zg = h.grasp_height_m;
    let phase_of = |i: usize| {
        let t0 = timing.phase_start_ns(i);
        let d = timing.durations_ns[i] as f64 * 1e-9;
        (((t_ns - t0) as f64 * 1e-9) / d, d)
    };
    let set_z = |k: &mut Kinematics, z0: f64, z1: f64, u: f64, d: f64| {
        let (s, sd, sdd) = min_jerk(u);
        k.pos = [0.0, 0.0, z0 + (z1 - z0) * s];
        k.vel = [0.0, 0.0, (z1 - z0) * sd / d];
        k.acc = [0.0, 0.0, (z1 - z0) * sdd / (d * d)];
    };
    let f = h.actual_force_n;
    let i = (0..5).rev().find(|&i| t_ns >= timing.phase_start_ns(i)).unwrap_or(0);
    let (u, d) = phase_of(i);
    match i {
        0 => {
            // Grasping: approach (0–40 %), close (40–60 %), lift (60–100 %).
            if u < 0.4 {
                set_z(&mut k, APPROACH_HEIGHT, zg, u / 0.4, 0.4 * d);
            } else if u < 0.6 {
                k.pos = [0.0, 0.0, zg];
                let (s, _, _) = min_jerk((u - 0.4) / 0.2);
                k.closure = s;
                k.normal_n = f * min_jerk((u - 0.5) / 0.1).0;
            } else {
                set_z(&mut k, zg, LIFT_HEIGHT, (u - 0.6) / 0.4, 0.4 * d);
                k.closure = 1.0;
                k.normal_n = f;
                k.load_share = min_jerk((u - 0.6) / 0.08).0;
            }
        }
        1 => {
            // Pose: turn the wrist to the holding pose over 90 % of the phase.
            let (s, sd, sdd) = min_jerk(u / 0.9);
            let dd = 0.9 * d;
            k.pos = [0.0, 0.0, LIFT_HEIGHT];
            k.tilt_x = h.pose.tilt_x * s;
            k.tilt_y = h.pose.tilt_y * s;
            k.tilt_x_rate = h.pose.tilt_x * sd / dd;
            k.tilt_y_rate = h.pose.tilt_y * sd / dd;
            k.alpha_x = h.pose.tilt_x * sdd / (dd * dd);
            k.closure = 1.0;
            k.normal_n = f;
            k.load_share = 1.0;
        }
        2 => {
            // Stability: shake vertically and in wrist roll, ramped in and out.
            let t = u * d;
            let env = min_jerk(t / 0.6).0 * min_jerk((d - t) / 0.6).0;
            let w = std::f64::consts::TAU * shake.hz;
            let z_amp = shake.accel_mps2 / (w * w);
            let (sz, cz) = (w * t + shake.phase_z).sin_cos();
            let (sr, cr) = (w * t + shake.phase_roll).sin_cos();
            k.pos = [0.0, 0.0, LIFT_HEIGHT + env * z_amp * sz];
            k.vel = [0.0, 0.0, env * z_amp * w * cz];
            k.acc = [0.0, 0.0, -env * shake.accel_mps2 * sz];
            k.tilt_x = h.pose.tilt_x;
            k.tilt_y = h.pose.tilt_y;
            k.roll = env * shake.roll_rad * sr;
            k.roll_rate = env * shake.roll_rad * w * cr;
            k.alpha_x = -env * shake.roll_rad * w * w * sr;
            k.closure = 1.0;
            k.normal_n = f;
            k.load_share = 1.0;
        }
        3 => {
            // Retract: back to the upright orientation.
            let (s, sd, sdd) = min_jerk(u / 0.9);
            let dd = 0.9 * d;
            k.pos = [0.0, 0.0, LIFT_HEIGHT];
            k.tilt_x = h.pose.tilt_x * (1.0 - s);
            k.tilt_y = h.pose.tilt_y * (1.0 - s);
            k.tilt_x_rate = -h.pose.tilt_x * sd / dd;
            k.tilt_y_rate = -h.pose.tilt_y * sd / dd;
            k.alpha_x = -h.pose.tilt_x * sdd / (dd * dd);
            k.closure = 1.0;
            k.normal_n = f;
            k.load_share = 1.0;
        }
        _ => {
            // Release: lower onto the table (0–60 %), open (60–80 %), rise.
            if u < 0.6 {
                set_z(&mut k, LIFT_HEIGHT, zg, u / 0.6, 0.6 * d);
                k.closure = 1.0;
                k.normal_n = f;
                k.load_share = 1.0 - min_jerk((u - 0.52) / 0.08).0;
            } else if u < 0.8 {
                k.pos = [0.0, 0.0, zg];
                let s = min_jerk((u - 0.6) / 0.2).0;
                k.closure = 1.0 - s;
                k.normal_n = f * (1.0 - min_jerk((u - 0.6) / 0.1).0);
                k.released = true;
            } else {
                set_z(&mut k, zg, APPROACH_HEIGHT, (u - 0.8) / 0.2, 0.2 * d);
                k.released = true;
            }
        }
    }
    k
}

/// Contact loads for a kinematic state and the object's current lever arm.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Loads {
    /// Force the object puts on the pads, gripper frame (x is normal, y/z shear).
    pub force: V3,
    /// Torque about the pad normal.
    pub torque_x: f64,
    pub shear_capacity: f64,
    pub torsion_capacity: f64,
    pub contact: Contact,
    /// Load ratio λ.
    pub ratio: f64,
    pub shear_ratio: f64,
    pub torsion_ratio: f64,
}

pub fn loads(h: &Hidden, k: &Kinematics, lever: V3) -> Loads {
    let r = gripper_rotation(k.tilt_x, k.tilt_y, k.roll);
    let g_g = mat_t_vec(&r, [0.0, 0.0, -G]);
    let a_g = mat_t_vec(&r, k.acc);
    let omega = [k.roll_rate + k.tilt_x_rate, 0.0, 0.0];
    let alpha = [k.alpha_x, 0.0, 0.0];
    let a_com = add(add(a_g, cross(alpha, lever)), cross(omega, cross(omega, lever)));
    let m = h.object.mass_kg;
    let force = scale(sub(g_g, a_com), m * k.load_share);
    let torque_x = (cross(lever, force)[0] - h.inertia_x * k.alpha_x) * k.load_share;
    let n = k.normal_n;
    let contact = h.contact(n);
    let shear_capacity = 2.0 * h.friction * n;
    let torsion_capacity = 2.0 * h.friction * n * contact.torsion_radius;
    let shear = (force[1] * force[1] + force[2] * force[2]).sqrt();
    let (shear_ratio, torsion_ratio) = if k.load_share <= 0.0 {
        (0.0, 0.0)
    } else if n <= 1e-9 {
        (f64::INFINITY, f64::INFINITY)
    } else {
        (shear / shear_capacity, torque_x.abs() / torsion_capacity)
    };
    Loads {
        force,
        torque_x,
        shear_capacity,
        torsion_capacity,
        contact,
        ratio: (shear_ratio * shear_ratio + torsion_ratio * torsion_ratio).sqrt(),
        shear_ratio,
        torsion_ratio,
    }
}

/// Slip state of the object in the hand.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SlipState {
    /// Slide of the centre of mass in the pad plane, gripper frame.
    pub offset: V3,
    /// Twist about the pad normal, radians.
    pub twist: f64,
    pub slipping: bool,
    pub dropped: bool,
    /// Current slide speed (m/s) and twist rate (rad/s).
    pub slide_speed: f64,
    pub twist_rate: f64,
}

impl SlipState {
    /// Current lever arm: rest lever twisted, plus the slide.
    pub fn lever(&self, h: &Hidden) -> V3 {
        add(mat_vec(&rot_x(self.twist), h.lever), self.offset)
    }

    /// Advances the contact by `dt` under `loads`; returns the (slide, twist)
    /// increments.
    pub fn step(&mut self, p: &Physics, l: &Loads, dt: f64) -> (f64, f64) {
        if self.dropped {
            self.slipping = false;
            return (0.0, 0.0);
        }
        if !self.slipping && l.ratio >= 1.0 {
            self.slipping = true;
        } else if self.slipping && l.ratio < p.kinetic_ratio {
            self.slipping = false;
        }
        self.slide_speed = 0.0;
        self.twist_rate = 0.0;
        if !self.slipping {
            return (0.0, 0.0);
        }
        let excess = ((l.ratio - p.kinetic_ratio) / p.kinetic_ratio).min(50.0);
        let shear_share = if l.ratio.is_finite() { l.shear_ratio / l.ratio } else { 1.0 };
        let twist_share = if l.ratio.is_finite() { l.torsion_ratio / l.ratio } else { 1.0 };
        let v = p.slip_speed_mps * excess * shear_share;
        let w = p.twist_speed_radps * excess * twist_share * l.torque_x.signum();
        let shear = (l.force[1] * l.force[1] + l.force[2] * l.force[2]).sqrt();
        if shear > 1e-12 {
            self.offset[1] += v * dt * l.force[1] / shear;
            self.offset[2] += v * dt * l.force[2] / shear;
        }
        self.twist += w * dt;
        self.slide_speed = v;
        self.twist_rate = w;
        if norm(self.offset) >= p.drop_threshold_m || self.twist.abs() >= p.drop_threshold_rad {
            self.dropped = true;
            self.slipping = false;
        }
        (v * dt, (w * dt).abs())
    }
}

/// What happened in one phase.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PhaseTally {
    pub slide_m: f64,
    pub twist_rad: f64,
    pub dropped_here: bool,
    pub in_hand_at_start: bool,
    /// First time (ns) gross slip began in the phase.
    pub first_slip_ns: Option<i64>,
    pub max_ratio: f64,
}

impl PhaseTally {
    pub fn outcome(&self, p: &Physics) -> Option<temu_schemas::Outcome> {
        use temu_schemas::Outcome;
        if !self.in_hand_at_start {
            None
        } else if self.dropped_here {
            Some(Outcome::Drop)
        } else if self.slide_m >= p.slip_threshold_m || self.twist_rad >= p.slip_threshold_rad {
            Some(Outcome::Slip)
        } else {
            Some(Outcome::Pass)
        }
    }
}

/// One physics sample of the episode's trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Sample {
    pub kin: Kinematics,
    pub loads: Loads,
    pub slip: SlipState,
    /// The object is held (grasped, lifted share > 0 or resting in closed fingers, not dropped).
    pub in_hand: bool,
    /// World position where the object lies after a drop.
    pub resting_at: Option<V3>,
}

/// The simulated physics of a whole episode, one sample per millisecond.
#[derive(Debug, Clone)]
pub struct Trajectory {
    pub samples: Vec<Sample>,
    pub tallies: [PhaseTally; 5],
    pub shake: Shake,
    /// Slip state when the stability phase started (the oracle's starting point).
    pub at_stability: SlipState,
}

impl Trajectory {
    /// The sample at `t_ns` (episode clock), clamped to the episode.
    pub fn at(&self, timing: &Timing, t_ns: i64) -> &Sample {
        let i = ((t_ns - timing.start_ns) / DT_NS).clamp(0, self.samples.len() as i64 - 1) as usize;
        &self.samples[i]
    }
}

/// Runs the episode's physics.
pub fn simulate(h: &Hidden, cfg: &SimConfig, timing: &Timing, shake: Shake) -> Trajectory {
    let p = &cfg.physics;
    let n = (timing.duration_ns() / DT_NS) as usize;
    let mut samples = Vec::with_capacity(n);
    let mut slip = SlipState::default();
    let mut tallies = [PhaseTally::default(); 5];
    let mut phase = usize::MAX;
    let mut at_stability = SlipState::default();
    let mut resting_at = None;
    for step in 0..n {
        let t_ns = timing.start_ns + step as i64 * DT_NS;
        let kin = kinematics(h, timing, &shake, t_ns);
        let ph = (0..5).rev().find(|&i| t_ns >= timing.phase_start_ns(i)).unwrap_or(0);
        if ph != phase {
            phase = ph;
            tallies[ph].in_hand_at_start = !slip.dropped;
            if ph == 2 {
                at_stability = slip;
            }
        }
        let was_dropped = slip.dropped;
        let l = loads(h, &kin, slip.lever(h));
        let was_slipping = slip.slipping;
        let (ds, dw) = if kin.released { (0.0, 0.0) } else { slip.step(p, &l, DT) };
        let t = &mut tallies[ph];
        t.slide_m += ds;
        t.twist_rad += dw;
        if kin.load_share > 0.0 && !slip.dropped {
            t.max_ratio = t.max_ratio.max(l.ratio);
        }
        if slip.slipping && !was_slipping && t.first_slip_ns.is_none() {
            t.first_slip_ns = Some(t_ns);
        }
        if slip.dropped && !was_dropped {
            t.dropped_here = true;
            let r = gripper_rotation(kin.tilt_x, kin.tilt_y, kin.roll);
            let com = add(kin.pos, mat_vec(&r, slip.lever(h)));
            resting_at = Some([com[0], com[1], h.object.length_m / 2.0]);
        }
        let in_hand = !slip.dropped && !kin.released && kin.closure >= 1.0;
        samples.push(Sample { kin, loads: l, slip, in_hand, resting_at });
    }
    Trajectory { samples, tallies, shake, at_stability }
}

/// Re-simulates only the stability phase from `start` with another shake;
/// returns whether the phase ends unstable (slip or drop).
pub fn stability_rollout(h: &Hidden, cfg: &SimConfig, timing: &Timing, start: SlipState, shake: Shake) -> bool {
    let p = &cfg.physics;
    let t0 = timing.phase_start_ns(2);
    let steps = (timing.durations_ns[2] as f64 * 1e-9 / ORACLE_DT) as usize;
    let mut slip = start;
    let mut tally = PhaseTally { in_hand_at_start: !slip.dropped, ..Default::default() };
    for step in 0..steps {
        let t_ns = t0 + (step as f64 * ORACLE_DT * 1e9) as i64;
        let kin = kinematics(h, timing, &shake, t_ns);
        let l = loads(h, &kin, slip.lever(h));
        let (ds, dw) = slip.step(p, &l, ORACLE_DT);
        tally.slide_m += ds;
        tally.twist_rad += dw;
        if slip.dropped {
            tally.dropped_here = true;
            break;
        }
    }
    tally.outcome(p).is_some_and(|o| o.is_unstable())
}

/// P(unstable) over `cfg.oracle_rollouts` fresh shakes of `redraw(h)` (each
/// rollout redraws, then draws its shake); `None` when the object was already
/// gone before the shake.
fn rollouts(
    h: &Hidden,
    cfg: &SimConfig,
    timing: &Timing,
    at_stability: SlipState,
    rng: &mut Rng,
    redraw: impl Fn(&Hidden, &mut Rng) -> Hidden,
) -> Option<f64> {
    if at_stability.dropped {
        return None;
    }
    let k = cfg.oracle_rollouts.max(1);
    let unstable = (0..k)
        .filter(|_| {
            let redrawn = redraw(h, rng);
            let shake = Shake::draw(&cfg.physics, rng);
            stability_rollout(&redrawn, cfg, timing, at_stability, shake)
        })
        .count();
    Some(unstable as f64 / k as f64)
}

/// The full-information oracle: P(unstable | hidden physics and the state at
/// the start of the stability phase), from `rollouts` fresh shakes. `None`
/// when the object was already gone before the shake.
pub fn oracle(h: &Hidden, cfg: &SimConfig, timing: &Timing, at_stability: SlipState, rng: &mut Rng) -> Option<f64> {
    rollouts(h, cfg, timing, at_stability, rng, |h, _| *h)
}

/// The observable oracle: like [`oracle`], but each rollout also redraws what
/// no sensor observes — the friction coefficient and the actual grip force —
/// from their priors ([`Hidden::redraw_unobservable`]), keeping what the
/// sensors do see (object, pose, command, lever arm, the state at the start
/// of the shake). A model that reads every sensor perfectly can do about as
/// well as this; the full-information oracle is out of any model's reach.
pub fn observable_oracle(
    h: &Hidden,
    cfg: &SimConfig,
    timing: &Timing,
    at_stability: SlipState,
    rng: &mut Rng,
) -> Option<f64> {
    rollouts(h, cfg, timing, at_stability, rng, |h, rng| h.redraw_unobservable(&cfg.physics, rng))
}

/// The observable oracle without the lever arm: each rollout also redraws
/// where on the object the grasp sits ([`Hidden::redraw_unobservable_and_placement`]).
/// The observable oracle keeps the exact lever arm, which the sensors show only
/// through the wrist torque of the object's weight (a few hundredths of a
/// newton-metre, against the sensor's 0.01 N·m noise and 0.04 N·m bias) and
/// the camera; a model reading the sensors lies between the two as far as they
/// show it. Not on the ground-truth event: `calibrate` prints it.
pub fn lever_blind_oracle(h: &Hidden, cfg: &SimConfig, timing: &Timing, at_stability: SlipState, rng: &mut Rng) -> Option<f64> {
    rollouts(h, cfg, timing, at_stability, rng, |h, rng| h.redraw_unobservable_and_placement(&cfg.physics, rng))
}

/// The observable oracle of a model that has never seen the object (a
/// leave-objects-out test): each rollout's friction comes from another
/// object's prior ([`Hidden::redraw_unobservable_unseen`]), since the object's
/// own median friction is learnt only from grasps of it. A model reading the
/// sensors perfectly lies between this and [`observable_oracle`] on unseen
/// objects, above this one as far as its sensors reveal the friction itself
/// (the tactile stick/slip pattern shows the load ratio, with noise). Not on
/// the ground-truth event: `calibrate` prints it.
pub fn unseen_object_oracle(
    h: &Hidden,
    cfg: &SimConfig,
    timing: &Timing,
    at_stability: SlipState,
    catalog: &[ObjectSpec],
    rng: &mut Rng,
) -> Option<f64> {
    rollouts(h, cfg, timing, at_stability, rng, |h, rng| h.redraw_unobservable_unseen(&cfg.physics, catalog, rng))
}
