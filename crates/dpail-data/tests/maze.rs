//! Maze2d: walls, velocity clipping, closed-form point-mass dynamics, the expert controller,
//! determinism and state replay.

use dpail_data::demos::maze::controller_episode;
use dpail_env::{Env, Maze2d, MazeLayout, make};

/// D4RL's particle: sphere of radius 0.1 at density 1000.
const MASS: f64 = 1000.0 * 4.0 / 3.0 * std::f64::consts::PI * 1e-3;
const H: f64 = 0.01;

fn medium() -> Maze2d {
    Maze2d::new(MazeLayout::medium()).unwrap()
}

#[test]
fn walls_stop_the_point_mass() {
    let mut env = medium();
    // Cell (1,2) is free and (1,3) is a wall; pushing +y must stop at the wall's face:
    // wall (1,3) spans qpos y ∈ [2.3, 3.3], minus the particle's radius 0.1.
    env.set_qpos_qvel(&[1.0, 1.0], &[0.0, 0.0]).unwrap();
    let mut max_y = f64::MIN;
    for _ in 0..400 {
        let s = env.step(&[0.0, 1.0]).unwrap();
        max_y = max_y.max(s.obs[1]);
    }
    assert!(
        max_y > 2.0,
        "the particle never got near the wall (max y {max_y})"
    );
    // MuJoCo's contacts are soft: at full force the sphere sinks a few hundredths in.
    assert!(
        max_y < 2.2 + 0.06,
        "the particle went into the wall: max y {max_y}"
    );
    // And −x into the boundary wall row 0 (spans qpos x ∈ [−0.7, 0.3]).
    env.set_qpos_qvel(&[1.0, 1.0], &[0.0, 0.0]).unwrap();
    let mut min_x = f64::MAX;
    for _ in 0..400 {
        min_x = min_x.min(env.step(&[-1.0, 0.0]).unwrap().obs[0]);
    }
    assert!(min_x > 0.4 - 0.06 && min_x < 0.5, "min x {min_x}");
}

#[test]
fn free_motion_matches_implicit_damping_and_clips_velocity() {
    let mut env = medium();
    // In free space MuJoCo's Euler with implicit damping gives v' = (m·v + h·gear·u)/(m + h·b).
    env.set_qpos_qvel(&[3.0, 3.0], &[0.5, -0.25]).unwrap();
    let s = env.step(&[0.3, -0.7]).unwrap();
    let expect_vx = (MASS * 0.5 + H * 100.0 * 0.3) / (MASS + H);
    let expect_vy = (MASS * -0.25 + H * 100.0 * -0.7) / (MASS + H);
    assert!(
        (s.obs[2] - expect_vx).abs() < 1e-9,
        "{} vs {expect_vx}",
        s.obs[2]
    );
    assert!(
        (s.obs[3] - expect_vy).abs() < 1e-9,
        "{} vs {expect_vy}",
        s.obs[3]
    );
    assert!((s.obs[0] - (3.0 + H * expect_vx)).abs() < 1e-9);
    // Velocities beyond ±5 are clipped before the step; actions beyond ±1 are clipped too.
    env.set_qpos_qvel(&[3.0, 3.0], &[12.0, -9.0]).unwrap();
    let s = env.step(&[5.0, -5.0]).unwrap();
    let vx = (MASS * 5.0 + H * 100.0) / (MASS + H);
    let vy = (MASS * -5.0 - H * 100.0) / (MASS + H);
    assert!(
        (s.obs[2] - vx).abs() < 1e-9 && (s.obs[3] - vy).abs() < 1e-9,
        "{:?}",
        s.obs
    );
    // Full throttle for long never exceeds the clip by more than one step's acceleration.
    env.set_qpos_qvel(&[3.0, 3.0], &[0.0, 0.0]).unwrap();
    for _ in 0..300 {
        let s = env.step(&[1.0, 0.0]).unwrap();
        assert!(
            s.obs[2] <= vx + 1e-9,
            "velocity {} above the clip",
            s.obs[2]
        );
        if s.done() {
            break;
        }
    }
}

