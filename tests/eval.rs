//! Evaluation and pictures on a real (tiny) run: `dpail train`, then `dpail eval` and
//! `dpail plot` as a user runs them.

use std::process::Command;

mod support;
use support::{CONFIG, dpail, signal, train_command};

/// A model small enough for a test to train in seconds (plans of its whole horizon).
const TINY: [&str; 6] = [
    "model.dim=8",
    "model.dim_mults=[1,2]",
    "model.horizon=8",
    "model.steps=5",
    "learner.batch_size=8",
    "actor.execute=8",
];

fn ok(c: &mut Command) -> serde_json::Value {
    let out = c.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    let last = text.lines().last().unwrap_or_default();
    serde_json::from_str(last).unwrap_or_else(|e| panic!("{e}: the last line of {c:?}: {last:?}"))
}

/// (step, loss) of each line of a `dpail bc` run's metrics.jsonl.
fn bc_losses(run: &std::path::Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["step"].as_u64().unwrap(), v["loss"].as_f64().unwrap())
        })
        .collect()
}

/// Width and height from a PNG's IHDR chunk, after checking the signature.
fn png_size(path: &std::path::Path) -> (u32, u32) {
    let b = std::fs::read(path).unwrap();
    assert_eq!(
        &b[..8],
        b"\x89PNG\r\n\x1a\n",
        "{} is not a PNG",
        path.display()
    );
    assert_eq!(&b[12..16], b"IHDR");
    let be = |i: usize| u32::from_be_bytes(b[i..i + 4].try_into().unwrap());
    (be(16), be(20))
}

#[test]
fn eval_json_has_the_protocol_fields_and_plots_are_pngs() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let sets = TINY.into_iter().chain([
        "learner.iterations=2",
        "learner.transitions_per_iteration=300",
        "learner.updates_per_iteration=2",
        "actor.num_envs=2",
        "actor.subtrajectory_len=16",
        "learner.checkpoint_every=1",
        "eval.every=1",
        "eval.episodes=2",
        // The saved and the checkpoints' evaluated policy is then the moving average of θ,
        // not θ_old: the two evaluations below agree (MMD to the digit) only if both read it.
        "dpail.eval_ema=0.9",
    ]);
    let mut train = train_command(&run, 1);
    for s in sets {
        train.args(["--set", s]);
    }
    ok(&mut train);
    // Evaluation ran during training, in its own process, on a checkpoint's policy.
    let evals = std::fs::read_to_string(run.join("evals.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(evals.lines().next().unwrap()).unwrap();
    assert!(first["version"].as_u64().is_some_and(|v| v >= 1), "{first}");
    assert!(first["score"].as_f64().is_some_and(f64::is_finite));
    let printed = ok(dpail()
        .args(["eval", "--episodes", "3", "--seeds", "2", "--run"])
        .arg(&run));
    let e: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("eval.json")).unwrap()).unwrap();
    for k in ["score", "entropy", "mmd"] {
        let m = e[k]["mean"].as_f64().unwrap_or_else(|| panic!("{k}: {e}"));
        assert!(m.is_finite() && m >= 0.0, "{k} = {m}");
        assert!(e[k]["stderr"].as_f64().is_some());
        assert_eq!(printed[k], e[k]);
    }
    assert!(e["score"]["mean"].as_f64().unwrap() <= 1.0);
    assert!(e["entropy"]["mean"].as_f64().unwrap() <= 3f64.ln() + 1e-9);
    assert_eq!(
        (e["episodes"].as_u64(), e["seeds"].as_u64()),
        (Some(3), Some(2))
    );
    assert_eq!(e["per_seed"].as_array().unwrap().len(), 2);
    assert_eq!(e["version"], 2, "the evaluated snapshot version: {e}");
    assert!(
        e["checkpoint"]
            .as_str()
            .unwrap()
            .ends_with("policy.safetensors")
    );
    assert_eq!(e["mmd_bandwidths"].as_array().unwrap().len(), 20);

    // A training checkpoint evaluates as its policy (here the moving average of θ): the last
    // one is the final policy.
    let last = run.join("checkpoints/iter-000002.ckpt");
    let from_ck = ok(dpail()
        .args(["eval", "--episodes", "3", "--seeds", "2", "--run"])
        .arg(&run)
        .arg("--checkpoint")
        .arg(&last));
    for k in ["score", "entropy", "mmd", "version"] {
        assert_eq!(from_ck[k], printed[k], "{k}");
    }
    let first_ck = ok(dpail()
        .args(["eval", "--episodes", "1", "--seeds", "1", "--run"])
        .arg(&run)
        .arg("--checkpoint")
        .arg(run.join("checkpoints/iter-000001.ckpt")));
    assert_eq!(first_ck["version"], 1);

    let p = ok(dpail().arg("plot").arg(&run));
    assert_eq!(p["pictures"].as_array().unwrap().len(), 2);
    assert_eq!(png_size(&run.join("learning_curves.png")), (1400, 900));
    // Two maze panels of 8 × 8 cells of 70 px, plus margins.
    assert_eq!(
        png_size(&run.join("trajectories.png")),
        (2 * 8 * 70 + 40, 8 * 70 + 60)
    );
}

