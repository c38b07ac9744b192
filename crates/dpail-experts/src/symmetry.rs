//! The Ant's quarter-turn symmetry. Its four legs are one leg repeated at 90° steps around a
//! spherical torso (gym's ant.xml), so a quarter turn about the vertical, with the legs
//! relabelled, maps the simulator onto itself: stepping a turned state with the turned action
//! gives the turned next state. Under that map the reward for running along +y becomes the
//! reward for running along +x, and AntGoal's goal k (k < 4, on the axes) becomes goal k − 1
//! (and goal 4 + k, on the diagonals, goal 3 + k). So one expert per orbit covers every mode:
//! the +x expert acts for +y by seeing the state turned into its own frame and its action
//! turned back. `tests/symmetry.rs` checks the map against MuJoCo step by step.
//!
//! The world also turns by any angle with the body carried along ([`yaw_obs`]): that is how
//! [`crate::steer::GoalSeeker`] lets the +x expert walk to any point.
//!
//! Observation layout (29): qpos x, y, z, quaternion (w, x, y, z), joints hip_1, ankle_1, …,
//! hip_4, ankle_4; qvel linear (world frame), angular (body frame), joint velocities.
//! Action layout (8), gym's actuator order: hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2,
//! hip_3, ankle_3.

/// Legs relabelled by one turn: the turned state's leg i is the original's leg `SOURCE[i]`
/// (0-based), its ankle angle multiplied by `ANKLE_SIGN[i]` (the ankle axes alternate between
/// (−1, 1, 0) and (1, 1, 0), so a quarter turn maps some onto the negative of another).
const SOURCE: [usize; 4] = [1, 2, 3, 0];
const ANKLE_SIGN: [f64; 4] = [-1.0, 1.0, -1.0, 1.0];
/// Actuator index of (hip, ankle) of leg i.
const ACTUATOR: [[usize; 2]; 4] = [[2, 3], [4, 5], [6, 7], [0, 1]];

pub const ANT_OBS_DIM: usize = 29;
pub const ANT_ACT_DIM: usize = 8;

/// Turns from the frame of mode `mode` of `env` into the frame of the mode its expert was
/// trained for: `(expert mode, quarter turns)`, or `None` where the symmetry does not apply.
pub fn orbit(env: &str, mode: usize) -> Option<(usize, usize)> {
    match (env, mode) {
        // +x, −x, +y, −y: +y is one turn from +x, −x two, −y three.
        ("ant-v3", 0..=3) => Some((0, [0, 2, 1, 3][mode])),
        // Axis goals +x, +y, −x, −y turn into goal 0; diagonals ++, −+, −−, +− into goal 4.
        ("antgoal-v3", 0..=3) => Some((0, mode)),
        ("antgoal-v3", 4..=7) => Some((4, mode - 4)),
        _ => None,
    }
}

/// One quarter turn by −90° of a full observation: a world where the task lies along +y (or
/// at goal k) becomes one where it lies along +x (or at goal k − 1).
pub fn turn_obs_once(o: &[f64]) -> Vec<f64> {
    assert_eq!(o.len(), ANT_OBS_DIM, "an Ant observation has 29 values");
    let mut t = o.to_vec();
    // Root position and linear velocity (world frame): (x, y) → (y, −x).
    (t[0], t[1]) = (o[1], -o[0]);
    (t[15], t[16]) = (o[16], -o[15]);
    // Orientation q ↦ r⁻¹ q r (world turned by −90°, body frame relabelled by +90°): the
    // vector part turns by −90°, w stays.
    (t[4], t[5]) = (o[5], -o[4]);
    // Angular velocity, body frame: turns with the relabelled body frame.
    (t[18], t[19]) = (o[19], -o[18]);
    for (i, (&src, &sign)) in SOURCE.iter().zip(&ANKLE_SIGN).enumerate() {
        for base in [7, 21] {
            t[base + 2 * i] = o[base + 2 * src];
            t[base + 2 * i + 1] = sign * o[base + 2 * src + 1];
        }
    }
    t
}

/// The action of the original frame for action `a` of the turned frame (inverse of
/// [`turn_action_once`]).
pub fn unturn_action_once(a: &[f64]) -> Vec<f64> {
    assert_eq!(a.len(), ANT_ACT_DIM, "an Ant action has 8 values");
    let mut out = vec![0.0; ANT_ACT_DIM];
    for (i, (&src, &sign)) in SOURCE.iter().zip(&ANKLE_SIGN).enumerate() {
        out[ACTUATOR[src][0]] = a[ACTUATOR[i][0]];
        out[ACTUATOR[src][1]] = sign * a[ACTUATOR[i][1]];
    }
    out
}

