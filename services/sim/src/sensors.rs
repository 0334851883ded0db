//! Sensor models: what each modality sees of the hidden state, with noise.
//!
//! No sensor sees the label, the friction coefficient or the actual grip
//! force. Each sees part of the physics, through the imperfections of the
//! instrument PoseIt used (a Weiss WSG 50 gripper with GelSight fingertips, a
//! wrist force/torque sensor, RGB cameras). Figures marked *assumed* are
//! plausible values for that class of instrument where no datasheet figure
//! applies; the others name their source.
//!
//! - GelSight ([`tactile`]): the contact patch, whose geometry follows the
//!   object's surface ([`crate::physics::Contact`]: a Hertzian disc on a
//!   sphere, a strip on a cylinder, the pad-filling face of a flat object);
//!   shading from the surface's slope (what photometric-stereo lighting
//!   shows — a flat face barely shades inside, a ball shades the same at any
//!   force, only its patch grows), scaled by a per-episode gel/LED gain
//!   (log-normal σ 0.15, *assumed*); the object's surface texture; a 6 × 6
//!   marker grid displaced by the elastic shear and twist through a
//!   per-episode pad stiffness (log-normal σ 0.25, *assumed*) with 80 µm
//!   tracking noise (*assumed*) — the twist's stiffness fixed, or with
//!   `physics.gel_twist = "contact"` the contact patch's
//!   ([`crate::config::GelTwist`]); the incipient-slip annulus (markers there lag
//!   the stick region) whose extent follows a *noisy* load ratio (per-episode
//!   log-normal σ 0.25 and per-frame σ 0.1, *assumed*: the local friction
//!   under the pad is not the grasp's mean); per-pixel sensor noise σ 2 DN and
//!   1 % exposure flicker.
//! - Cameras ([`camera`]): gripper and object (colour and size reveal the
//!   object, its extent the lever arm); the object drifts and tilts when it
//!   slips and falls when it drops. Orthographic views: full (oblique), side,
//!   top. Per-episode illumination (log-normal σ 0.15 overall, 3 % per
//!   channel), 2 % per-frame flicker, a per-episode camera offset of 1 % of
//!   the width and 0.3 % per-frame jitter, per-pixel noise σ 3 DN (*assumed*,
//!   a webcam-class sensor). Each pixel takes the colour at its centre (edges
//!   move in whole pixels), or with `resolutions.camera_samples` n > 1 the
//!   share of each shape among n × n points in it, as a real pixel integrates
//!   the light on it.
//! - Force/torque at the wrist ([`force_torque`]): gravity and inertia of
//!   the tool (a WSG 50 weighs about 1.2 kg — Weiss's datasheet figure as
//!   recalled, not checked against a stored source; with fingers and flange
//!   1.35 kg, ±30 g and ±5 mm of centre of mass per robot) and of the
//!   object; a per-robot crosstalk matrix (2 % off-diagonal, *assumed*); a
//!   per-episode bias (1 N, 0.04 N·m: the sensor is not re-zeroed between
//!   grasps, *assumed*) and linear thermal drift (0.02 N/s, 0.001 N·m/s,
//!   *assumed*); white noise 0.2 N, 0.01 N·m (twice the 0.1 N / 0.005 N·m
//!   signal noise recalled from the Robotiq FT 300 datasheet, not checked
//!   against a stored source, for an unfiltered 100 Hz stream); stick–slip
//!   vibration while slipping.
//! - Gripper ([`gripper`]): width (object width less pad and object
//!   compression) with noise and quantised to 0.1 mm (*assumed* for the
//!   WSG 50's reported position); the measured force — the motor-current
//!   estimate of the *actual* force, through a gearbox whose friction varies
//!   from grasp to grasp: a per-episode gain error (log-normal σ 0.25) and
//!   0.5 N noise, quantised to 0.1 N (*assumed*) — so the actual force stays
//!   unobserved, as the observable oracle takes it; the force command.
//! - Joints ([`joints`]): the motion program — move to pose, shake — with
//!   encoder noise.

use temu_schemas::{ForceTorque, GripperState, Header, ImageEncoding, ImageFrame, JointState};

