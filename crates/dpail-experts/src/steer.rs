//! AntGoal's experts from the Ant's +x running expert, steered: at every step the world is
//! turned (in what the expert sees, not in the simulator) so that the goal lies straight
//! along its +x, and the expert's action is executed as it is. Both turns it sees are exact
//! symmetries of the simulator ([`crate::symmetry`]): a quarter turn with the legs relabelled,
//! which keeps the torso's heading within 45° of what it was trained on, and the residual
//! turn by any angle with the body carried along. So every recorded step is the +x expert
//! acting in a state it could have met running along +x, and each episode is really simulated
//! in AntGoal.
//!
//! AntGoal's episodes go on at the goal (1000 steps, as the authors'), and their expert buffers
//! walk there and stay. A running expert cannot stand, so near the goal the seeker holds: a PD
//! controller brakes every joint towards a standing pose, and once the Ant has
//! come to rest outside the success radius it walks again, braking sooner at that low speed.
//!
//! SAC trained on AntGoal itself stood still for 480 000 steps on this machine (the reward,
//! 10·Δdistance, is a running reward until the goal, which the +x expert already earns).

use dpail_env::{self as env, Env};

use crate::record::{Demonstrator, RecordError};
use crate::sac::policy::ExpertPolicy;
use crate::symmetry::{self, ANT_OBS_DIM, wrap_angle, yaw_obs};

use std::f64::consts::FRAC_PI_2;

/// The heading (rad) the quarter-turn count aims the expert's view at when an episode begins.
/// The count is then kept for the episode: the +x expert runs with its torso turned by about
/// −1 rad from its path (its own gait), so a count re-chosen as the heading wanders would
/// relabel the legs mid-stride. Between its start (0) and its gait (−1), this also decides
/// the diagonal goals, where two counts leave the view ±45° off.
const PICK_HEADING: f64 = -0.4;

/// Distance to the goal (m) at which a walk at full speed brakes: the Ant slides on by up to
/// about half a metre.
const BRAKE: f64 = 0.6;
/// The same for a walk begun at rest near the goal, which never gets up to speed.
const REBRAKE: f64 = 0.2;
/// At rest: the torso's horizontal speed (m/s) below which a hold is over.
const AT_REST: f64 = 0.05;
/// A hold that comes to rest farther than this from the goal (m) walks again: inside the
/// success radius with a margin for the drift of the action noise.
const SETTLE: f64 = 0.35;
/// The hold's PD gains on joint angle (rad) and velocity (rad/s), in action units (one unit is
/// 150 N·m at gym's gear). Over 24 episodes (8 goals × 3 resets) all of these end within the
/// success radius, the Ant standing there for about 800 of the 1000 steps with returns of
/// 1040–1080 (kp 2 and kd 0.2 do as well with more effort; kp 0.3 leaves 3 of 24 outside).
const HOLD_KP: f64 = 1.0;
const HOLD_KD: f64 = 0.1;
/// The pose the hold brakes towards: hips straight, each ankle in the middle of its range
/// (gym's ant.xml: ankles 1 and 4 over 30°…70°, 2 and 3 over −70°…−30°), in observation order.
const STAND: [f64; 8] = [0.0, 0.873, 0.0, -0.873, 0.0, -0.873, 0.0, 0.873];

/// The +x Ant expert walking to one of AntGoal's goals, and holding still there.
#[derive(Clone, Debug)]
pub struct GoalSeeker {
    expert: ExpertPolicy,
    mode: usize,
    goal: [f64; 2],
    /// The quarter turns of this walk (`None` before its first step).
    turns: Option<usize>,
    phase: Phase,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    /// Walking to the goal from the episode's start, braking at [`BRAKE`].
    Walk,
    /// Walking again from rest near the goal, braking at [`REBRAKE`].
    Rewalk,
    Hold,
}

#[derive(Debug, thiserror::Error)]
pub enum SteerError {
    #[error("steering needs the Ant's running expert (ant-v3), not one for {0}")]
    NotAnAntExpert(String),
    #[error("antgoal-v3 has no goal {0}")]
    NoSuchGoal(usize),
}

impl GoalSeeker {
    /// `expert`, an ant-v3 expert for any direction (turned to +x through the quarter-turn
    /// orbit), acting for AntGoal's goal `mode`.
    pub fn new(expert: ExpertPolicy, mode: usize) -> Result<Self, SteerError> {
        if expert.env != "ant-v3" {
            return Err(SteerError::NotAnAntExpert(expert.env));
        }
        let goal = *env::antgoal_goals()
            .get(mode)
            .ok_or(SteerError::NoSuchGoal(mode))?;
        // The actor's own frame: the turns that bring its trained direction to +x.
        let trained = expert.mode;
        let expert = expert
            .for_mode(0)
            .map_err(|_| SteerError::NotAnAntExpert(format!("ant-v3 mode {trained}")))?;
        Ok(Self {
            expert,
            mode,
            goal,
            turns: None,
            phase: Phase::Walk,
        })
    }

