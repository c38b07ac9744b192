//! Recording demonstrations from experts, and merging per-mode files into one dataset.

use dpail_data::Dataset;
use dpail_data::dataset::Episode;
use dpail_experts::record::{RecordConfig, RecordError, RecordProgress};
use dpail_experts::sac::mlp::Mlp;
use dpail_experts::{Demonstrator, ExpertPolicy, InputMap};
use rand::SeedableRng;

fn expert(env: &str, obs_dim: usize, act_dim: usize, mode: usize, seed: u64) -> ExpertPolicy {
    let input = InputMap::for_env(env, obs_dim);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let actor = Mlp::new(&[input.dim(), 16, 2 * act_dim], &mut rng);
    ExpertPolicy::new(actor, input, env.into(), mode)
}

/// Records without resuming or saving.
fn record<D: Demonstrator>(
    env: &str,
    experts: &mut [D],
    sources: Vec<serde_json::Value>,
    cfg: &RecordConfig,
    mut episodes_done: impl FnMut(usize),
) -> Result<Dataset, RecordError> {
    dpail_experts::record(
        env,
        experts,
        "test",
        sources,
        cfg,
        Vec::new(),
        |_| Ok(()),
        |p| {
            if let RecordProgress::Episode { .. } = p {
                episodes_done(1)
            }
        },
    )
}

/// One episode of one expert's mode, otherwise as `cfg` says.
fn one_episode(env: &str, expert: ExpertPolicy, cfg: RecordConfig) -> Dataset {
    let cfg = RecordConfig {
        episodes_per_mode: 1,
        ..cfg
    };
    record(env, &mut [expert], vec![], &cfg, |_| {}).unwrap()
}

#[test]
fn recorder_writes_the_requested_episodes_and_their_returns() {
    let cfg = RecordConfig {
        episodes_per_mode: 2,
        action_noise: 0.01,
        seed: 3,
        ..RecordConfig::default()
    };
    let mut experts = vec![
        expert("halfcheetah-v3", 18, 6, 0, 1),
        expert("halfcheetah-v3", 18, 6, 1, 2),
    ];
    let mut done = 0;
    let ds = record("halfcheetah-v3", &mut experts, vec![], &cfg, |k| done += k).unwrap();
    assert_eq!(done, 4);
    assert_eq!(ds.episodes.len(), 4);
    assert_eq!(
        ds.episodes.iter().map(|e| e.mode).collect::<Vec<_>>(),
        vec![0, 0, 1, 1]
    );
    assert!(
        ds.episodes
            .iter()
            .all(|e| e.len() == 1000 && e.truncated && !e.terminated)
    );
    assert!(
        ds.episodes
            .iter()
            .all(|e| e.actions.iter().all(|a| a.abs() <= 1.0))
    );
    // The stored expert return of each mode is the mean of its episodes' reward sums.
    for m in 0..2 {
        let sums: Vec<f64> = ds
            .episodes
            .iter()
            .filter(|e| e.mode == m)
            .map(|e| e.rewards.iter().map(|&r| r as f64).sum())
            .collect();
        let mean = sums.iter().sum::<f64>() / sums.len() as f64;
        let stored = ds.meta.params["expert_return"][m].as_f64().unwrap();
        assert!((stored - mean).abs() < 1e-6, "mode {m}: {stored} vs {mean}");
    }
    // The same seed records the same data; another seed other resets.
    let again = record("halfcheetah-v3", &mut experts, vec![], &cfg, |_| {}).unwrap();
    assert_eq!(again.episodes, ds.episodes);
    let other = RecordConfig { seed: 4, ..cfg };
    let moved = record("halfcheetah-v3", &mut experts, vec![], &other, |_| {}).unwrap();
    assert_ne!(moved.episodes[0].observations, ds.episodes[0].observations);

    // One file per mode, merged, is the two-mode dataset again.
    let dir = tempfile::tempdir().unwrap();
    let mut parts = Vec::new();
    for (m, e) in experts.iter().enumerate() {
        let one = record("halfcheetah-v3", &mut [e.clone()], vec![], &cfg, |_| {}).unwrap();
        let path = dir.path().join(format!("mode{m}.safetensors"));
        one.write(&path).unwrap();
        parts.push((path.display().to_string(), Dataset::read(&path).unwrap()));
    }
    let merged = Dataset::merge(parts).unwrap();
    assert_eq!(merged.episodes, ds.episodes);
    assert_eq!(
        merged.meta.params["expert_return"],
        ds.meta.params["expert_return"]
    );
    // Datasets of different environments do not merge.
    let ant = one_episode("ant-v3", expert("ant-v3", 29, 8, 0, 5), cfg);
    let err = Dataset::merge(vec![("a".into(), ds), ("b".into(), ant)]).unwrap_err();
    assert!(err.to_string().contains("halfcheetah-v3"), "{err}");
}

