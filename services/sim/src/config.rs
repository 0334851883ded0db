//! Simulator configuration. Every field has a PoseIt-faithful default; a TOML
//! or JSON file may override any subset (`deny_unknown_fields`, so a typo is
//! an error, not a silently ignored setting).

use serde::{Deserialize, Serialize};

/// Rates of the sensor streams, hertz. Defaults are PoseIt's measured medians.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Rates {
    pub tactile_hz: f64,
    pub rgb_hz: f64,
    pub side_cam_hz: f64,
    pub top_cam_hz: f64,
    pub ft_hz: f64,
    pub gripper_hz: f64,
    pub joints_hz: f64,
}

impl Default for Rates {
    fn default() -> Self {
        Rates {
            tactile_hz: 30.0,
            rgb_hz: 5.0,
            side_cam_hz: 30.0,
            top_cam_hz: 30.0,
            ft_hz: 100.0,
            gripper_hz: 10.0,
            joints_hz: 125.0,
        }
    }
}

/// Width and height of an image stream, pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageSize {
    pub width: u32,
    pub height: u32,
}

/// Image resolutions. Small by default so that a PoseIt-sized run (1,840
/// episodes) fits in a few GB; configurable up to PoseIt's 1280×720.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Resolutions {
    pub tactile: ImageSize,
    pub rgb: ImageSize,
    pub side_cam: ImageSize,
    pub top_cam: ImageSize,
    /// Samples per pixel side of the three cameras. A camera's pixel
    /// integrates the light that falls on it, so where an edge crosses a
    /// pixel shows in that pixel's value (at 32 × 24 the side view's pixel is
    /// about 1.6 cm, wider than the grasp placement's spread); `n` renders each
    /// filled shape at n × n points per pixel and gives the pixel the share
    /// that fell inside. 1: one point at each pixel's centre, edges move in
    /// whole pixels — the default simulator's images until its retrain, left
    /// out of the serialised config so that its archives keep their bytes.
    #[serde(skip_serializing_if = "is_one_u32")]
    pub camera_samples: u32,
}

fn is_one_u32(v: &u32) -> bool {
    *v == 1
}

/// Most samples per pixel side ([`Resolutions::camera_samples`]).
pub const MAX_CAMERA_SAMPLES: u32 = 16;

impl Default for Resolutions {
    fn default() -> Self {
        Resolutions {
            tactile: ImageSize { width: 32, height: 32 },
            rgb: ImageSize { width: 32, height: 24 },
            side_cam: ImageSize { width: 32, height: 24 },
            top_cam: ImageSize { width: 32, height: 24 },
            camera_samples: 1,
        }
    }
}

/// Nominal phase durations, seconds; each episode jitters them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Phases {
    pub grasping_s: f64,
    pub pose_s: f64,
    pub stability_s: f64,
    pub retract_s: f64,
    pub release_s: f64,
    /// Uniform jitter, ± seconds, applied to each phase.
    pub jitter_s: f64,
}

impl Default for Phases {
    fn default() -> Self {
        Phases { grasping_s: 5.0, pose_s: 5.0, stability_s: 9.0, retract_s: 2.0, release_s: 1.5, jitter_s: 0.3 }
    }
}