/// The turned frame's action for action `a` of the original frame.
pub fn turn_action_once(a: &[f64]) -> Vec<f64> {
    assert_eq!(a.len(), ANT_ACT_DIM, "an Ant action has 8 values");
    let mut out = vec![0.0; ANT_ACT_DIM];
    for (i, (&src, &sign)) in SOURCE.iter().zip(&ANKLE_SIGN).enumerate() {
        out[ACTUATOR[i][0]] = a[ACTUATOR[src][0]];
        out[ACTUATOR[i][1]] = sign * a[ACTUATOR[src][1]];
    }
    out
}

pub fn turn_obs(o: &[f64], turns: usize) -> Vec<f64> {
    (0..turns % 4).fold(o.to_vec(), |o, _| turn_obs_once(&o))
}

pub fn unturn_action(a: &[f64], turns: usize) -> Vec<f64> {
    (0..turns % 4).fold(a.to_vec(), |a, _| unturn_action_once(&a))
}

pub fn turn_action(a: &[f64], turns: usize) -> Vec<f64> {
    (0..turns % 4).fold(a.to_vec(), |a, _| turn_action_once(&a))
}

/// The world turned by `angle` (rad, counter-clockwise) about the vertical through the origin,
/// the body and its legs carried with it: the plane floor and vertical gravity make this a
/// symmetry of the simulator for every angle (no relabelling, unlike the quarter turn, which
/// also maps the body onto itself). Root position and linear velocity (world frame) turn,
/// the orientation becomes q_z(angle) ⊗ q, and the body-frame angular velocity, the joints
/// and the action stay as they are.
pub fn yaw_obs(o: &[f64], angle: f64) -> Vec<f64> {
    assert_eq!(o.len(), ANT_OBS_DIM, "an Ant observation has 29 values");
    let (s, c) = angle.sin_cos();
    let mut t = o.to_vec();
    for base in [0, 15] {
        (t[base], t[base + 1]) = (c * o[base] - s * o[base + 1], s * o[base] + c * o[base + 1]);
    }
    let (hs, hc) = (0.5 * angle).sin_cos();
    let (w, x, y, z) = (o[3], o[4], o[5], o[6]);
    (t[3], t[4], t[5], t[6]) = (
        hc * w - hs * z,
        hc * x - hs * y,
        hc * y + hs * x,
        hc * z + hs * w,
    );
    t
}

/// A PD action bringing the joints (observation order: hip_1, ankle_1, …) towards `pose`, in
/// gym's actuator order, clipped to the action bounds.
pub fn hold_action(o: &[f64], pose: &[f64; 8], kp: f64, kd: f64) -> Vec<f64> {
    let mut a = vec![0.0; ANT_ACT_DIM];
    for (leg, act) in ACTUATOR.iter().enumerate() {
        for (part, &i) in act.iter().enumerate() {
            let j = 2 * leg + part;
            a[i] = (-kp * (o[7 + j] - pose[j]) - kd * o[21 + j]).clamp(-1.0, 1.0);
        }
    }
    a
}

/// The torso's heading (rad): the yaw of its orientation quaternion (w, x, y, z).
pub fn heading(o: &[f64]) -> f64 {
    let (w, x, y, z) = (o[3], o[4], o[5], o[6]);
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// `a` wrapped into (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = a.rem_euclid(t);
    if r > std::f64::consts::PI { r - t } else { r }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn four_turns_are_the_identity_and_actions_invert() {
        let o: Vec<f64> = (0..29).map(|k| k as f64 * 0.37 - 3.0).collect();
        let back = turn_obs(&o, 4);
        assert!(o.iter().zip(&back).all(|(a, b)| (a - b).abs() < 1e-12));
        let a: Vec<f64> = (0..8).map(|k| k as f64 * 0.1 - 0.35).collect();
        for turns in 0..4 {
            assert_eq!(unturn_action(&turn_action(&a, turns), turns), a);
        }
        assert_eq!(turn_action(&a, 4), a);
        assert_eq!(orbit("ant-v3", 2), Some((0, 1)));
        assert_eq!(orbit("antgoal-v3", 6), Some((4, 2)));
        assert_eq!(orbit("walker2d-v3", 0), None);
    }
}