use crate::catalog::Surface;
use crate::config::{GelTwist, ImageSize};
use crate::physics::{add, gripper_rotation, mat_vec, Hidden, Sample, M3, PAD_HALF_M, V3, G};
use crate::rng::Rng;

/// Width of the open gripper, metres.
pub const OPEN_WIDTH_M: f64 = 0.085;
/// Nominal mass of gripper + fingers + flange beyond the F/T sensor.
const TOOL_MASS_KG: f64 = 1.35;
/// Nominal tool centre of mass and contact centre, from the F/T sensor, gripper frame.
const TOOL_COM: V3 = [0.0, 0.0, 0.07];
const CONTACT_FROM_SENSOR: V3 = [0.0, 0.0, 0.15];
/// GelSight pad side length, metres.
const PAD_SIDE_M: f64 = 2.0 * PAD_HALF_M;
/// Marker tracking noise on the gel, metres.
const MARKER_NOISE_M: f64 = 80e-6;
/// Gripper width and force reporting steps.
const WIDTH_STEP_M: f64 = 1e-4;
const FORCE_STEP_N: f64 = 0.1;

/// Constant per-robot sensor properties: the GelSight background (the
/// pre-contact frame the seeds subtract), the F/T sensor's calibration error
/// and the tool it carries.
#[derive(Debug, Clone)]
pub struct SensorRig {
    pub tactile_base: [f32; 3],
    pub tactile_gradient: [f32; 2],
    /// Force and torque crosstalk: identity plus small off-diagonal errors.
    pub ft_crosstalk: [M3; 2],
    pub tool_mass_kg: f64,
    pub tool_com: V3,
}

impl SensorRig {
    pub fn new(rng: &mut Rng) -> SensorRig {
        let tactile_base = [
            (105.0 + 10.0 * rng.normal()) as f32,
            (100.0 + 10.0 * rng.normal()) as f32,
            (150.0 + 10.0 * rng.normal()) as f32,
        ];
        let tactile_gradient = [(20.0 + 5.0 * rng.normal()) as f32, (15.0 + 5.0 * rng.normal()) as f32];
        let mut crosstalk = || {
            let mut m = [[0.0; 3]; 3];
            for (i, row) in m.iter_mut().enumerate() {
                for (j, v) in row.iter_mut().enumerate() {
                    *v = if i == j { 1.0 + 0.01 * rng.normal() } else { 0.02 * rng.normal() };
                }
            }
            m
        };
        let ft_crosstalk = [crosstalk(), crosstalk()];
        let tool_mass_kg = TOOL_MASS_KG + 0.03 * rng.normal();
        let tool_com = add(TOOL_COM, [0.005 * rng.normal(), 0.005 * rng.normal(), 0.005 * rng.normal()]);
        SensorRig { tactile_base, tactile_gradient, ft_crosstalk, tool_mass_kg, tool_com }
    }
}

/// Per-episode sensor state: offsets, gains and drifts that hold for one
/// grasp.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeBias {
    pub ft_force: V3,
    pub ft_torque: V3,
    /// Linear drift per second of the episode.
    pub ft_force_drift: V3,
    pub ft_torque_drift: V3,
    /// GelSight gel/LED gain and pad shear stiffness, relative.
    pub gel_gain: f64,
    pub pad_stiffness: f64,
    /// Log-factor between the true load ratio and the one the pad's stick
    /// region follows.
    pub ratio_bias: f64,
    /// Phase of the object's surface texture where the pads landed.
    pub texture_phase: f64,
    /// Camera illumination per channel, and each view's image offset (pixels
    /// as a fraction of the width).
    pub illumination: [f32; 3],
    pub camera_offset: [[f64; 2]; 3],
    /// Gain error of the gripper's force estimate.
    pub gripper_force_gain: f64,
}

