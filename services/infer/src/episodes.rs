//! Which episode and phase a window ends in, from the robots' episode events.
//!
//! Windows arrive after the events of their time (the windower waits for the
//! lateness bound), so the tracker keeps a short history of phase starts per
//! robot and answers for a sensor time, not for "now".

use std::collections::{BTreeMap, VecDeque};

use temu_schemas::messages::{EpisodeEvent, EventKind, Phase};

/// Phase starts kept per robot (a few episodes' worth).
const HISTORY: usize = 64;

/// An event stamped this far before the robot's newest one is a restarted
/// stream (its clock started again): the robot's history is cleared.
const RESTART_BACK_NS: i64 = 2_000_000_000;

#[derive(Debug, Default)]
struct RobotTrack {
    /// (stamp, episode, phase), in stamp order.
    starts: VecDeque<(i64, u64, Phase)>,
}

#[derive(Debug, Default)]
pub struct EpisodeTracker {
    robots: BTreeMap<String, RobotTrack>,
    restarts: u64,
}

impl EpisodeTracker {
    pub fn push(&mut self, robot: &str, ev: &EpisodeEvent) {
        let EventKind::PhaseStart { phase } = ev.kind else { return };
        let t = self.robots.entry(robot.to_owned()).or_default();
        let item = (ev.header.stamp_ns, ev.episode, phase);
        if t.starts.back().is_some_and(|newest| i128::from(newest.0) - i128::from(item.0) > i128::from(RESTART_BACK_NS)) {
            t.starts.clear();
            self.restarts += 1;
        }
        // Events of one robot arrive in order; tolerate a reordering anyway.
        let at = t.starts.iter().rposition(|s| s.0 <= item.0).map_or(0, |i| i + 1);
        t.starts.insert(at, item);
        while t.starts.len() > HISTORY {
            t.starts.pop_front();
        }
    }

    /// Robots whose events jumped back in time (restarted streams).
    pub fn restarts(&self) -> u64 {
        self.restarts
    }

    /// Forgets a robot (evicted as idle).
    pub fn forget(&mut self, robot: &str) {
        self.robots.remove(robot);
    }

    /// Whether any event of this robot was seen.
    pub fn knows(&self, robot: &str) -> bool {
        self.robots.contains_key(robot)
    }

    /// Episode and phase in force at sensor time `t_ns` (the last phase start
    /// before it; `Done` once the episode has ended).
    pub fn at(&self, robot: &str, t_ns: i64) -> (Option<u64>, Option<Phase>) {
        let Some(track) = self.robots.get(robot) else { return (None, None) };
        match track.starts.iter().rev().find(|s| s.0 < t_ns) {
            Some(&(_, ep, phase)) => (Some(ep), Some(phase)),
            None => (None, None),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use temu_schemas::messages::Header;

    fn ev(t: i64, episode: u64, phase: Phase) -> EpisodeEvent {
        EpisodeEvent {
            header: Header { stamp_ns: t, seq: 0 },
            episode,
            object: "mug".into(),
            force_level_n: 5.0,
            pose: 0,
            kind: EventKind::PhaseStart { phase },
        }
    }

    #[test]
    fn answers_for_a_sensor_time() {
        let mut tr = EpisodeTracker::default();
        assert_eq!(tr.at("r0", 5), (None, None));
        tr.push("r0", &ev(0, 0, Phase::Grasping));
        tr.push("r0", &ev(10, 0, Phase::Pose));
        tr.push("r0", &ev(30, 1, Phase::Grasping));
        tr.push("r0", &ev(20, 0, Phase::Stability)); // out of order
        assert_eq!(tr.at("r0", 5), (Some(0), Some(Phase::Grasping)));
        assert_eq!(tr.at("r0", 10), (Some(0), Some(Phase::Grasping)), "a window ending at a phase start lies before it");
        assert_eq!(tr.at("r0", 25), (Some(0), Some(Phase::Stability)));
        assert_eq!(tr.at("r0", 31), (Some(1), Some(Phase::Grasping)));
        assert!(tr.knows("r0") && !tr.knows("r1"));
        // Ten seconds on, the robot's stream restarts: its clock starts again at 0.
        tr.push("r0", &ev(10_000_000_000, 2, Phase::Grasping));
        assert_eq!(tr.restarts(), 0);
        tr.push("r0", &ev(0, 0, Phase::Grasping));
        assert_eq!(tr.restarts(), 1);
        assert_eq!(tr.at("r0", 25), (Some(0), Some(Phase::Grasping)), "the old clock's phases are gone");
    }
}