/// An Ant expert acting for another direction through the quarter turn keeps its turns.
#[test]
fn an_ant_expert_serves_every_direction() {
    let e = expert("ant-v3", 29, 8, 0, 9);
    let turned: Vec<usize> = (0..4)
        .map(|m| e.clone().for_mode(m).unwrap().turns)
        .collect();
    assert_eq!(turned, vec![0, 2, 1, 3]);
    // From +y's expert (one turn), −y is two more turns away.
    let y = e.clone().for_mode(2).unwrap();
    assert_eq!(y.for_mode(3).unwrap().turns, 3);
    assert!(expert("halfcheetah-v3", 18, 6, 0, 1).for_mode(1).is_err());
    let g = expert("antgoal-v3", 29, 8, 0, 1);
    assert!(g.clone().for_mode(2).is_ok() && g.for_mode(5).is_err());
}

/// Records HalfCheetah after the `resume` episodes, handing every save to `save`.
fn cheetah_from(
    experts: &mut [ExpertPolicy],
    cfg: &RecordConfig,
    resume: Vec<Episode>,
    save: impl FnMut(&[Episode]) -> Result<(), RecordError>,
) -> Result<Dataset, RecordError> {
    dpail_experts::record(
        "halfcheetah-v3",
        experts,
        "test",
        vec![],
        cfg,
        resume,
        save,
        |_| {},
    )
}

/// A recording stopped after some episodes goes on from them to the same dataset, and one
/// given another recording's episodes refuses to resume.
#[test]
fn a_stopped_recording_resumes_to_the_same_dataset() {
    let cfg = RecordConfig {
        episodes_per_mode: 2,
        action_noise: 0.01,
        seed: 7,
        ..RecordConfig::default()
    };
    let mut experts = vec![
        expert("halfcheetah-v3", 18, 6, 0, 1),
        expert("halfcheetah-v3", 18, 6, 1, 2),
    ];
    let mut saved: Vec<Vec<Episode>> = Vec::new();
    let full = cheetah_from(&mut experts, &cfg, Vec::new(), |eps| {
        saved.push(eps.to_vec());
        Ok(())
    })
    .unwrap();
    assert_eq!(saved.len(), 4, "one save per episode");
    assert_eq!(saved[3], full.episodes);
    // Stopped after three episodes (into the second mode): the rest are recorded, not redone.
    let mut saves = Vec::new();
    let resumed = cheetah_from(&mut experts, &cfg, saved[2].clone(), |eps| {
        saves.push(eps.len());
        Ok(())
    })
    .unwrap();
    assert_eq!(saves, [4], "only the fourth episode is recorded");
    assert_eq!(resumed.episodes, full.episodes);
    assert_eq!(resumed.meta.params, full.meta.params);
    // Episodes of another seed are not this recording's start.
    let other = RecordConfig {
        seed: 8,
        ..cfg.clone()
    };
    let err = cheetah_from(&mut experts, &other, saved[0].clone(), |_| Ok(())).unwrap_err();
    assert!(matches!(err, RecordError::Resume(_)), "{err}");
    assert!(err.to_string().contains("seed"), "{err}");
    // A failing save stops the recording with the saver's error.
    let err = cheetah_from(&mut experts, &cfg, Vec::new(), |_| {
        Err(RecordError::Save("disk full".into()))
    })
    .unwrap_err();
    assert!(err.to_string().contains("disk full"), "{err}");
}