impl EpisodeBias {
    pub fn draw(rng: &mut Rng) -> EpisodeBias {
        let mut v3 = |s: f64| [s * rng.normal(), s * rng.normal(), s * rng.normal()];
        let ft_force = v3(1.0);
        let ft_torque = v3(0.04);
        let ft_force_drift = v3(0.02);
        let ft_torque_drift = v3(0.001);
        let gel_gain = rng.lognormal(0.15);
        let pad_stiffness = rng.lognormal(0.25);
        let ratio_bias = 0.25 * rng.normal();
        let texture_phase = rng.range(0.0, std::f64::consts::TAU);
        let light = rng.lognormal(0.15);
        let illumination = [0, 1, 2].map(|_| (light * rng.lognormal(0.03)) as f32);
        let camera_offset = [0, 1, 2].map(|_| [0.01 * rng.normal(), 0.01 * rng.normal()]);
        let gripper_force_gain = rng.lognormal(0.25);
        EpisodeBias {
            ft_force,
            ft_torque,
            ft_force_drift,
            ft_torque_drift,
            gel_gain,
            pad_stiffness,
            ratio_bias,
            texture_phase,
            illumination,
            camera_offset,
            gripper_force_gain,
        }
    }
}

fn to_u8(v: f32) -> u8 {
    v.round().clamp(0.0, 255.0) as u8
}

/// A float RGB canvas.
struct Canvas {
    w: usize,
    h: usize,
    px: Vec<[f32; 3]>,
}

impl Canvas {
    fn new(size: ImageSize) -> Canvas {
        let (w, h) = (size.width as usize, size.height as usize);
        Canvas { w, h, px: vec![[0.0; 3]; w * h] }
    }

    /// Quantises to RGB8 under per-channel gains, adding per-pixel sensor
    /// noise of standard deviation `noise_dn` (cheap approximately-normal
    /// draws, four per call: the cost is per pixel).
    fn finish(self, header: Header, gain: [f32; 3], noise_dn: f32, rng: &mut Rng) -> ImageFrame {
        let mut data = Vec::with_capacity(self.w * self.h * 3);
        let mut noise = [0f32; 4];
        let mut used = 4;
        for p in &self.px {
            for (c, g) in p.iter().zip(gain) {
                if used == 4 {
                    noise = rng.pixel_noise4();
                    used = 0;
                }
                data.push(to_u8(c * g + noise_dn * noise[used]));
                used += 1;
            }
        }
        ImageFrame { header, width: self.w as u32, height: self.h as u32, encoding: ImageEncoding::Rgb8, data }
    }

    /// Fills the convex hull of `pts` (pixel coordinates) with `color`: each
    /// pixel tested at `samples` × `samples` points and blended by the share
    /// inside (1: the pixel's centre alone, the pixel taken or left whole).
    fn fill_convex(&mut self, pts: &[[f64; 2]], color: [f32; 3], samples: u32) {
        let hull = convex_hull(pts);
        if hull.len() < 3 {
            return;
        }
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for p in &hull {
            x0 = x0.min(p[0]);
            x1 = x1.max(p[0]);
            y0 = y0.min(p[1]);
            y1 = y1.max(p[1]);
        }
        let xs = x0.floor().max(0.0) as usize;
        let xe = (x1.ceil().min(self.w as f64 - 1.0)).max(-1.0);
        let ys = y0.floor().max(0.0) as usize;
        let ye = (y1.ceil().min(self.h as f64 - 1.0)).max(-1.0);
        if xe < 0.0 || ye < 0.0 {
            return;
        }
        // Each edge: its start, its direction and its length.
        let edges: Vec<([f64; 2], [f64; 2], f64)> = (0..hull.len())
            .map(|i| {
                let (a, b) = (hull[i], hull[(i + 1) % hull.len()]);
                let d = [b[0] - a[0], b[1] - a[1]];
                (a, d, d[0].hypot(d[1]).max(1e-12))
            })
            .collect();
        // How far inside an edge's line a point is, times the edge's length.
        let side = |&(a, d, _): &([f64; 2], [f64; 2], f64), q: [f64; 2]| d[0] * (q[1] - a[1]) - d[1] * (q[0] - a[0]);
        let inside = |q: [f64; 2]| edges.iter().all(|e| side(e, q) >= 0.0);
        let n = samples.max(1);
        const HALF_DIAGONAL: f64 = std::f64::consts::FRAC_1_SQRT_2;
        for y in ys..=ye as usize {
            for x in xs..=xe as usize {
                if n == 1 {
                    if inside([x as f64 + 0.5, y as f64 + 0.5]) {
                        self.px[y * self.w + x] = color;
                    }
                    continue;
                }
                // Distances of the pixel's centre from the edges' lines (positive
                // inside): a pixel wholly inside every edge or wholly outside one
                // needs no samples; only the pixels an edge crosses are sampled.
                let q = [x as f64 + 0.5, y as f64 + 0.5];
                let (mut nearest, mut outside) = (f64::MAX, false);
                for e in &edges {
                    let dist = side(e, q) / e.2;
                    nearest = nearest.min(dist);
                    outside |= dist <= -HALF_DIAGONAL;
                }
                let share = if outside {
                    0.0
                } else if nearest >= HALF_DIAGONAL {
                    1.0
                } else {
                    let step = 1.0 / n as f64;
                    let mut hit = 0u32;
                    for j in 0..n {
                        for i in 0..n {
                            hit += inside([x as f64 + (i as f64 + 0.5) * step, y as f64 + (j as f64 + 0.5) * step]) as u32;
                        }
                    }
                    hit as f32 / (n * n) as f32
                };
                if share > 0.0 {
                    let p = &mut self.px[y * self.w + x];
                    for (v, c) in p.iter_mut().zip(color) {
                        *v += share * (c - *v);
                    }
                }
            }
        }
    }
}