/// The Diffusion-BC baseline: `dpail bc` writes a run folder that eval and plot read, resumes
/// exactly where it stopped, and a DPAIL run can start from its policy.
#[test]
fn diffusion_bc_baseline_resumes_exactly_and_warm_starts_dpail() {
    let dir = tempfile::tempdir().unwrap();
    let small: Vec<&str> = TINY.into_iter().chain(["learner.bc_lr=1e-3"]).collect();
    let bc = |run: &std::path::Path, steps: &str, resume: bool| {
        let mut c = dpail();
        c.args([
            "bc",
            "--config",
            CONFIG,
            "--save-every",
            "3",
            "--steps",
            steps,
        ]);
        c.arg("--run-dir").arg(run);
        if resume {
            c.arg("--resume");
        }
        for s in &small {
            c.args(["--set", s]);
        }
        ok(&mut c)
    };
    let straight = dir.path().join("straight");
    let s = bc(&straight, "9", false);
    assert_eq!(
        (s["steps"].as_u64(), s["completed"].as_bool()),
        (Some(9), Some(true))
    );
    let split = dir.path().join("split");
    bc(&split, "6", false);
    assert_eq!(bc_losses(&split).len(), 2);
    let r = bc(&split, "9", true);
    assert_eq!(
        r["run_id"],
        bc(&split, "9", true)["run_id"],
        "resume keeps the run id"
    );
    // 6 steps, a new process, 3 more: the same batches, noise and weights as 9 in one go.
    assert_eq!(bc_losses(&split), bc_losses(&straight));
    assert_eq!(
        bc_losses(&straight).iter().map(|l| l.0).collect::<Vec<_>>(),
        vec![3, 6, 9]
    );

    let e = ok(dpail()
        .args(["eval", "--episodes", "2", "--seeds", "1", "--run"])
        .arg(&straight));
    assert!(
        e["score"]["mean"].as_f64().is_some_and(f64::is_finite),
        "{e}"
    );
    let p = ok(dpail().arg("plot").arg(&straight));
    assert_eq!(p["pictures"].as_array().unwrap().len(), 2);
    assert_eq!(png_size(&straight.join("learning_curves.png")), (1400, 900));

    // DPAIL from the baseline's weights; a policy of another shape is refused clearly.
    let policy = straight.join("policy.safetensors");
    let dpail_run = dir.path().join("dpail");
    let mut train = train_command(&dpail_run, 1);
    for s in small.iter().copied().chain([
        "learner.iterations=1",
        "learner.transitions_per_iteration=200",
        "learner.updates_per_iteration=2",
        "actor.num_envs=2",
        "actor.subtrajectory_len=16",
        "eval.every=0",
    ]) {
        train.args(["--set", s]);
    }
    train
        .arg("--set")
        .arg(format!("learner.init_policy={}", policy.display()));
    let t = ok(&mut train);
    assert_eq!(t["iteration"], 1, "{t}");
    let mut wrong = dpail();
    wrong.args(["bc", "--config", CONFIG, "--steps", "1"]);
    wrong.arg("--run-dir").arg(dir.path().join("wrong"));
    for s in &small {
        wrong.args(["--set", s]);
    }
    wrong.args(["--set", "model.dim=16"]);
    wrong
        .arg("--set")
        .arg(format!("learner.init_policy={}", policy.display()));
    let out = wrong.output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("model") || err.contains("shape"), "{err}");
}

