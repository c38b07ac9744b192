//! The Ant's quarter-turn symmetry against MuJoCo: stepping a turned state with the turned
//! action gives the turned next state, and the +y reward becomes the +x one.

use dpail_env as env;
use dpail_experts::symmetry::{turn_action, turn_obs};
use rand::{Rng, SeedableRng};

#[test]
fn a_turned_ant_steps_like_the_turned_original() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut a_env = env::make("ant-v3", Some(2)).unwrap();
    let mut b_env = env::make("ant-v3", Some(0)).unwrap();
    let mut worst: f64 = 0.0;
    for episode in 0..3 {
        let mut obs = a_env.reset(Some(episode));
        for t in 0..60 {
            let act: Vec<f64> = (0..8).map(|_| rng.random_range(-1.0..1.0)).collect();
            if t % 10 == 9 {
                // Compare one step from here, for every number of turns.
                for turns in 1..4 {
                    let mut a = env::make("ant-v3", Some(2)).unwrap();
                    a.set_qpos_qvel(&obs[..15], &obs[15..]).unwrap();
                    let sa = a.step(&act).unwrap();
                    let turned = turn_obs(&obs, turns);
                    b_env.set_qpos_qvel(&turned[..15], &turned[15..]).unwrap();
                    let sb = b_env.step(&turn_action(&act, turns)).unwrap();
                    let want = turn_obs(&sa.obs, turns);
                    for (k, (w, g)) in want.iter().zip(&sb.obs).enumerate() {
                        let err = (w - g).abs() / (1.0 + w.abs());
                        worst = worst.max(err);
                        assert!(err < 1e-6, "turns {turns}, obs[{k}]: {w} vs {g}");
                    }
                    // A turn takes direction (x, y) to (y, −x): the original's +y becomes +x
                    // after one turn, −y after two and −x after three.
                    let mode_after = [0, 3, 1][turns - 1];
                    let (ra, rb) = (sa.info.mode_progress[2], sb.info.mode_progress[mode_after]);
                    assert!((ra - rb).abs() < 1e-6 * (1.0 + ra.abs()), "{ra} vs {rb}");
                }
            }
            let step = a_env.step(&act).unwrap();
            if step.done() {
                break;
            }
            obs = step.obs;
        }
    }
    println!("largest relative difference {worst:.2e}");
}

#[test]
fn an_ant_turned_by_any_angle_steps_like_the_turned_original() {
    use dpail_experts::symmetry::yaw_obs;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut a_env = env::make("ant-v3", Some(0)).unwrap();
    let mut b_env = env::make("ant-v3", Some(0)).unwrap();
    let mut worst: f64 = 0.0;
    let mut moved: f64 = 0.0;
    for episode in 0..3 {
        let mut obs = a_env.reset(Some(episode));
        for t in 0..60 {
            let act: Vec<f64> = (0..8).map(|_| rng.random_range(-1.0..1.0)).collect();
            if t % 10 == 9 {
                for angle in [0.3, -1.2, 2.5, std::f64::consts::FRAC_PI_4] {
                    let mut a = env::make("ant-v3", Some(0)).unwrap();
                    a.set_qpos_qvel(&obs[..15], &obs[15..]).unwrap();
                    let sa = a.step(&act).unwrap();
                    let turned = yaw_obs(&obs, angle);
                    b_env.set_qpos_qvel(&turned[..15], &turned[15..]).unwrap();
                    // The same action: the body is carried along, no leg is relabelled.
                    let sb = b_env.step(&act).unwrap();
                    let want = yaw_obs(&sa.obs, angle);
                    for (k, (w, g)) in want.iter().zip(&sb.obs).enumerate() {
                        let err = (w - g).abs() / (1.0 + w.abs());
                        worst = worst.max(err);
                        assert!(err < 1e-6, "angle {angle}, obs[{k}]: {w} vs {g}");
                    }
                    // Not a trivial agreement: the turned state really is another state.
                    moved = moved.max((turned[15] - obs[15]).abs() + (turned[4] - obs[4]).abs());
                }
            }
            let step = a_env.step(&act).unwrap();
            if step.done() {
                break;
            }
            obs = step.obs;
        }
    }
    assert!(moved > 0.1, "the turns changed nothing ({moved})");
    println!("largest relative difference {worst:.2e}");
}