/// Andrew's monotone chain; counter-clockwise in a y-down image, no collinear points.
fn convex_hull(pts: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut p: Vec<[f64; 2]> = pts.iter().copied().filter(|q| q[0].is_finite() && q[1].is_finite()).collect();
    if p.len() < 3 {
        return p;
    }
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
    let mut lower: Vec<[f64; 2]> = Vec::new();
    for &q in &p {
        while lower.len() >= 2 && cross(lower[lower.len() - 2], lower[lower.len() - 1], q) <= 0.0 {
            lower.pop();
        }
        lower.push(q);
    }
    let mut upper: Vec<[f64; 2]> = Vec::new();
    for &q in p.iter().rev() {
        while upper.len() >= 2 && cross(upper[upper.len() - 2], upper[upper.len() - 1], q) <= 0.0 {
            upper.pop();
        }
        upper.push(q);
    }
    lower.pop();
    upper.pop();
    lower.extend(upper);
    lower
}

/// Spatial frequencies of an object's surface texture, cycles per metre
/// along the pad's y and z: fixed per object (a hash of its name).
fn texture_of(name: &str) -> [f64; 2] {
    let h = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3));
    let f = |bits: u64| 300.0 + 900.0 * ((bits & 0xFFFF) as f64 / 65535.0);
    [f(h), f(h >> 16)]
}

/// Most the gel twists before its patch slips, radians (*assumed*: under
/// [`GelTwist::Contact`] a tiny patch at first touch would otherwise spin the
/// marker grid).
const MAX_GEL_TWIST_RAD: f64 = 0.3;

/// `J / A` of a contact patch, m²: its polar moment of area over its area
/// ([`GelTwist::Contact`]).
fn twist_area_ratio(c: &crate::physics::Contact) -> f64 {
    let [hy, hz] = c.half;
    if c.hertzian && hy == hz {
        hy * hy / 2.0 // a disc
    } else {
        (hy * hy + hz * hz) / 3.0 // a rectangle: a cylinder's strip, a flat face
    }
}