/// SIGTERM stops `dpail bc` within a step, not at the next `--save-every` boundary: it saves
/// where it stopped, and `--resume` goes on from there.
#[test]
fn diffusion_bc_stops_mid_chunk_and_resumes_from_there() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("bc");
    let small = TINY;
    let bc = |steps: &str, resume: bool| {
        let mut c = dpail();
        c.args(["bc", "--config", CONFIG, "--steps", steps]);
        c.args(["--save-every", "1000000"])
            .arg("--run-dir")
            .arg(&run);
        if resume {
            c.arg("--resume");
        }
        for s in small {
            c.args(["--set", s]);
        }
        c.stdout(std::process::Stdio::piped());
        c
    };
    // Far more steps than it could take before the stop, in one save chunk.
    let mut child = bc("1000000", false).spawn().unwrap();
    let started = std::time::Instant::now();
    while !run.join("config.toml").exists() {
        assert!(child.try_wait().unwrap().is_none(), "bc exited early");
        assert!(started.elapsed().as_secs() < 60, "bc never started");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    std::thread::sleep(std::time::Duration::from_secs(2));
    signal(child.id(), "-TERM");
    let stopped_at = std::time::Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if stopped_at.elapsed().as_secs() > 60 {
            let _ = child.kill();
            panic!("dpail bc kept going for a minute after SIGTERM");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    assert!(status.success());
    let mut out = String::new();
    std::io::Read::read_to_string(&mut child.stdout.take().unwrap(), &mut out).unwrap();
    let s: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    let steps = s["steps"].as_u64().unwrap();
    assert_eq!(s["completed"], false, "{s}");
    assert!(steps > 0 && steps < 1_000_000, "{s}");
    let more = (steps + 3).to_string();
    let r = ok(&mut bc(&more, true));
    assert_eq!(
        (r["steps"].as_u64(), r["completed"].as_bool()),
        (Some(steps + 3), Some(true))
    );
    assert_eq!(r["run_id"], s["run_id"], "resume keeps the run id");
}

/// A locomotion run evaluates as the authors do (each episode's Σ progress in its best mode
/// over that mode's expert Σ progress, stored in the dataset) and draws the paper's Figure 1:
/// the expert's and the policy's x over time, coloured by mode.
#[test]
fn a_locomotion_run_is_scored_by_progress_and_drawn_over_time() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("hc");
    let data = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/data/demos/halfcheetah-v3.safetensors"
    );
    let config = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/configs/halfcheetah-quick.toml"
    );
    let mut bc = dpail();
    bc.args([
        "bc",
        "--config",
        config,
        "--steps",
        "3",
        "--save-every",
        "3",
    ])
    .arg("--run-dir")
    .arg(&run)
    .args(["--set", &format!("learner.dataset={data}")]);
    for s in TINY {
        bc.args(["--set", s]);
    }
    ok(&mut bc);
    let e = ok(dpail()
        .args(["eval", "--episodes", "2", "--seeds", "1", "--run"])
        .arg(&run));
    let info: serde_json::Value = serde_json::from_slice(
        &dpail()
            .args(["demos", "info", data])
            .output()
            .unwrap()
            .stdout,
    )
    .unwrap();
    let e_full: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("eval.json")).unwrap()).unwrap();
    assert_eq!(
        e_full["score_normaliser"], info["expert_progress"],
        "{e_full}"
    );
    let score = e["score"]["mean"].as_f64().unwrap();
    // The best of +x and −x never moved backwards; an untrained policy is far below the expert.
    assert!((0.0..0.5).contains(&score), "{e}");
    // On the expert's own states an untrained policy's first actions are no closer to the
    // expert's than its mean action is; that baseline is the actions' variance (0.67 for
    // these SAC experts, whose actions alternate near ±1).
    let ae = &e_full["action_error"];
    assert_eq!(ae["transitions"], 1024, "{ae}");
    let (mse, base) = (
        ae["mse"].as_f64().unwrap(),
        ae["baseline_mse"].as_f64().unwrap(),
    );
    assert!((0.6..0.75).contains(&base), "{ae}");
    assert!(mse > 0.5 * base, "{ae}");
    let counts = &e_full["per_seed"][0]["mode_counts"];
    assert_eq!(counts.as_array().unwrap().len(), 2);
    assert_eq!(counts[0].as_u64().unwrap() + counts[1].as_u64().unwrap(), 2);
    let p = ok(dpail().arg("plot").arg(&run));
    assert_eq!(p["pictures"].as_array().unwrap().len(), 2);
    assert_eq!(png_size(&run.join("trajectories.png")), (1200, 520));
}