#[test]
fn success_and_time_limit() {
    let mut env = medium();
    env.set_qpos_qvel(&[1.0, 5.8], &[0.0, 0.0]).unwrap();
    let s = env.step(&[0.0, 0.0]).unwrap();
    assert!(s.info.success && s.terminated && !s.truncated && s.reward == 1.0);
    assert_eq!(s.info.goal_distances.len(), 3);
    assert!(
        env.step(&[0.0, 0.0]).is_err(),
        "stepping a finished episode must fail"
    );
    env.reset(Some(3));
    let mut last = None;
    for _ in 0..600 {
        last = Some(env.step(&[0.0, 0.0]).unwrap());
    }
    let last = last.unwrap();
    assert!(
        last.truncated && !last.terminated,
        "600 steps must truncate medium"
    );
}

/// Out of 100 seeds, how often the controller reaches each goal from the start.
fn reach_rate(layout: MazeLayout) -> Vec<usize> {
    let n_goals = layout.goals.len();
    let mut env = Maze2d::new(layout).unwrap();
    (0..n_goals)
        .map(|goal| {
            (0..100)
                .filter(|&seed| {
                    controller_episode(&mut env, goal, seed, 0.0, false)
                        .unwrap()
                        .1
                })
                .count()
        })
        .collect()
}

#[test]
fn controller_reaches_every_goal_medium() {
    let reached = reach_rate(MazeLayout::medium());
    assert!(
        reached.iter().all(|&r| r >= 99),
        "reached per goal out of 100: {reached:?}"
    );
}

#[test]
fn controller_reaches_every_goal_large() {
    let reached = reach_rate(MazeLayout::large());
    assert!(
        reached.iter().all(|&r| r >= 99),
        "reached per goal out of 100: {reached:?}"
    );
}

#[test]
fn reset_is_deterministic_per_seed_with_d4rl_noise() {
    let mut a = make("maze2d-large-v1", None).unwrap();
    let mut b = make("maze2d-large-v1", None).unwrap();
    assert_eq!(a.reset(Some(42)), b.reset(Some(42)));
    let o = a.reset(Some(43));
    assert_ne!(o, b.reset(Some(42)));
    assert!(
        (o[0] - 1.0).abs() <= 0.1 && (o[1] - 1.0).abs() <= 0.1,
        "start cell (1,1) ± 0.1: {o:?}"
    );
}

#[test]
fn state_replay_is_exact() {
    let mut env = make("maze2d-medium-v1", None).unwrap();
    env.reset(Some(5));
    for _ in 0..10 {
        env.step(&[0.4, 0.9]).unwrap();
    }
    let saved = env.state();
    let run = |env: &mut Box<dyn Env>| -> Vec<Vec<f64>> {
        (0..50)
            .map(|t| env.step(&[(t as f64 * 0.1).sin(), 0.5]).unwrap().obs)
            .collect()
    };
    let first = run(&mut env);
    env.set_state(&saved).unwrap();
    assert_eq!(run(&mut env), first);
    let mut bad = saved.clone();
    bad.mujoco.pop();
    assert!(
        env.set_state(&bad).is_err(),
        "a state of the wrong size must be refused"
    );
}

/// DART-style demonstrations: the same noisy states as D4RL's `--noisy`, labelled with the
/// controller's own action at each of them instead of the executed noisy one.
#[test]
fn expert_labels_keep_the_noisy_states_and_record_the_clean_action() {
    let mut env = medium();
    let (noisy, _) = controller_episode(&mut env, 0, 7, 0.5, false).unwrap();
    let (labelled, _) = controller_episode(&mut env, 0, 7, 0.5, true).unwrap();
    let (clean, _) = controller_episode(&mut env, 0, 7, 0.0, false).unwrap();
    assert_eq!(noisy.observations, labelled.observations);
    assert_ne!(
        noisy.observations, clean.observations,
        "the noise moved the states"
    );
    assert_ne!(noisy.actions, labelled.actions);
    // Replaying the recorded actions reproduces the states only for the executed ones.
    let replay = |actions: &[f32]| {
        let mut env = medium();
        env.reset(Some(7));
        let mut last = Vec::new();
        for a in actions.chunks_exact(2) {
            last = env.step(&[a[0] as f64, a[1] as f64]).unwrap().obs;
        }
        last
    };
    let end = |ep: &dpail_data::dataset::Episode| {
        ep.next_observations[ep.next_observations.len() - 4..].to_vec()
    };
    let close = |a: &[f64], b: &[f32]| a.iter().zip(b).all(|(x, y)| (*x as f32 - y).abs() < 1e-4);
    assert!(close(&replay(&noisy.actions), &end(&noisy)));
    assert!(!close(&replay(&labelled.actions), &end(&labelled)));
}