/// Renders a GelSight frame.
pub fn tactile(
    rig: &SensorRig,
    bias: &EpisodeBias,
    h: &Hidden,
    s: &Sample,
    size: ImageSize,
    gel_twist: GelTwist,
    header: Header,
    rng: &mut Rng,
) -> ImageFrame {
    let mut c = Canvas::new(size);
    let (w, hh) = (c.w as f32, c.h as f32);
    for y in 0..c.h {
        for x in 0..c.w {
            let fx = x as f32 / w;
            let fy = y as f32 / hh;
            let b = rig.tactile_base;
            c.px[y * c.w + x] =
                [b[0] + rig.tactile_gradient[0] * fx, b[1] + rig.tactile_gradient[1] * fy, b[2] - 10.0 * fx * fy];
        }
    }
    let px_per_m = w as f64 / PAD_SIDE_M;
    let touching = s.kin.closure >= 1.0 && !s.slip.dropped && s.kin.normal_n > 0.05;
    // Contact centre: placement offset and the object's slide move the patch.
    let cx = w as f64 / 2.0 + (h.lever[1] + s.slip.offset[1]) * px_per_m * 0.5;
    let cy = hh as f64 / 2.0 + s.slip.offset[2] * px_per_m;
    let contact = s.loads.contact;
    let half_px = [
        (contact.half[0] * px_per_m).min(0.5 * w as f64),
        (contact.half[1] * px_per_m).min(0.5 * hh as f64),
    ];
    // The stick region follows the load ratio the pad feels, not the grasp's
    // mean: a per-episode and a per-frame error.
    let felt_ratio = s.loads.ratio * (bias.ratio_bias + 0.1 * rng.normal()).exp();
    let stick = if s.slip.slipping || !felt_ratio.is_finite() {
        0.0
    } else {
        let free = (1.0 - felt_ratio.min(1.0)).max(0.0);
        match h.object.surface {
            // Cattaneo–Mindlin: c/a = (1 − Q/μP)^(1/3) on a disc, (1 − Q/μP)^(1/2) on a strip.
            Surface::Sphere(_) => free.cbrt(),
            Surface::Cylinder(_) => free.sqrt(),
            // Even pressure: slip creeps in from the edges about linearly.
            Surface::Flat => free,
        }
    };
    // Normalised distance from the patch centre (1 = the rim).
    let rho = |dx_px: f64, dy_px: f64| -> f64 {
        let (u, v) = (dx_px / half_px[0].max(1e-6), dy_px / half_px[1].max(1e-6));
        match h.object.surface {
            Surface::Sphere(_) => (u * u + v * v).sqrt(),
            Surface::Cylinder(_) => u.abs().max(v.abs().powi(4)),
            Surface::Flat => u.abs().max(v.abs()),
        }
    };
    let gain = bias.gel_gain as f32;
    if touching && half_px[0].max(half_px[1]) > 0.5 {
        let tex = texture_of(h.object.name);
        // The face's slope at the pad (photometric stereo shows slopes):
        // a sphere and a cylinder slope as r / R; a flat face only at its rim.
        let rim_m = 0.6e-3;
        let x0 = (cx - half_px[0] - 1.0).floor().max(0.0) as usize;
        let x1 = ((cx + half_px[0] + 1.0).ceil() as usize).min(c.w);
        let y0 = (cy - half_px[1] - 1.0).floor().max(0.0) as usize;
        let y1 = ((cy + half_px[1] + 1.0).ceil() as usize).min(c.h);
        let press = 10.0 * (1.0 - (-contact.indentation_m / 0.2e-3).exp()) as f32;
        for y in y0..y1 {
            for x in x0..x1 {
                let dx = x as f64 + 0.5 - cx;
                let dy = y as f64 + 0.5 - cy;
                let r = rho(dx, dy);
                if r >= 1.0 {
                    continue;
                }
                let (mx, my) = (dx / px_per_m, dy / px_per_m);
                let slope = match h.object.surface {
                    Surface::Sphere(rad) => [mx / rad, my / rad],
                    Surface::Cylinder(rad) => [mx / rad, 0.0],
                    Surface::Flat => {
                        let ex = contact.half[0] - mx.abs();
                        let ey = contact.half[1] - my.abs();
                        let sx = if ex < rim_m { 0.15 * (1.0 - ex / rim_m) * mx.signum() } else { 0.0 };
                        let sy = if ey < rim_m { 0.15 * (1.0 - ey / rim_m) * my.signum() } else { 0.0 };
                        [sx, sy]
                    }
                };
                let texture = 6.0 * (std::f64::consts::TAU * (tex[0] * mx + tex[1] * my) + bias.texture_phase).sin() as f32;
                let p = &mut c.px[y * c.w + x];
                p[0] += gain * (200.0 * slope[0] as f32 + press + texture);
                p[1] += gain * (200.0 * slope[1] as f32 + press + texture);
                p[2] += gain * (0.8 * press + 0.5 * texture);
            }
        }
    }
    // Marker grid: 6 × 6 dots displaced by the shear field.
    let grid = 6;
    let spacing = w as f64 / grid as f64;
    let sigma = (0.022 * w as f64).max(0.5);
    let (shear_px, twist) = if touching {
        let k_shear = 2500.0 * bias.pad_stiffness; // N/m, pad shear stiffness
        let twist = match gel_twist {
            GelTwist::Fixed => s.loads.torque_x / (0.4 * bias.pad_stiffness), // 0.4 N·m/rad
            GelTwist::Contact => {
                let k_twist = k_shear * twist_area_ratio(&contact);
                (s.loads.torque_x / k_twist).clamp(-MAX_GEL_TWIST_RAD, MAX_GEL_TWIST_RAD)
            }
        };
        ([s.loads.force[1] / k_shear * px_per_m, s.loads.force[2] / k_shear * px_per_m], twist)
    } else {
        ([0.0, 0.0], 0.0)
    };
    let relax = if s.slip.slipping { 0.5 } else { 1.0 };
    let mean_half = 0.5 * (half_px[0] + half_px[1]);
    let jitter = MARKER_NOISE_M * px_per_m;
    for gy in 0..grid {
        for gx in 0..grid {
            let mx = (gx as f64 + 0.5) * spacing;
            let my = (gy as f64 + 0.5) * (hh as f64 / grid as f64);
            let (rx, ry) = (mx - cx, my - cy);
            let r = rho(rx, ry);
            let share = if !touching {
                0.0
            } else if r <= stick {
                1.0
            } else if r <= 1.0 {
                1.0 - 0.7 * (r - stick) / (1.0 - stick).max(1e-6)
            } else {
                0.3 * (-(r - 1.0) * mean_half / (0.15 * w as f64)).exp()
            } * relax;
            let ux = share * (shear_px[0] - twist * ry);
            let uy = share * (shear_px[1] + twist * rx);
            let (px, py) = (mx + ux + jitter * rng.normal(), my + uy + jitter * rng.normal());
            let reach = (3.0 * sigma).ceil() as i64;
            for yy in (py as i64 - reach).max(0)..=(py as i64 + reach).min(c.h as i64 - 1) {
                for xx in (px as i64 - reach).max(0)..=(px as i64 + reach).min(c.w as i64 - 1) {
                    let ddx = xx as f64 + 0.5 - px;
                    let ddy = yy as f64 + 0.5 - py;
                    let dark = 1.0 - 0.65 * (-(ddx * ddx + ddy * ddy) / (2.0 * sigma * sigma)).exp() as f32;
                    let p = &mut c.px[yy as usize * c.w + xx as usize];
                    for ch in p.iter_mut() {
                        *ch *= dark;
                    }
                }
            }
        }
    }
    let exposure = (1.0 + 0.01 * rng.normal()) as f32;
    c.finish(header, [exposure; 3], 2.0, rng)
}