/// The BC baseline (`learner.method = "bc"`, a Gaussian MLP policy): `dpail bc` trains it into
/// a run folder that resumes exactly, `dpail eval` and `dpail plot` read it as they read a
/// diffusion policy's, and neither `dpail train` nor a DPAIL start takes it.
#[test]
fn gaussian_bc_baseline_resumes_exactly_evaluates_and_is_no_dpail_start() {
    let dir = tempfile::tempdir().unwrap();
    let small = [
        "learner.method=bc",
        "gaussian.hidden=16",
        "bc.batch_size=32",
    ];
    let bc = |run: &std::path::Path, steps: &str, resume: bool| {
        let mut c = dpail();
        c.args([
            "bc",
            "--config",
            CONFIG,
            "--save-every",
            "20",
            "--steps",
            steps,
        ]);
        c.arg("--run-dir").arg(run);
        if resume {
            c.arg("--resume");
        }
        for s in small {
            c.args(["--set", s]);
        }
        ok(&mut c)
    };
    let straight = dir.path().join("straight");
    let s = bc(&straight, "60", false);
    assert_eq!(s["completed"], true, "{s}");
    let split = dir.path().join("split");
    bc(&split, "40", false);
    bc(&split, "60", true);
    // 40 steps, a new process, 20 more: the same batches and weights as 60 in one go.
    assert_eq!(bc_losses(&split), bc_losses(&straight));
    let l = bc_losses(&straight);
    assert_eq!(l.iter().map(|x| x.0).collect::<Vec<_>>(), vec![20, 40, 60]);
    assert!(l[2].1 < l[0].1, "maximum likelihood lowers the loss: {l:?}");

    let e = ok(dpail()
        .args(["eval", "--episodes", "2", "--seeds", "1", "--out"])
        .arg(straight.join("eval-test.json"))
        .arg("--run")
        .arg(&straight));
    assert!(
        e["score"]["mean"].as_f64().is_some_and(f64::is_finite),
        "{e}"
    );
    let full: serde_json::Value =
        serde_json::from_slice(&std::fs::read(straight.join("eval-test.json")).unwrap()).unwrap();
    assert_eq!(full["policy_kind"], "gaussian");
    assert_eq!(full["sampler"]["kind"], "gaussian");
    assert!(
        full["action_error"]["mse"]
            .as_f64()
            .is_some_and(f64::is_finite)
    );
    let p = ok(dpail().arg("plot").arg(&straight));
    assert_eq!(p["pictures"].as_array().unwrap().len(), 2);

    // A Gaussian policy is not a DPAIL start, and `dpail train` does not train BC.
    let policy = straight.join("policy.safetensors");
    let mut start = dpail();
    start.args(["bc", "--config", CONFIG, "--steps", "1"]);
    start.arg("--run-dir").arg(dir.path().join("from-bc"));
    start
        .arg("--set")
        .arg(format!("learner.init_policy={}", policy.display()));
    let out = start.output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("gaussian policy, not a diffusion one"),
        "{err}"
    );
    let mut train = train_command(&dir.path().join("train-bc"), 1);
    train.args(["--set", "learner.method=bc"]);
    let out = train.output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("trained offline by `dpail bc`"), "{err}");
    // ASAF, the other way round: it learns from rollouts, so `dpail bc` refuses it.
    let mut asaf = dpail();
    asaf.args([
        "bc",
        "--config",
        CONFIG,
        "--steps",
        "1",
        "--set",
        "learner.method=asaf",
    ]);
    asaf.arg("--run-dir").arg(dir.path().join("bc-asaf"));
    let out = asaf.output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("trains through actors"), "{err}");
    assert!(
        !dir.path().join("bc-asaf").exists(),
        "a refused run makes no folder"
    );
}

/// A one-iteration `dpail train` of a policy with 3 latent codes, 1 actor.
const LATENT_RUN: [&str; 8] = [
    "model.latent_codes=3",
    "model.latent_hidden=16",
    "learner.iterations=1",
    "learner.transitions_per_iteration=300",
    "learner.updates_per_iteration=2",
    "actor.num_envs=2",
    "actor.subtrajectory_len=16",
    "eval.every=0",
];

/// The last iteration's metrics of a run with 3 codes report its posterior: a mutual
/// information within [0, ln 3] and codes in use.
fn assert_posterior_reported(run: &std::path::Path) {
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(
        metrics
            .lines()
            .rfind(|l| l.contains("\"iteration\""))
            .unwrap(),
    )
    .unwrap();
    let mi = last["mutual_information"].as_f64().unwrap();
    assert!(
        (0.0..=3f64.ln() + 1e-6).contains(&mi),
        "mutual information {mi}: {last}"
    );
    assert!(last["code_entropy"].as_f64().unwrap() > 0.0, "{last}");
}