/// An episode that ends early is recorded again from another reset, up to `max_attempts`
/// tries, the last one kept; each try's seed says which it was, the dataset counts the redone
/// ones, and such a recording resumes. One that never ends early is recorded once.
#[test]
fn episodes_that_end_early_are_recorded_again_up_to_the_limit() {
    use dpail_experts::record::attempt_seed;
    let cfg = RecordConfig {
        episodes_per_mode: 2,
        action_noise: 0.0,
        seed: 5,
        max_attempts: 3,
        max_tilt: None,
    };
    // An untrained walker falls within a few hundred steps, every time.
    let mut walkers = vec![expert("walker2d-v3", 18, 6, 1, 3)];
    let mut retries = Vec::new();
    let mut saved = Vec::new();
    let ds = dpail_experts::record(
        "walker2d-v3",
        &mut walkers,
        "test",
        vec![],
        &cfg,
        Vec::new(),
        |eps| {
            saved.push(eps.to_vec());
            Ok(())
        },
        |p| {
            if let RecordProgress::Retry {
                mode,
                attempt,
                steps,
                ..
            } = p
            {
                retries.push((mode, attempt, steps));
            }
        },
    )
    .unwrap();
    assert_eq!(
        retries.iter().map(|r| (r.0, r.1)).collect::<Vec<_>>(),
        [(1, 0), (1, 1), (1, 0), (1, 1)]
    );
    assert!(retries.iter().all(|r| r.2 < 1000));
    let seeds: Vec<u64> = ds.episodes.iter().map(|e| e.seed).collect();
    assert_eq!(seeds, [attempt_seed(5, 1, 0, 2), attempt_seed(5, 1, 1, 2)]);
    assert!(ds.episodes.iter().all(|e| e.terminated && e.len() < 1000));
    assert_eq!(
        ds.meta.params["early_ends_redone"],
        serde_json::json!([0, 4])
    );
    // Stopped after the first episode: it resumes from the kept try's seed.
    let resumed = dpail_experts::record(
        "walker2d-v3",
        &mut walkers,
        "test",
        vec![],
        &cfg,
        saved[0].clone(),
        |_| Ok(()),
        |_| {},
    )
    .unwrap();
    assert_eq!(resumed.episodes, ds.episodes);
    // With one try, the same episodes are the first tries.
    let once = record(
        "walker2d-v3",
        &mut walkers,
        vec![],
        &RecordConfig {
            max_attempts: 1,
            ..cfg.clone()
        },
        |_| {},
    )
    .unwrap();
    assert_eq!(once.episodes[0].seed, attempt_seed(5, 1, 0, 0));
    assert!(once.meta.params.get("early_ends_redone").is_none());
    // That one-try recording resumed with three tries redoes its kept falls in place, from the
    // second try on: the dataset of a three-try recording from the start.
    let mut redone = Vec::new();
    let more = dpail_experts::record(
        "walker2d-v3",
        &mut walkers,
        "test",
        vec![],
        &cfg,
        once.episodes.clone(),
        |_| Ok(()),
        |p| {
            if let RecordProgress::Retry { attempt, .. } = p {
                redone.push(attempt);
            }
        },
    )
    .unwrap();
    assert_eq!(more.episodes, ds.episodes);
    assert_eq!(
        more.meta.params["early_ends_redone"],
        ds.meta.params["early_ends_redone"]
    );
    assert_eq!(
        redone,
        [1, 1],
        "only the new tries ran (the first, seeded, fell before)"
    );
    // A cheetah never ends early: its first tries are kept.
    let ds = one_episode("halfcheetah-v3", expert("halfcheetah-v3", 18, 6, 0, 1), cfg);
    assert_eq!(ds.episodes[0].seed, attempt_seed(5, 0, 0, 0));
    assert_eq!(
        ds.meta.params["early_ends_redone"],
        serde_json::json!([0, 0])
    );
}

