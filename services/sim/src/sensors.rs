//! Sensor models: what each modality sees of the hidden state, with noise.
//!
//! No sensor sees the label. Each sees part of the physics:
//! - GelSight: the contact patch (size grows with grip force; shading), a
//!   marker grid displaced by the elastic shear and twist of the pads, the
//!   incipient-slip annulus at the rim (markers there lag the stick region),
//!   and the patch sliding when the object slips.
//! - Cameras: gripper and object (colour and size reveal the object, its
//!   extent the lever arm); the object drifts and tilts when it slips and falls
//!   when it drops. Orthographic views: full (oblique), side, top.
//! - Force/torque at the wrist: gravity and inertia of gripper and object
//!   (mass, pose, lever arm through the torques), a per-episode bias, noise,
//!   and stick–slip vibration while slipping.
//! - Gripper: width (object width less pad compression), measured force,
//!   force command.
//! - Joints: the motion program — move to pose, shake — with encoder noise.

use temu_schemas::{ForceTorque, GripperState, Header, ImageEncoding, ImageFrame, JointState};

use crate::config::ImageSize;
use crate::physics::{add, gripper_rotation, mat_vec, Hidden, Sample, V3, G};
use crate::rng::Rng;

/// Width of the open gripper, metres.
pub const OPEN_WIDTH_M: f64 = 0.085;
/// Mass of gripper + sensor flange beyond the F/T sensor.
const TOOL_MASS_KG: f64 = 0.9;
/// Tool centre of mass and contact centre, from the F/T sensor, gripper frame.
const TOOL_COM: V3 = [0.0, 0.0, 0.07];
const CONTACT_FROM_SENSOR: V3 = [0.0, 0.0, 0.15];
/// GelSight pad side length, metres.
const PAD_SIDE_M: f64 = 0.02;

/// Constant per-robot sensor properties (the same GelSight background for
/// every episode of a robot: the pre-contact frame the seeds subtract).
#[derive(Debug, Clone)]
pub struct SensorRig {
    pub tactile_base: [f32; 3],
    pub tactile_gradient: [f32; 2],
}

impl SensorRig {
    pub fn new(rng: &mut Rng) -> SensorRig {
        SensorRig {
            tactile_base: [
                (105.0 + 10.0 * rng.normal()) as f32,
                (100.0 + 10.0 * rng.normal()) as f32,
                (150.0 + 10.0 * rng.normal()) as f32,
            ],
            tactile_gradient: [(20.0 + 5.0 * rng.normal()) as f32, (15.0 + 5.0 * rng.normal()) as f32],
        }
    }
}

/// Per-episode sensor offsets.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeBias {
    pub ft_force: V3,
    pub ft_torque: V3,
}