/// Latent DPAIL with the episode posterior (`dpail.latent_posterior = "episode"`): the
/// Diffusion-BC warm start and the DPAIL updates (the actors' episode codes on the generated
/// windows) run through `dpail train`, the run records the setting and its metrics the
/// posterior over demonstrations; no window to pool (`episode_windows = 0`) is refused
/// before anything is made.
#[test]
fn a_latent_run_with_the_episode_posterior_warm_starts_and_trains() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let sets = |windows: &'static str| {
        TINY.into_iter().chain(LATENT_RUN).chain([
            "dpail.latent_posterior=episode",
            windows,
            "learner.warm_start_steps=3",
        ])
    };
    let mut refused = train_command(&run, 1);
    for s in sets("dpail.episode_windows=0") {
        refused.args(["--set", s]);
    }
    let out = refused.output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("episode_windows"), "{err}");
    assert!(!run.exists(), "a refused run makes no folder");
    let mut train = train_command(&run, 1);
    for s in sets("dpail.episode_windows=4") {
        train.args(["--set", s]);
    }
    ok(&mut train);
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(
        config.contains("latent_posterior = \"episode\""),
        "{config}"
    );
    assert_posterior_reported(&run);
    // The evaluation reports the codes the posterior gives the expert's demonstrations, per
    // goal: every demonstration long enough for a window is counted once.
    let mut eval = dpail();
    eval.args(["eval", "--run"])
        .arg(&run)
        .args(["--episodes", "2", "--seeds", "1"]);
    ok(&mut eval);
    let e: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("eval.json")).unwrap()).unwrap();
    let demos = &e["latent"]["demonstrations"];
    assert_eq!(demos["posterior"], "episode", "{demos}");
    assert_eq!(demos["episode_windows"], 4, "{demos}");
    let counts = demos["code_counts_by_mode"].as_array().unwrap();
    assert!(!counts.is_empty(), "{demos}");
    let total: u64 = counts
        .iter()
        .flat_map(|row| {
            let row = row.as_array().unwrap();
            assert_eq!(row.len(), 3, "{demos}");
            row.iter().map(|n| n.as_u64().unwrap())
        })
        .sum();
    assert!(total > 0, "{demos}");
}

/// A latent-conditioned run end to end (`model.latent_codes = 3`): `dpail train` with real
/// actor processes (one code per episode), its metrics report the posterior, `dpail eval`
/// labels every episode with its code, `--latent z` holds one code in every episode and a code
/// out of range or a policy without codes is refused, and `dpail plot` draws a panel per code.
#[test]
fn a_latent_conditioned_run_trains_evaluates_each_code_and_draws_them() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let sets = TINY.into_iter().chain(LATENT_RUN);
    let mut train = train_command(&run, 1);
    for s in sets {
        train.args(["--set", s]);
    }
    ok(&mut train);
    assert_posterior_reported(&run);
    let eval = |extra: &[&str]| {
        let mut c = dpail();
        c.args(["eval", "--run"])
            .arg(&run)
            .args(["--episodes", "3", "--seeds", "1"])
            .args(extra);
        c
    };
    ok(&mut eval(&[]));
    let traj: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(run.join("eval_trajectories.json")).unwrap())
            .unwrap();
    assert!(
        traj.iter()
            .all(|t| t["code"].as_u64().is_some_and(|z| z < 3)),
        "{traj:?}"
    );
    let fixed = dir.path().join("code2.json");
    ok(eval(&["--latent", "2", "--out"]).arg(&fixed));
    let e: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&fixed).unwrap()).unwrap();
    let per_code = e["latent"]["per_code"].as_array().unwrap();
    let episodes: Vec<u64> = per_code
        .iter()
        .map(|c| c["episodes"].as_u64().unwrap())
        .collect();
    assert_eq!(episodes, vec![0, 0, 3], "{e}");
    assert_eq!(e["latent"]["evaluated"], 2);
    let out = eval(&["--latent", "3"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--latent 3") && err.contains("at most 2"),
        "{err}"
    );
    // A policy without codes refuses --latent.
    let plain = dir.path().join("plain");
    let mut bc = dpail();
    bc.args([
        "bc",
        "--config",
        support::CONFIG,
        "--steps",
        "1",
        "--run-dir",
    ])
    .arg(&plain);
    for s in TINY {
        bc.args(["--set", s]);
    }
    ok(&mut bc);
    let mut refused = dpail();
    refused.args(["eval", "--run"]).arg(&plain).args([
        "--episodes",
        "1",
        "--seeds",
        "1",
        "--latent",
        "0",
    ]);
    let out = refused.output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not conditioned on latent codes"), "{err}");
    ok(dpail().arg("plot").arg(&run));
    let (w, h) = png_size(&run.join("latent_codes.png"));
    assert!(w > 2 * h, "three panels side by side: {w} × {h}");
}
