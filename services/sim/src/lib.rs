//! # temu-sim: a physics-based simulator of PoseIt-style grasps
//!
//! TEMU's embedded default data source: with it, every service, the dataset
//! builder and training run on a machine with no robot.
//!
//! Per episode a robot picks an object from a catalog of 26 ([`catalog`]), one
//! of four grasp-force commands ({5, 15, 40, 80} N for every object by default,
//! or set from the object's weight: [`GraspForce`]) and one of 16 holding poses,
//! then runs PoseIt's phases: grasping (~5 s) → pose (~5 s) → stability, a
//! shake (~9 s) → retract → release. Whether the object slips follows from
//! contact mechanics ([`physics`]) at the grip force the fingers actually
//! apply (not the command): translational slip when the shear exceeds μN,
//! rotational slip when the torque exceeds the torsional friction limit of a
//! contact patch shaped by the object's surface, incipient slip at the rim as
//! the load ratio rises — plus the shake's noise. Every sensor ([`sensors`])
//! sees that hidden state partially and through its instrument's noise, bias
//! and resolution; no single modality determines the label.
//!
//! Two oracles re-simulate each episode's shake with fresh noise: the
//! full-information one estimates P(unstable | hidden physics), the ceiling
//! no model reaches; the observable one also redraws what no sensor observes
//! (friction, actual grip force) from their priors — about what a model that
//! reads every sensor perfectly could know. It keeps the exact lever arm,
//! which the sensors show poorly (through the wrist torque of the object's
//! weight, hundredths of a newton-metre against the sensor's 0.01 N·m noise
//! and 0.04 N·m bias, and the camera); `calibrate` also prints
//! the observable oracle that redraws the grasp's placement too
//! ([`physics::lever_blind_oracle`]), and a sensor-reading model lies
//! between the two as far as its sensors show the lever.
//!
//! Output is deterministic: the same seed and config give byte-identical
//! messages ([`rng`] is a fixed generator, and every random draw has its own
//! derived stream).

pub mod catalog;
pub mod config;
pub mod episode;
pub mod physics;
pub mod rng;
pub mod sensors;

pub use config::{ConfigError, ForceProtocol, GraspForce, SimConfig};
pub use episode::{leave_one_out_majority, Episode, EpisodePlan, EventSeq, LabelStats, Simulator};
