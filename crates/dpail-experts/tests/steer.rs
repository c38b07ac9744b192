//! The shipped +x Ant expert, steered, walks to every one of AntGoal's goals and stays there:
//! the axis goals (where the unsteered expert runs on past goal 0) and the
//! diagonal ones (which no quarter turn reaches).

use std::path::Path;

use dpail_env as env;
use dpail_experts::{Demonstrator, ExpertPolicy, GoalSeeker};

fn ant_expert() -> ExpertPolicy {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/experts/ant-v3/mode0.safetensors");
    ExpertPolicy::load(&path).expect("the shipped Ant expert").0
}

/// Per episode of `mode` from each reset seed: the step it first reached the goal, the steps
/// it spent within the success radius, its distance from the goal at the end, and whether it
/// fell. The episodes go on at the goal for their 1000 steps (the authors' AntGoal).
fn episodes(mode: usize, seeds: std::ops::Range<u64>) -> Vec<(Option<usize>, usize, f64, bool)> {
    let mut seeker = GoalSeeker::new(ant_expert(), mode).unwrap();
    let g = seeker.goal();
    let mut e = env::make("antgoal-v3", Some(mode)).unwrap();
    let mut out = Vec::new();
    for seed in seeds {
        let mut obs = e.reset(Some(seed));
        seeker.begin_episode(seed);
        let (mut first, mut inside, mut fell) = (None, 0, false);
        for t in 1..=1000 {
            let a = seeker.act(e.as_ref(), &obs).unwrap();
            let s = e.step(&a).unwrap();
            if s.info.success {
                first.get_or_insert(t);
                inside += 1;
            }
            fell |= s.terminated;
            let done = s.done();
            obs = s.obs;
            if done {
                break;
            }
        }
        out.push((first, inside, (obs[0] - g[0]).hypot(obs[1] - g[1]), fell));
    }
    out
}

#[test]
fn the_steered_ant_expert_reaches_every_goal_and_stays() {
    let mut ended_inside = 0;
    for mode in 0..8 {
        let eps = episodes(mode, 0..3);
        println!("goal {mode}: {eps:?}");
        for &(first, inside, _, fell) in &eps {
            assert!(!fell, "goal {mode}: an episode fell");
            // At the expert's ≈ 2.3 m/s, 20 m take ≈ 170 steps: the walk is direct.
            assert!(first.is_some_and(|t| t < 400), "goal {mode}: {eps:?}");
            assert!(inside > 0, "goal {mode}: {eps:?}");
        }
        ended_inside += eps.iter().filter(|e| e.2 < 0.5).count();
    }
    // Braking slides the Ant on; it walks again from rest outside the radius. All 24 end
    // within it (the recorder would try one that did not again).
    assert!(
        ended_inside >= 22,
        "{ended_inside} of 24 episodes ended at their goal"
    );
}