impl EpisodeBias {
    pub fn draw(rng: &mut Rng) -> EpisodeBias {
        EpisodeBias {
            ft_force: [0.15 * rng.normal(), 0.15 * rng.normal(), 0.15 * rng.normal()],
            ft_torque: [0.01 * rng.normal(), 0.01 * rng.normal(), 0.01 * rng.normal()],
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

    /// Quantises to RGB8 under a per-frame exposure gain. Noise is per frame
    /// (exposure) and per feature (marker jitter), not per pixel: per-pixel
    /// noise carries no information about slip and would triple the archive.
    fn finish(self, header: Header, gain: f32) -> ImageFrame {
        let mut data = Vec::with_capacity(self.w * self.h * 3);
        for p in &self.px {
            for c in p {
                data.push(to_u8(c * gain));
            }
        }
        ImageFrame { header, width: self.w as u32, height: self.h as u32, encoding: ImageEncoding::Rgb8, data }
    }

    /// Fills the convex hull of `pts` (pixel coordinates) with `color`.
    fn fill_convex(&mut self, pts: &[[f64; 2]], color: [f32; 3]) {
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
        for y in ys..=ye as usize {
            for x in xs..=xe as usize {
                let q = [x as f64 + 0.5, y as f64 + 0.5];
                let inside = (0..hull.len()).all(|i| {
                    let a = hull[i];
                    let b = hull[(i + 1) % hull.len()];
                    (b[0] - a[0]) * (q[1] - a[1]) - (b[1] - a[1]) * (q[0] - a[0]) >= 0.0
                });
                if inside {
                    self.px[y * self.w + x] = color;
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

/// Renders a GelSight frame.
pub fn tactile(rig: &SensorRig, h: &Hidden, s: &Sample, size: ImageSize, header: Header, rng: &mut Rng) -> ImageFrame {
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
    let a_px = (s.loads.contact_radius * px_per_m).min(0.45 * w as f64);
    let stick = if s.slip.slipping { 0.0 } else { (1.0 - s.loads.ratio.min(1.0)).max(0.0).cbrt() };
    let c_px = a_px * stick;
    if touching && a_px > 0.5 {
        let gain = (40.0 * (s.kin.normal_n / 20.0).cbrt()) as f32;
        for y in 0..c.h {
            for x in 0..c.w {
                let dx = (x as f64 + 0.5 - cx) / a_px;
                let dy = (y as f64 + 0.5 - cy) / a_px;
                let r2 = dx * dx + dy * dy;
                if r2 < 1.0 {
                    let hgt = (1.0 - r2).sqrt() as f32;
                    let p = &mut c.px[y * c.w + x];
                    p[0] += gain * hgt * (0.6 + 0.4 * dx as f32);
                    p[1] += gain * hgt * (0.6 + 0.4 * dy as f32);
                    p[2] += gain * hgt * 0.8;
                }
            }
        }
    }
    // Marker grid: 6 × 6 dots displaced by the shear field.
    let grid = 6;
    let spacing = w as f64 / grid as f64;
    let sigma = (0.022 * w as f64).max(0.5);
    let (shear_px, twist) = if touching {
        let k_shear = 2500.0; // N/m, pad shear stiffness
        let k_twist = 0.4; // N·m/rad
        ([s.loads.force[1] / k_shear * px_per_m, s.loads.force[2] / k_shear * px_per_m], s.loads.torque_x / k_twist)
    } else {
        ([0.0, 0.0], 0.0)
    };
    let relax = if s.slip.slipping { 0.5 } else { 1.0 };
    for gy in 0..grid {
        for gx in 0..grid {
            let mx = (gx as f64 + 0.5) * spacing;
            let my = (gy as f64 + 0.5) * (hh as f64 / grid as f64);
            let (rx, ry) = (mx - cx, my - cy);
            let r = (rx * rx + ry * ry).sqrt();
            let share = if !touching {
                0.0
            } else if r <= c_px {
                1.0
            } else if r <= a_px {
                1.0 - 0.7 * (r - c_px) / (a_px - c_px).max(1e-6)
            } else {
                0.3 * (-(r - a_px) / (0.15 * w as f64)).exp()
            } * relax;
            let ux = share * (shear_px[0] - twist * ry);
            let uy = share * (shear_px[1] + twist * rx);
            // Marker jitter: gel and tracking noise, ~0.15 px.
            let (px, py) = (mx + ux + 0.15 * rng.normal(), my + uy + 0.15 * rng.normal());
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
    c.finish(header, (1.0 + 0.01 * rng.normal()) as f32)
}

/// Camera views.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum View {
    Full,
    Side,
    Top,
}

fn project(view: View, p: V3, size: ImageSize) -> [f64; 2] {
    let (w, h) = (size.width as f64, size.height as f64);
    let (u, v, span, cu, cv) = match view {
        View::Side => (p[1], p[2], 0.5, 0.0, 0.2),
        View::Top => (p[0], -p[1], 0.4, 0.0, 0.0),
        View::Full => (0.87 * p[0] - 0.5 * p[1], p[2] + 0.2 * (0.5 * p[0] + 0.87 * p[1]), 0.55, 0.0, 0.2),
    };
    let scale = w / span;
    [(u - cu) * scale + w / 2.0, h / 2.0 - (v - cv) * scale]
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
pub fn camera(view: View, h: &Hidden, s: &Sample, size: ImageSize, header: Header, rng: &mut Rng) -> ImageFrame {
    let mut c = Canvas::new(size);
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
            .map(|p| project(view, *p, size))
            .collect();
        c.fill_convex(&pts, [120.0, 100.0, 80.0]);
    }
    let k = &s.kin;
    let rot = gripper_rotation(k.tilt_x, k.tilt_y, k.roll);
    let proj = |corners: [V3; 8]| -> Vec<[f64; 2]> { corners.iter().map(|p| project(view, *p, size)).collect() };
    // Wrist and fingers.
    let wrist = add(k.pos, mat_vec(&rot, [0.0, 0.0, -0.09]));
    c.fill_convex(&proj(box_corners(wrist, [0.045, 0.03, 0.06], &rot)), [70.0, 70.0, 75.0]);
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
    c.fill_convex(&proj(obj_corners), color);
    for side in [-1.0, 1.0] {
        let f = add(k.pos, mat_vec(&rot, [side * (opening / 2.0 + 0.006), 0.0, -0.01]));
        c.fill_convex(&proj(box_corners(f, [0.006, 0.012, 0.025], &rot)), [40.0, 40.0, 45.0]);
    }
    c.finish(header, (1.0 + 0.02 * rng.normal()) as f32)
}

/// Wrist force/torque reading.
pub fn force_torque(h: &Hidden, s: &Sample, bias: &EpisodeBias, t_s: f64, header: Header, rng: &mut Rng) -> ForceTorque {
    let k = &s.kin;
    let rot = gripper_rotation(k.tilt_x, k.tilt_y, k.roll);
    let g_g = crate::physics::mat_t_vec(&rot, [0.0, 0.0, -G]);
    let a_g = crate::physics::mat_t_vec(&rot, k.acc);
    let tool = crate::physics::scale(crate::physics::sub(g_g, a_g), TOOL_MASS_KG);
    let mut force = tool;
    let mut torque = crate::physics::cross(TOOL_COM, tool);
    if s.in_hand || (k.load_share > 0.0 && !s.slip.dropped) {
        let f = s.loads.force;
        force = add(force, f);
        let arm = add(CONTACT_FROM_SENSOR, s.slip.lever(h));
        torque = add(torque, crate::physics::cross(arm, f));
    }
    // Stick–slip vibration: ~60 Hz chatter that grows with slip speed.
    let chatter = (s.slip.slide_speed * 40.0 + s.slip.twist_rate.abs() * 0.8).min(3.0);
    let ph = std::f64::consts::TAU * 60.0 * t_s;
    let mut out = ForceTorque { header, ..Default::default() };
    for i in 0..3 {
        let vib = chatter * (ph + i as f64 * 2.1).sin();
        out.force[i] = (force[i] + bias.ft_force[i] + 0.05 * rng.normal() + vib) as f32;
        out.torque[i] = (torque[i] + bias.ft_torque[i] + 0.003 * rng.normal() + 0.05 * vib) as f32;
    }
    out
}

/// Gripper reading.
pub fn gripper(h: &Hidden, s: &Sample, header: Header, rng: &mut Rng) -> GripperState {
    let k = &s.kin;
    let o = &h.object;
    let compression = 0.0015 * (k.normal_n.max(0.0) / 80.0).powf(2.0 / 3.0);
    let holding = k.closure >= 1.0 && !k.released;
    let (width, force) = if s.slip.dropped && holding {
        (0.0, 0.0) // closed on nothing: at the mechanical stop
    } else if holding {
        let fluct = if s.slip.slipping { 0.08 * k.normal_n * rng.normal() } else { 0.0 };
        (o.width_m - 2.0 * compression, k.normal_n + fluct)
    } else {
        (OPEN_WIDTH_M + (o.width_m - OPEN_WIDTH_M) * k.closure, k.normal_n * k.closure)
    };
    let commanding = k.closure > 0.0 && !k.released;
    GripperState {
        header,
        width_m: (width + 0.0002 * rng.normal()).max(0.0) as f32,
        force_n: (force + 0.1 * rng.normal()).max(0.0) as f32,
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