    /// The goal this seeker walks to.
    pub fn goal(&self) -> [f64; 2] {
        self.goal
    }

    /// What the expert sees for observation `obs` and the quarter turns that go with it:
    /// the world turned so that the goal lies along +x.
    fn frame(&mut self, obs: &[f64]) -> (Vec<f64>, usize) {
        let bearing = (self.goal[1] - obs[1]).atan2(self.goal[0] - obs[0]);
        let heading = symmetry::heading(obs);
        // After k quarter turns and a residual turn by −(bearing − k·90°), the expert reads
        // the heading as heading − bearing + k·90°: at the start, near PICK_HEADING.
        let k = *self.turns.get_or_insert_with(|| {
            ((bearing - heading + PICK_HEADING) / FRAC_PI_2)
                .round()
                .rem_euclid(4.0) as usize
        });
        let residual = wrap_angle(bearing - k as f64 * FRAC_PI_2);
        (yaw_obs(obs, -residual), k)
    }
}

impl Demonstrator for GoalSeeker {
    fn mode(&self) -> usize {
        self.mode
    }

    fn begin_episode(&mut self, _seed: u64) {
        self.turns = None;
        self.phase = Phase::Walk;
    }

    fn act(&mut self, _env: &dyn Env, obs: &[f64]) -> Result<Vec<f64>, RecordError> {
        assert_eq!(
            obs.len(),
            ANT_OBS_DIM,
            "an AntGoal observation has 29 values"
        );
        let distance = (self.goal[0] - obs[0]).hypot(self.goal[1] - obs[1]);
        let speed = obs[15].hypot(obs[16]);
        self.phase = match self.phase {
            Phase::Walk if distance < BRAKE => Phase::Hold,
            Phase::Rewalk if distance < REBRAKE => Phase::Hold,
            Phase::Hold if speed < AT_REST && distance > SETTLE => {
                // A new walk from rest: its quarter turns are chosen from the heading now.
                self.turns = None;
                Phase::Rewalk
            }
            p => p,
        };
        if self.phase == Phase::Hold {
            return Ok(symmetry::hold_action(obs, &STAND, HOLD_KP, HOLD_KD));
        }
        let (seen, k) = self.frame(obs);
        // The expert turns what it is given by its own turns (to +x) and relabels its action
        // back; the extra k quarter turns are this frame's.
        let own = self.expert.turns;
        self.expert.turns = (own + k) % 4;
        let a = self.expert.act(&seen);
        self.expert.turns = own;
        Ok(a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_frame_puts_the_goal_ahead_at_every_bearing() {
        let (actor, input) = tiny_actor();
        let expert = ExpertPolicy::new(actor, input, "ant-v3".into(), 0);
        for mode in 0..8 {
            let mut s = GoalSeeker::new(expert.clone(), mode).unwrap();
            let mut obs = vec![0.0; ANT_OBS_DIM];
            obs[3] = 1.0; // upright, heading 0
            obs[15] = 1.0; // moving along +x
            let (seen, k) = s.frame(&obs);
            // The goal, turned as the expert sees it, lies on +x.
            let g = s.goal();
            let mut goal_obs = obs.clone();
            (goal_obs[0], goal_obs[1]) = (g[0], g[1]);
            let turned = symmetry::turn_obs(
                &yaw_obs(
                    &goal_obs,
                    -wrap_angle((g[1]).atan2(g[0]) - k as f64 * FRAC_PI_2),
                ),
                k,
            );
            assert!(
                turned[1].abs() < 1e-9 && turned[0] > 19.9,
                "mode {mode}: {turned:?}"
            );
            // The heading it reads is within 45° of straight ahead.
            let h = symmetry::heading(&symmetry::turn_obs(&seen, k));
            assert!(
                h.abs() <= std::f64::consts::FRAC_PI_4 + 1e-9,
                "mode {mode}: heading {h}"
            );
        }
        assert!(matches!(
            GoalSeeker::new(
                ExpertPolicy::new(tiny_actor().0, tiny_actor().1, "walker2d-v3".into(), 0),
                0
            ),
            Err(SteerError::NotAnAntExpert(_))
        ));
        assert!(matches!(
            GoalSeeker::new(expert, 8),
            Err(SteerError::NoSuchGoal(8))
        ));
    }

    fn tiny_actor() -> (crate::sac::mlp::Mlp, crate::InputMap) {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        (
            crate::sac::mlp::Mlp::new(&[27, 4, 16], &mut rng),
            crate::InputMap::for_env("ant-v3", ANT_OBS_DIM),
        )
    }
}