/// The hidden physics' tunables. Defaults are calibrated to PoseIt's label
/// balance — 62.4 % pass / 25.7 % slip / 11.8 % drop of labelled episodes,
/// ~9 % lost before the shake — by
/// `cargo run --release -p temu-sim --example calibrate -- 800`, which gives
/// pass 63.5 % / slip 18.1 % / drop 18.4 %, 9.6 % lost before the shake (the
/// label counts of a `temu sim` run are printed at its end).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Physics {
    /// Kinetic / static friction ratio.
    pub kinetic_ratio: f64,
    /// Scale of every catalog object's median friction against the gel pads
    /// (calibrates the label balance).
    pub friction_scale: f64,
    /// How much of a grasp's median friction is the object's own: its
    /// catalog median `μ_o` enters as `μ_o^s · μ̄^(1−s)`, `μ̄` the geometric
    /// mean of the catalog's medians. 1 (default) = the catalog as it is;
    /// 0 = one surface for every object, only the per-episode spread left.
    /// *Assumed* knob for issue 17's candidates: how much an unseen object's
    /// friction can be known from the objects seen before it. Left out of
    /// the serialised config at 1, so that archives of the default simulator
    /// keep the bytes (and datasets the hashes) they had before the knob.
    #[serde(skip_serializing_if = "is_one")]
    pub object_friction_share: f64,
    /// Median effective modulus E* of the GelSight gel against an object,
    /// pascals: sets the Hertzian patch size on curved objects (~6 mm radius
    /// on a tennis ball at 10 N with the default).
    pub gel_modulus_pa: f64,
    /// Log-normal sigma of the gel modulus between episodes (gel batches,
    /// wear, temperature).
    pub gel_modulus_sigma: f64,
    /// Log-normal sigma of the actual grip force around the command (the
    /// gripper's force loop).
    pub force_sigma: f64,
    /// Share of the commanded force that never builds up on the softest
    /// object (scaled by the object's softness).
    pub soft_force_loss: f64,
    /// Translational slip speed per unit of excess load ratio, m/s.
    pub slip_speed_mps: f64,
    /// Rotational slip speed per unit of excess load ratio, rad/s.
    pub twist_speed_radps: f64,
    /// Sideways grasp-placement spread (standard deviation), metres.
    pub placement_sigma_m: f64,
    /// Lever-arm spread along the approach axis (standard deviation), metres.
    pub lever_sigma_m: f64,
    /// Median vertical shake acceleration amplitude in the stability phase, m/s².
    pub shake_accel_mps2: f64,
    /// Median wrist-roll shake amplitude, radians.
    pub shake_roll_rad: f64,
    /// Log-normal sigma of the shake amplitudes between rollouts (shake noise).
    pub shake_sigma: f64,
    /// Shake frequency range, hertz.
    pub shake_hz_min: f64,
    pub shake_hz_max: f64,
    /// Slip displacement in a phase that labels it `slip`, metres.
    pub slip_threshold_m: f64,
    /// Slip rotation in a phase that labels it `slip`, radians.
    pub slip_threshold_rad: f64,
    /// Cumulative displacement at which the object leaves the fingers, metres.
    pub drop_threshold_m: f64,
    /// Cumulative rotation at which the object twists out, radians.
    pub drop_threshold_rad: f64,
    /// How stiffly the GelSight's gel resists the twist the torque about the
    /// pad normal puts on it — what the marker rotation shows
    /// ([`GelTwist`]). Left out of the serialised config at `fixed`, so that
    /// archives of the default simulator keep their bytes.
    #[serde(skip_serializing_if = "GelTwist::is_fixed")]
    pub gel_twist: GelTwist,
}

/// The gel's torsional stiffness (N·m/rad) in the tactile image's marker
/// field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GelTwist {
    /// 0.4 N·m/rad (× the episode's pad stiffness) whatever the contact:
    /// the default simulator's until its retrain. Against the pad's shear
    /// stiffness (2500 N/m) that is the twist of a disc 36 mm across — wider
    /// than the 20 mm pad — so a sideways grasp placement under an object's
    /// weight twists the markers by about their tracking noise.
    #[default]
    Fixed,
    /// From the contact patch, as an elastic layer bonded to the rigid
    /// backing twists (*assumed*: a thin layer, where each point of the
    /// patch shears in proportion to its displacement): the same shear
    /// modulus per thickness that gives the pad's shear stiffness `k_s` over
    /// the patch area `A` gives `k_t = k_s · J / A`, `J` the patch's polar
    /// moment of area — `a² / 2` on a disc of radius `a`, `(h_y² + h_z²) / 3`
    /// on a rectangle of half-sides `h_y`, `h_z`. A half-space gives about
    /// twice that (`k_t / k_s ≈ a²` for a disc, Mindlin's torsion over his
    /// tangential stiffness at ν = 0.5). A 4 mm disc: 0.02 N·m/rad; a face
    /// filling the pad: 0.17.
    Contact,
}

impl GelTwist {
    pub fn is_fixed(&self) -> bool {
        *self == GelTwist::Fixed
    }
}

fn is_one(v: &f64) -> bool {
    *v == 1.0
}

impl Default for Physics {
    fn default() -> Self {
        Physics {
            kinetic_ratio: 0.5,
            friction_scale: 0.72,
            object_friction_share: 1.0,
            gel_modulus_pa: 1.15e6,
            gel_modulus_sigma: 0.2,
            force_sigma: 0.2,
            soft_force_loss: 0.5,
            slip_speed_mps: 0.006,
            twist_speed_radps: 0.25,
            placement_sigma_m: 0.004,
            lever_sigma_m: 0.008,
            shake_accel_mps2: 30.0,
            shake_roll_rad: 0.5,
            shake_sigma: 0.5,
            shake_hz_min: 1.5,
            shake_hz_max: 2.5,
            slip_threshold_m: 0.002,
            slip_threshold_rad: 0.06,
            drop_threshold_m: 0.02,
            drop_threshold_rad: 0.8,
            gel_twist: GelTwist::Fixed,
        }
    }
}

