//! MuJoCo locomotion against gym's tables (reference.md B) and against Gymnasium's own
//! environments on the same inputs (tests/fixtures/gym_reference.json).

use dpail_env::{Env, VecEnv, antgoal_goals, make, raw_sim_of};

#[test]
fn specs_match_the_tables() {
    // (name, obs, act, dt, modes)
    for (name, obs, act, dt, modes) in [
        ("halfcheetah-v3", 18, 6, 0.05, 2),
        ("walker2d-v3", 18, 6, 0.008, 2),
        ("ant-v3", 29, 8, 0.05, 4),
        ("antgoal-v3", 29, 8, 0.05, 8),
        ("maze2d-medium-v1", 4, 2, 0.01, 3),
        ("maze2d-large-v1", 4, 2, 0.01, 5),
    ] {
        let e = make(name, None).unwrap();
        let s = e.spec();
        assert_eq!(
            (s.obs_dim, s.act_dim, s.num_modes),
            (obs, act, modes),
            "{name}"
        );
        assert!((s.dt - dt).abs() < 1e-12, "{name}: dt {}", s.dt);
        assert_eq!(e.observation().len(), obs);
    }
    assert!(make("ant-v3", Some(4)).is_err());
    assert!(make("nope-v0", None).is_err());
}

#[derive(serde::Deserialize)]
struct Reference {
    env: String,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    actions: Vec<Vec<f64>>,
    obs: Vec<Vec<f64>>,
    reward: Vec<f64>,
    terminated: Vec<bool>,
}

fn references() -> Vec<Reference> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../tests/fixtures/gym_reference.json"
    );
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn same_steps_as_gymnasium_from_a_known_state() {
    for r in references() {
        let mut e = make(&r.env, None).unwrap();
        e.set_qpos_qvel(&r.qpos, &r.qvel).unwrap();
        for (t, a) in r.actions.iter().enumerate().take(r.obs.len()) {
            let s = e.step(a).unwrap();
            let tol = 1e-6 * (1.0 + r.reward[t].abs());
            assert!(
                (s.reward - r.reward[t]).abs() < tol,
                "{} step {t}: reward {} vs gym {}",
                r.env,
                s.reward,
                r.reward[t]
            );
            for (x, y) in s.obs.iter().zip(&r.obs[t]) {
                assert!(
                    (x - y).abs() < 1e-6 * (1.0 + y.abs()),
                    "{} step {t}: obs {x} vs gym {y}",
                    r.env
                );
            }
            assert_eq!(
                s.terminated, r.terminated[t],
                "{} step {t}: termination",
                r.env
            );
        }
    }
}

#[test]
fn first_step_reward_follows_the_formula_for_every_mode() {
    // From the initial pose at rest: reward = ±velocity (+ healthy) − ctrl weight·|a|².
    let a6 = [0.5, -0.5, 0.2, 0.1, -0.3, 0.4];
    let a8 = [0.5, -0.5, 0.2, 0.1, -0.3, 0.4, 0.9, -0.9];
    let sq = |a: &[f64]| a.iter().map(|x| x * x).sum::<f64>();
    for (name, a, ctrl_w, healthy) in [
        ("halfcheetah-v3", &a6[..], 0.1, 0.0),
        ("walker2d-v3", &a6[..], 1e-3, 1.0),
        ("ant-v3", &a8[..], 0.5, 1.0),
    ] {
        let modes = make(name, None).unwrap().spec().num_modes;
        let mut rewards = Vec::new();
        for mode in 0..modes {
            let mut e = make(name, Some(mode)).unwrap();
            let (q0, v0) = init_state(&mut *e);
            e.set_qpos_qvel(&q0, &v0).unwrap();
            let s = e.step(a).unwrap();
            let dx = (s.obs[0] - q0[0]) / e.spec().dt;
            let dy = if name == "ant-v3" {
                (s.obs[1] - q0[1]) / e.spec().dt
            } else {
                0.0
            };
            let progress = [dx, -dx, dy, -dy][mode];
            // Ant's torso x–y is the body position gym reads inside the last substep, so it
            // lags qpos by one substep: compare loosely there, exactly elsewhere.
            let tol = if name == "ant-v3" {
                0.25 * progress.abs().max(0.1)
            } else {
                1e-9
            };
            let expect = progress + healthy - ctrl_w * sq(a);
            assert!(
                (s.reward - expect).abs() < tol,
                "{name} mode {mode}: {} vs {expect}",
                s.reward
            );
            assert_eq!(s.info.mode_rewards.len(), modes);
            assert_eq!(s.reward, s.info.mode_rewards[mode]);
            rewards.push(s.reward);
        }
        // Opposite directions cancel: r(+x) + r(−x) = 2(healthy − ctrl).
        let both = rewards[0] + rewards[1];
        assert!(
            (both - 2.0 * (healthy - ctrl_w * sq(a))).abs() < 1e-9,
            "{name}: {both}"
        );
    }
}

