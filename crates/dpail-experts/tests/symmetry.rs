//! The Ant's symmetries against MuJoCo: stepping a turned state with the turned action gives
//! the turned next state, for the quarter turn (legs relabelled; the +y reward becomes the +x
//! one) and for a turn by any angle (the body carried along).

use dpail_env as env;
use dpail_experts::symmetry::{turn_action, turn_obs, yaw_obs};
use rand::{Rng, SeedableRng};

/// Three random-action episodes of the Ant in `mode` (up to 60 steps each, actions from
/// `seed`): `f` sees every tenth state with the action about to be taken from it.
fn every_tenth_state(mode: usize, seed: u64, mut f: impl FnMut(&[f64], &[f64])) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut a_env = env::make("ant-v3", Some(mode)).unwrap();
    for episode in 0..3 {
        let mut obs = a_env.reset(Some(episode));
        for t in 0..60 {
            let act: Vec<f64> = (0..8).map(|_| rng.random_range(-1.0..1.0)).collect();
            if t % 10 == 9 {
                f(&obs, &act);
            }
            let step = a_env.step(&act).unwrap();
            if step.done() {
                break;
            }
            obs = step.obs;
        }
    }
}

/// `got` equals `want` to 1e-6 relative in every coordinate; the largest difference.
fn assert_close(want: &[f64], got: &[f64], what: &str) -> f64 {
    let mut worst: f64 = 0.0;
    for (k, (w, g)) in want.iter().zip(got).enumerate() {
        let err = (w - g).abs() / (1.0 + w.abs());
        worst = worst.max(err);
        assert!(err < 1e-6, "{what}, obs[{k}]: {w} vs {g}");
    }
    worst
}

/// One MuJoCo step of the Ant in `mode` from the observation `obs` with `act`.
fn step_from(mode: usize, obs: &[f64], act: &[f64]) -> env::Step {
    let mut e = env::make("ant-v3", Some(mode)).unwrap();
    e.set_qpos_qvel(&obs[..15], &obs[15..]).unwrap();
    e.step(act).unwrap()
}

#[test]
fn a_turned_ant_steps_like_the_turned_original() {
    let mut worst: f64 = 0.0;
    every_tenth_state(2, 7, |obs, act| {
        // Compare one step from here, for every number of turns.
        for turns in 1..4 {
            let sa = step_from(2, obs, act);
            let sb = step_from(0, &turn_obs(obs, turns), &turn_action(act, turns));
            let want = turn_obs(&sa.obs, turns);
            worst = worst.max(assert_close(&want, &sb.obs, &format!("turns {turns}")));
            // A turn takes direction (x, y) to (y, −x): the original's +y becomes +x
            // after one turn, −y after two and −x after three.
            let mode_after = [0, 3, 1][turns - 1];
            let (ra, rb) = (sa.info.mode_progress[2], sb.info.mode_progress[mode_after]);
            assert!((ra - rb).abs() < 1e-6 * (1.0 + ra.abs()), "{ra} vs {rb}");
        }
    });
    println!("largest relative difference {worst:.2e}");
}

#[test]
fn an_ant_turned_by_any_angle_steps_like_the_turned_original() {
    let mut worst: f64 = 0.0;
    let mut moved: f64 = 0.0;
    every_tenth_state(0, 11, |obs, act| {
        for angle in [0.3, -1.2, 2.5, std::f64::consts::FRAC_PI_4] {
            let sa = step_from(0, obs, act);
            let turned = yaw_obs(obs, angle);
            // The same action: the body is carried along, no leg is relabelled.
            let sb = step_from(0, &turned, act);
            let want = yaw_obs(&sa.obs, angle);
            worst = worst.max(assert_close(&want, &sb.obs, &format!("angle {angle}")));
            // Not a trivial agreement: the turned state really is another state.
            moved = moved.max((turned[15] - obs[15]).abs() + (turned[4] - obs[4]).abs());
        }
    });
    assert!(moved > 0.1, "the turns changed nothing ({moved})");
    println!("largest relative difference {worst:.2e}");
}