/// How the experimenter sets an episode's grasp-force command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ForceProtocol {
    /// One of [`GraspForce::levels_n`] for every object, whatever it weighs:
    /// a 23 g cup and a 236 g bottle get the same four forces, so the command
    /// alone predicts most outcomes.
    Fixed,
    /// [`GraspForce::weight_factors`] times the object's weight, rounded to
    /// 1 N and held to the gripper's range `[min_n, max_n]`: the way an
    /// experimenter who weighs each object spreads its grasps over the forces
    /// where that object can go either way (*assumed*: PoseIt's protocol is
    /// not in the stored sources). The friction, unknown to the experimenter,
    /// is not scaled for.
    ByWeight,
}

/// The grasp-force command of each episode: one of four levels, drawn
/// uniformly, set by [`ForceProtocol`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GraspForce {
    pub protocol: ForceProtocol,
    /// The four commands of the `fixed` protocol, newtons.
    pub levels_n: [f64; 4],
    /// The four multiples of the object's weight of the `by_weight` protocol.
    pub weight_factors: [f64; 4],
    /// The gripper's force range, newtons (a WSG 50 grips with 5–80 N).
    pub min_n: f64,
    pub max_n: f64,
}

impl Default for GraspForce {
    fn default() -> Self {
        GraspForce {
            protocol: ForceProtocol::Fixed,
            levels_n: [5.0, 15.0, 40.0, 80.0],
            weight_factors: [3.0, 7.0, 15.0, 32.0],
            min_n: 5.0,
            max_n: 80.0,
        }
    }
}

impl GraspForce {
    pub fn is_default(&self) -> bool {
        *self == GraspForce::default()
    }

    /// The command of level `level` (0..4) for an object of `mass_kg`.
    pub fn command_n(&self, level: usize, mass_kg: f64) -> f64 {
        match self.protocol {
            ForceProtocol::Fixed => self.levels_n[level],
            ForceProtocol::ByWeight => {
                (self.weight_factors[level] * mass_kg * crate::physics::G).round().clamp(self.min_n, self.max_n)
            }
        }
    }
}

/// The whole simulator configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    pub rates: Rates,
    pub resolutions: Resolutions,
    pub phases: Phases,
    pub physics: Physics,
    /// Left out of the serialised config while it is the default, so that
    /// archives of the default simulator keep the bytes (and datasets the
    /// hashes) they had before the section existed.
    #[serde(skip_serializing_if = "GraspForce::is_default")]
    pub grasp_force: GraspForce,
    /// Shake re-simulations per episode for the oracle's P(unstable).
    pub oracle_rollouts: u32,
}

/// A configuration that cannot be simulated; names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid simulator config: `{field}` {problem}")]
pub struct ConfigError {
    pub field: &'static str,
    pub problem: String,
}

/// Longest image side the simulator renders.
pub const MAX_IMAGE_SIDE: u32 = 4096;
/// Highest sensor rate the simulator produces (its physics runs at 1 kHz).
pub const MAX_RATE_HZ: f64 = 1000.0;

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            rates: Rates::default(),
            resolutions: Resolutions::default(),
            phases: Phases::default(),
            physics: Physics::default(),
            grasp_force: GraspForce::default(),
            oracle_rollouts: 32,
        }
    }
}

impl SimConfig {