/// With `max_tilt`, a try whose torso tilts past it failed like a fall and is recorded again,
/// and a finished recording resumed with the limit redoes in place the kept tries that pass it.
#[test]
fn tries_that_tilt_past_the_limit_are_recorded_again() {
    use dpail_experts::record::{Failure, attempt_seed};
    let cfg = RecordConfig {
        episodes_per_mode: 1,
        action_noise: 0.0,
        seed: 2,
        max_attempts: 2,
        max_tilt: None,
    };
    // An untrained cheetah's pitch wanders well past 0.01 rad and never ends its episode.
    let mut cheetahs = vec![expert("halfcheetah-v3", 18, 6, 0, 4)];
    let plain = record("halfcheetah-v3", &mut cheetahs, vec![], &cfg, |_| {}).unwrap();
    assert_eq!(plain.episodes[0].seed, attempt_seed(2, 0, 0, 0));
    let pitch = |ep: &Episode| {
        ep.next_observations
            .chunks_exact(18)
            .map(|s| f64::from(s[2]).abs())
            .fold(0.0, f64::max)
    };
    let limit = pitch(&plain.episodes[0]) / 2.0;
    let tilted = RecordConfig {
        max_tilt: Some(limit),
        ..cfg.clone()
    };
    let mut why = Vec::new();
    let fresh = dpail_experts::record(
        "halfcheetah-v3",
        &mut cheetahs,
        "test",
        vec![],
        &tilted,
        Vec::new(),
        |_| Ok(()),
        |p| {
            if let RecordProgress::Retry { why: w, steps, .. } = p {
                why.push((w, steps));
            }
        },
    )
    .unwrap();
    assert_eq!(
        why,
        [(Failure::Flipped, 1000)],
        "the first try tilted past the limit"
    );
    assert_eq!(fresh.episodes[0].seed, attempt_seed(2, 0, 0, 1));
    assert_eq!(
        fresh.meta.params["early_ends_redone"],
        serde_json::json!([1, 0])
    );
    assert_eq!(fresh.meta.params["max_tilt"], serde_json::json!(limit));
    // Resuming the plain recording with the limit redoes its kept try: the same dataset.
    let mut resume = |cfg: &RecordConfig| {
        let from = plain.episodes.clone();
        dpail_experts::record(
            "halfcheetah-v3",
            &mut cheetahs,
            "test",
            vec![],
            cfg,
            from,
            |_| Ok(()),
            |_| {},
        )
        .unwrap()
    };
    assert_eq!(resume(&tilted).episodes, fresh.episodes);
    // Without the limit the kept try stands.
    let again = resume(&cfg);
    assert_eq!(again.episodes, plain.episodes);
}

/// An AntGoal try that does not end at its goal missed it and is recorded again; a try that
/// ends there is kept at once.
#[test]
fn antgoal_tries_that_miss_their_goal_are_recorded_again() {
    use dpail_experts::record::{Failure, attempt_seed};
    /// Stands still: never falls, never arrives.
    struct Still;
    impl Demonstrator for Still {
        fn mode(&self) -> usize {
            2
        }
        fn act(
            &mut self,
            _env: &dyn dpail_env::Env,
            _obs: &[f64],
        ) -> Result<Vec<f64>, RecordError> {
            Ok(vec![0.0; 8])
        }
    }
    let cfg = RecordConfig {
        episodes_per_mode: 1,
        action_noise: 0.0,
        seed: 4,
        max_attempts: 2,
        max_tilt: None,
    };
    let mut whys = Vec::new();
    let ds = dpail_experts::record(
        "antgoal-v3",
        &mut [Still],
        "test",
        vec![],
        &cfg,
        Vec::new(),
        |_| Ok(()),
        |p| {
            if let RecordProgress::Retry { why, steps, .. } = p {
                whys.push((why, steps));
            }
        },
    )
    .unwrap();
    assert_eq!(whys, [(Failure::Missed, 1000)]);
    // The last try is kept whatever it did.
    assert_eq!(ds.episodes[0].seed, attempt_seed(4, 2, 0, 1));
    assert!(ds.episodes[0].truncated && !ds.episodes[0].terminated);
    assert_eq!(ds.meta.params["early_ends_redone"][2], 1);
    // The steered +x expert ends at goal 2 on its first try.
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../data/experts/ant-v3/mode0.safetensors");
    let ant = ExpertPolicy::load(&path).unwrap().0;
    let mut seeker = [dpail_experts::GoalSeeker::new(ant, 2).unwrap()];
    let ds = dpail_experts::record(
        "antgoal-v3",
        &mut seeker,
        "test",
        vec![],
        &cfg,
        Vec::new(),
        |_| Ok(()),
        |_| {},
    )
    .unwrap();
    assert_eq!(ds.episodes[0].seed, attempt_seed(4, 2, 0, 0));
    // It walked there and stayed for the episode's 1000 steps.
    let ep = &ds.episodes[0];
    assert!(!ep.terminated && ep.truncated && ep.len() == 1000);
}