fn init_state(e: &mut dyn Env) -> (Vec<f64>, Vec<f64>) {
    let sim = raw_sim_of(&e.spec().name).unwrap();
    (sim.init_qpos().to_vec(), vec![0.0; sim.nv()])
}

#[test]
fn termination_rules() {
    // Walker: healthy iff 0.8 < z < 2.0 and −1 < angle < 1.
    let mut w = make("walker2d-v3", None).unwrap();
    let mut q = vec![0.0; 9];
    q[1] = 1.25;
    w.set_qpos_qvel(&q, &[0.0; 9]).unwrap();
    assert!(!w.step(&[0.0; 6]).unwrap().terminated);
    q[2] = 1.2;
    w.set_qpos_qvel(&q, &[0.0; 9]).unwrap();
    let s = w.step(&[0.0; 6]).unwrap();
    assert!(
        s.terminated && s.reward > 0.0,
        "v3 pays the healthy reward on the terminal step"
    );
    // Ant: healthy iff 0.2 ≤ torso z ≤ 1.0.
    let mut ant = make("ant-v3", None).unwrap();
    let mut q = vec![0.0; 15];
    q[2] = 1.5;
    q[3] = 1.0;
    ant.set_qpos_qvel(&q, &[0.0; 14]).unwrap();
    assert!(ant.step(&[0.0; 8]).unwrap().terminated);
    // HalfCheetah never terminates; it is truncated at 1000 steps.
    let mut c = make("halfcheetah-v3", None).unwrap();
    c.reset(Some(1));
    for t in 0..1000 {
        let s = c.step(&[0.0; 6]).unwrap();
        assert!(!s.terminated);
        assert_eq!(s.truncated, t == 999);
    }
}

#[test]
fn antgoal_succeeds_at_its_goal_and_goes_on() {
    let goals = antgoal_goals();
    assert_eq!(goals.len(), 8);
    for (g, xy) in goals.iter().enumerate() {
        assert!(((xy[0].powi(2) + xy[1].powi(2)).sqrt() - 20.0).abs() < 1e-9);
        let mut e = make("antgoal-v3", Some(g)).unwrap();
        let mut q = vec![0.0; 15];
        (q[0], q[1], q[2], q[3]) = (xy[0] * 0.99, xy[1] * 0.99, 0.55, 1.0);
        e.set_qpos_qvel(&q, &[0.0; 14]).unwrap();
        let s = e.step(&[0.0; 8]).unwrap();
        // Success does not end the episode (the authors' env): the Ant may stay.
        assert!(
            s.info.success && !s.terminated && !s.truncated,
            "goal {g}: distance {:?}",
            s.info.goal_distances
        );
        assert_eq!(s.info.goal_distances.len(), 8);
    }
}

#[test]
fn vector_gives_the_same_results_as_one_by_one() {
    for name in ["walker2d-v3", "maze2d-medium-v1"] {
        let n = 3;
        let mut v = VecEnv::new(name, None, n).unwrap();
        let mut singles: Vec<_> = (0..n).map(|_| make(name, None).unwrap()).collect();
        let obs = v.reset(7);
        for (i, e) in singles.iter_mut().enumerate() {
            assert_eq!(e.reset(Some(7 + i as u64)), obs[i]);
        }
        let act_dim = v.spec().act_dim;
        let mut ends = 0;
        for t in 0..700 {
            let actions: Vec<Vec<f64>> = (0..n)
                .map(|i| {
                    (0..act_dim)
                        .map(|k| ((t * 7 + i * 3 + k) as f64 * 0.37).sin())
                        .collect()
                })
                .collect();
            let vs = v.step(&actions).unwrap();
            for (i, e) in singles.iter_mut().enumerate() {
                let s = e.step(&actions[i]).unwrap();
                assert_eq!(s, vs.steps[i], "{name} env {i} step {t}");
                let next = if s.done() {
                    e.reset(None)
                } else {
                    s.obs.clone()
                };
                ends += usize::from(s.done());
                assert_eq!(next, vs.obs[i]);
            }
        }
        assert!(
            name.starts_with("maze") || ends > 0,
            "{name}: no episode ended, auto-reset untested"
        );
    }
}