    /// Checks every field; the first problem found is returned.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field: &'static str, problem: String| Err(ConfigError { field, problem });
        let r = &self.rates;
        for (field, v) in [
            ("rates.tactile_hz", r.tactile_hz),
            ("rates.rgb_hz", r.rgb_hz),
            ("rates.side_cam_hz", r.side_cam_hz),
            ("rates.top_cam_hz", r.top_cam_hz),
            ("rates.ft_hz", r.ft_hz),
            ("rates.gripper_hz", r.gripper_hz),
            ("rates.joints_hz", r.joints_hz),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= MAX_RATE_HZ) {
                return bad(field, format!("must be a rate in (0, {MAX_RATE_HZ}] Hz, got {v}"));
            }
        }
        let s = &self.resolutions;
        for (field, sz) in [
            ("resolutions.tactile", s.tactile),
            ("resolutions.rgb", s.rgb),
            ("resolutions.side_cam", s.side_cam),
            ("resolutions.top_cam", s.top_cam),
        ] {
            if sz.width == 0 || sz.height == 0 || sz.width > MAX_IMAGE_SIDE || sz.height > MAX_IMAGE_SIDE {
                return bad(field, format!("must be 1..={MAX_IMAGE_SIDE} pixels a side, got {}x{}", sz.width, sz.height));
            }
        }
        if s.camera_samples == 0 || s.camera_samples > MAX_CAMERA_SAMPLES {
            return bad(
                "resolutions.camera_samples",
                format!("must be 1..={MAX_CAMERA_SAMPLES} samples per pixel side, got {}", s.camera_samples),
            );
        }
        let p = &self.phases;
        for (field, v) in [
            ("phases.grasping_s", p.grasping_s),
            ("phases.pose_s", p.pose_s),
            ("phases.stability_s", p.stability_s),
            ("phases.retract_s", p.retract_s),
            ("phases.release_s", p.release_s),
        ] {
            if !(v.is_finite() && v >= 0.5 && v <= 600.0) {
                return bad(field, format!("must be a duration in [0.5, 600] s, got {v}"));
            }
        }
        let min_phase = p.grasping_s.min(p.pose_s).min(p.stability_s).min(p.retract_s).min(p.release_s);
        if !(p.jitter_s.is_finite() && p.jitter_s >= 0.0 && p.jitter_s < min_phase / 2.0) {
            return bad("phases.jitter_s", format!("must be in [0, half the shortest phase), got {}", p.jitter_s));
        }
        let ph = &self.physics;
        for (field, v) in [
            ("physics.gel_modulus_pa", ph.gel_modulus_pa),
            ("physics.friction_scale", ph.friction_scale),
            ("physics.slip_speed_mps", ph.slip_speed_mps),
            ("physics.twist_speed_radps", ph.twist_speed_radps),
            ("physics.shake_hz_min", ph.shake_hz_min),
            ("physics.slip_threshold_m", ph.slip_threshold_m),
            ("physics.slip_threshold_rad", ph.slip_threshold_rad),
            ("physics.drop_threshold_m", ph.drop_threshold_m),
            ("physics.drop_threshold_rad", ph.drop_threshold_rad),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(field, format!("must be positive, got {v}"));
            }
        }
        for (field, v) in [
            ("physics.placement_sigma_m", ph.placement_sigma_m),
            ("physics.lever_sigma_m", ph.lever_sigma_m),
            ("physics.shake_accel_mps2", ph.shake_accel_mps2),
            ("physics.shake_roll_rad", ph.shake_roll_rad),
            ("physics.shake_sigma", ph.shake_sigma),
            ("physics.gel_modulus_sigma", ph.gel_modulus_sigma),
            ("physics.force_sigma", ph.force_sigma),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(field, format!("must be zero or positive, got {v}"));
            }
        }
        if !(ph.object_friction_share >= 0.0 && ph.object_friction_share <= 1.0) {
            return bad("physics.object_friction_share", format!("must be in [0, 1], got {}", ph.object_friction_share));
        }
        if !(ph.soft_force_loss >= 0.0 && ph.soft_force_loss < 1.0) {
            return bad("physics.soft_force_loss", format!("must be in [0, 1), got {}", ph.soft_force_loss));
        }
        if !(ph.kinetic_ratio > 0.0 && ph.kinetic_ratio <= 1.0) {
            return bad("physics.kinetic_ratio", format!("must be in (0, 1], got {}", ph.kinetic_ratio));
        }
        if !(ph.shake_hz_max.is_finite() && ph.shake_hz_max >= ph.shake_hz_min && ph.shake_hz_max <= 20.0) {
            return bad("physics.shake_hz_max", format!("must be in [shake_hz_min, 20], got {}", ph.shake_hz_max));
        }
        if ph.drop_threshold_m <= ph.slip_threshold_m {
            return bad("physics.drop_threshold_m", "must exceed physics.slip_threshold_m".into());
        }
        if ph.drop_threshold_rad <= ph.slip_threshold_rad {
            return bad("physics.drop_threshold_rad", "must exceed physics.slip_threshold_rad".into());
        }
        let gf = &self.grasp_force;
        if !(gf.min_n.is_finite() && gf.min_n > 0.0 && gf.max_n.is_finite() && gf.max_n > gf.min_n) {
            return bad("grasp_force.min_n", format!("must satisfy 0 < min_n < max_n, got {} and {}", gf.min_n, gf.max_n));
        }
        for (field, levels) in [("grasp_force.levels_n", gf.levels_n), ("grasp_force.weight_factors", gf.weight_factors)] {
            if levels.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
                return bad(field, format!("must all be positive, got {levels:?}"));
            }
        }
        if self.oracle_rollouts == 0 || self.oracle_rollouts > 10_000 {
            return bad("oracle_rollouts", format!("must be 1..=10000, got {}", self.oracle_rollouts));
        }
        Ok(())
    }
}