/// Camera views.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum View {
    Full,
    Side,
    Top,
}

fn project(view: View, p: V3, size: ImageSize, offset: [f64; 2]) -> [f64; 2] {
    let (w, h) = (size.width as f64, size.height as f64);
    let (u, v, span, cu, cv) = match view {
        View::Side => (p[1], p[2], 0.5, 0.0, 0.2),
        View::Top => (p[0], -p[1], 0.4, 0.0, 0.0),
        View::Full => (0.87 * p[0] - 0.5 * p[1], p[2] + 0.2 * (0.5 * p[0] + 0.87 * p[1]), 0.55, 0.0, 0.2),
    };
    let scale = w / span;
    [(u - cu) * scale + w / 2.0 + offset[0] * w, h / 2.0 - (v - cv) * scale + offset[1] * w]
}

fn box_corners(center: V3, half: V3, rot: &crate::physics::M3) -> [V3; 8] {
    let mut out = [[0.0; 3]; 8];
    for (i, o) in out.iter_mut().enumerate() {
        let sx = if i & 1 == 0 { -1.0 } else { 1.0 };
        let sy = if i & 2 == 0 { -1.0 } else { 1.0 };
        let sz = if i & 4 == 0 { -1.0 } else { 1.0 };
        *o = add(center, mat_vec(rot, [sx * half[0], sy * half[1], sz * half[2]]));
    }
    out
}

/// Renders one camera frame of the scene.
pub fn camera(
    view: View,
    bias: &EpisodeBias,
    h: &Hidden,
    s: &Sample,
    size: ImageSize,
    samples: u32,
    header: Header,
    rng: &mut Rng,
) -> ImageFrame {
    let mut c = Canvas::new(size);
    let base = bias.camera_offset[view as usize];
    let offset = [base[0] + 0.003 * rng.normal(), base[1] + 0.003 * rng.normal()];
    let (w, hh) = (c.w, c.h);
    for y in 0..hh {
        for x in 0..w {
            let shade = 0.8 + 0.2 * (y as f32 / hh as f32);
            c.px[y * w + x] = match view {
                View::Top => [150.0 * shade, 140.0 * shade, 120.0 * shade],
                _ => [200.0 * shade, 205.0 * shade, 215.0 * shade],
            };
        }
    }
    // Table top.
    if view != View::Top {
        let pts: Vec<[f64; 2]> = [[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [0.0, 0.0, -1.0]]
            .iter()
            .map(|p| project(view, *p, size, offset))
            .collect();
        c.fill_convex(&pts, [120.0, 100.0, 80.0], samples);
    }
    let k = &s.kin;
    let rot = gripper_rotation(k.tilt_x, k.tilt_y, k.roll);
    let proj = |corners: [V3; 8]| -> Vec<[f64; 2]> { corners.iter().map(|p| project(view, *p, size, offset)).collect() };
    // Wrist and fingers.
    let wrist = add(k.pos, mat_vec(&rot, [0.0, 0.0, -0.09]));
    c.fill_convex(&proj(box_corners(wrist, [0.045, 0.03, 0.06], &rot)), [70.0, 70.0, 75.0], samples);
    let o = &h.object;
    let opening = OPEN_WIDTH_M + (o.width_m - OPEN_WIDTH_M) * k.closure;
    // Object.
    let color = [o.color[0] as f32, o.color[1] as f32, o.color[2] as f32];
    let half = [o.width_m / 2.0, o.depth_m / 2.0, o.length_m / 2.0];
    let obj_corners = if let Some(rest) = s.resting_at {
        box_corners(rest, [half[0], half[1], half[2]], &crate::physics::R0)
    } else if s.in_hand || (k.closure > 0.0 && k.load_share > 0.0) {
        let lever = s.slip.lever(h);
        let orot = crate::physics::mat_mul(&rot, &crate::physics::rot_x(s.slip.twist));
        box_corners(add(k.pos, mat_vec(&rot, lever)), half, &orot)
    } else {
        // Standing on the table where it was (or will be) grasped.
        box_corners([0.0, -h.lever[1], h.object.length_m / 2.0], half, &crate::physics::R0)
    };
    c.fill_convex(&proj(obj_corners), color, samples);
    for side in [-1.0, 1.0] {
        let f = add(k.pos, mat_vec(&rot, [side * (opening / 2.0 + 0.006), 0.0, -0.01]));
        c.fill_convex(&proj(box_corners(f, [0.006, 0.012, 0.025], &rot)), [40.0, 40.0, 45.0], samples);
    }
    let flicker = (1.0 + 0.02 * rng.normal()) as f32;
    c.finish(header, bias.illumination.map(|g| g * flicker), 3.0, rng)
}

/// Wrist force/torque reading.
pub fn force_torque(
    rig: &SensorRig,
    h: &Hidden,
    s: &Sample,
    bias: &EpisodeBias,
    t_s: f64,
    since_start_s: f64,
    header: Header,
    rng: &mut Rng,
) -> ForceTorque {
    let k = &s.kin;
    let rot = gripper_rotation(k.tilt_x, k.tilt_y, k.roll);
    let g_g = crate::physics::mat_t_vec(&rot, [0.0, 0.0, -G]);
    let a_g = crate::physics::mat_t_vec(&rot, k.acc);
    let tool = crate::physics::scale(crate::physics::sub(g_g, a_g), rig.tool_mass_kg);
    let mut force = tool;
    let mut torque = crate::physics::cross(rig.tool_com, tool);
    if s.in_hand || (k.load_share > 0.0 && !s.slip.dropped) {
        let f = s.loads.force;
        force = add(force, f);
        let arm = add(CONTACT_FROM_SENSOR, s.slip.lever(h));
        torque = add(torque, crate::physics::cross(arm, f));
    }
    let force = mat_vec(&rig.ft_crosstalk[0], force);
    let torque = mat_vec(&rig.ft_crosstalk[1], torque);
    // Stick–slip vibration: ~60 Hz chatter that grows with slip speed.
    let chatter = (s.slip.slide_speed * 40.0 + s.slip.twist_rate.abs() * 0.8).min(3.0);
    let ph = std::f64::consts::TAU * 60.0 * t_s;
    let mut out = ForceTorque { header, ..Default::default() };
    for i in 0..3 {
        let vib = chatter * (ph + i as f64 * 2.1).sin();
        let drift_f = bias.ft_force[i] + bias.ft_force_drift[i] * since_start_s;
        let drift_t = bias.ft_torque[i] + bias.ft_torque_drift[i] * since_start_s;
        out.force[i] = (force[i] + drift_f + 0.2 * rng.normal() + vib) as f32;
        out.torque[i] = (torque[i] + drift_t + 0.01 * rng.normal() + 0.05 * vib) as f32;
    }
    out
}

fn quantise(v: f64, step: f64) -> f64 {
    (v / step).round() * step
}

/// Gripper reading.
pub fn gripper(h: &Hidden, s: &Sample, bias: &EpisodeBias, header: Header, rng: &mut Rng) -> GripperState {
    let k = &s.kin;
    let o = &h.object;
    // Gel pads (1.5 mm at 80 N) and, on a soft object, the object itself.
    let n = k.normal_n.max(0.0);
    let compression = 0.0015 * (n / 80.0).powf(2.0 / 3.0) + o.softness * 0.008 * (n / 80.0).sqrt();
    let holding = k.closure >= 1.0 && !k.released;
    let (width, force) = if s.slip.dropped && holding {
        (0.0, 0.0) // closed on nothing: at the mechanical stop
    } else if holding {
        let fluct = if s.slip.slipping { 0.08 * n * rng.normal() } else { 0.0 };
        (o.width_m - 2.0 * compression, n + fluct)
    } else {
        (OPEN_WIDTH_M + (o.width_m - OPEN_WIDTH_M) * k.closure, n * k.closure)
    };
    let commanding = k.closure > 0.0 && !k.released;
    GripperState {
        header,
        width_m: quantise((width + 5e-5 * rng.normal()).max(0.0), WIDTH_STEP_M) as f32,
        force_n: quantise((force * bias.gripper_force_gain + 0.5 * rng.normal()).max(0.0), FORCE_STEP_N) as f32,
        command_force_n: if commanding { h.force_level_n as f32 } else { 0.0 },
    }
}

/// Joint reading: a 6-DoF arm whose shoulder/elbow lift the tool and whose
/// wrist sets the tilts and the shake roll.
pub fn joints(s: &Sample, header: Header, rng: &mut Rng) -> JointState {
    let k = &s.kin;
    let z = k.pos[2] - 0.2;
    let vz = k.vel[2];
    let q = [0.0, -1.2 + 1.5 * z, 1.6 - 2.0 * z, -1.5708 + k.tilt_y, 1.5708 + k.tilt_x, k.roll];
    let dq = [0.0, 1.5 * vz, -2.0 * vz, k.tilt_y_rate, k.tilt_x_rate, k.roll_rate];
    let mut out = JointState { header, ..Default::default() };
    for i in 0..6 {
        out.position[i] = (q[i] + 1e-4 * rng.normal()) as f32;
        out.velocity[i] = (dq[i] + 2e-3 * rng.normal()) as f32;
    }
    out
}
